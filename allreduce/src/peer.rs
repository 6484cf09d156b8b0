//! The receiving end of a ring link: the `Peer` service hands each incoming stream to the
//! [`Inbox`] of this rank, which accepts the one from its predecessor and refuses the rest.

use std::convert::Infallible;
use std::future::Future;
use std::pin::Pin;
use std::task::{Context, Poll};
use std::time::Duration;

use bytes::Bytes;
use http_body::Frame;
use proto::auth::{CheckToken, Token};
use tokio::sync::{mpsc, oneshot};
use tonic::body::Body;
use tonic::codegen::Service;
use tonic::server::NamedService;
use tonic::service::interceptor::InterceptedService;
use tonic::{Code, Status};

use crate::RingError;
use crate::wire::{ChunkReader, RING_PATH};

/// Metadata entries naming the caller of `Peer.Ring`.
pub const RANK_HEADER: &str = "x-monodist-rank";
pub const RUN_HEADER: &str = "x-monodist-run";

/// A stream from a predecessor, and how to answer its call.
pub(crate) struct Link {
    pub stream: ChunkReader,
    /// Ends the call; dropping it ends the call successfully.
    pub verdict: oneshot::Sender<Status>,
}

struct Offer {
    caller: Caller,
    link: Link,
}

impl Offer {
    /// Ends the call with `refusal`, logged here as well.
    fn refuse(self, refusal: Status) {
        tracing::warn!("{}", refusal.message());
        let _ = self.link.verdict.send(refusal);
    }
}

/// Serves `Peer` (written by hand over HTTP/2, see [`crate::wire`]); serve it through
/// [`PeerService::into_server`].
#[derive(Clone)]
pub struct PeerService {
    offers: mpsc::Sender<Offer>,
}

/// Where this rank picks up its predecessor's stream.
pub struct Inbox {
    offers: mpsc::Receiver<Offer>,
}

impl PeerService {
    /// A service and the inbox it hands incoming ring streams to.
    pub fn new() -> (PeerService, Inbox) {
        let (offers, receiver) = mpsc::channel(4);
        (PeerService { offers }, Inbox { offers: receiver })
    }

    /// The service to serve, every call's token checked.
    pub fn into_server(self, token: &Token) -> InterceptedService<PeerService, CheckToken> {
        InterceptedService::new(self, token.check())
    }

    /// Hands the stream to the inbox and answers once the inbox has ruled on it.
    async fn ring(self, caller: Caller, stream: ChunkReader) -> Result<(), Status> {
        let (verdict, answer) = oneshot::channel();
        let offer = Offer {
            caller,
            link: Link { stream, verdict },
        };
        self.offers
            .send(offer)
            .await
            .map_err(|_| Status::unavailable("this worker no longer accepts ring connections"))?;
        match answer.await {
            Ok(refusal) => Err(refusal),
            Err(_) => Ok(()),
        }
    }
}

/// Who says they are calling, from the call's metadata.
struct Caller {
    rank: u32,
    run: String,
}

impl Caller {
    /// The caller a call names; a call that names none cannot be any rank's predecessor,
    /// and is refused at once rather than queued for the inbox.
    fn of(headers: &http::HeaderMap) -> Result<Caller, Status> {
        let header = |name: &str| headers.get(name).and_then(|v| v.to_str().ok());
        let rank = header(RANK_HEADER).and_then(|r| r.parse().ok());
        match (rank, header(RUN_HEADER)) {
            (Some(rank), Some(run)) => Ok(Caller {
                rank,
                run: run.to_string(),
            }),
            _ => Err(Status::invalid_argument(format!(
                "a ring stream names its rank ({RANK_HEADER}, a number) and run ({RUN_HEADER})"
            ))),
        }
    }
}

impl NamedService for PeerService {
    const NAME: &'static str = "monodist.v1.Peer";
}

impl Service<http::Request<Body>> for PeerService {
    type Response = http::Response<Body>;
    type Error = Infallible;
    type Future = Pin<Box<dyn Future<Output = Result<Self::Response, Infallible>> + Send>>;

    fn poll_ready(&mut self, _: &mut Context<'_>) -> Poll<Result<(), Infallible>> {
        Poll::Ready(Ok(()))
    }

    fn call(&mut self, request: http::Request<Body>) -> Self::Future {
        if request.uri().path() != RING_PATH {
            let status = Status::unimplemented(format!(
                "no method {} on a monodist worker",
                request.uri().path()
            ));
            return Box::pin(std::future::ready(Ok(status.into_http())));
        }
        let caller = match Caller::of(request.headers()) {
            Ok(caller) => caller,
            Err(refusal) => return Box::pin(std::future::ready(Ok(refusal.into_http()))),
        };
        let stream = ChunkReader::new(request.into_body());
        let service = self.clone();
        Box::pin(async move {
            Ok(match service.ring(caller, stream).await {
                Ok(()) => acknowledged(),
                Err(status) => status.into_http(),
            })
        })
    }
}

/// A successful answer: the empty `RingAck` and status OK in the trailers.
fn acknowledged() -> http::Response<Body> {
    let mut trailers = http::HeaderMap::new();
    Status::new(Code::Ok, "")
        .add_header(&mut trailers)
        .expect("an empty message is a valid header");
    let frames: [Result<Frame<Bytes>, Status>; 2] = [
        Ok(Frame::data(Bytes::from_static(&[0; 5]))),
        Ok(Frame::trailers(trailers)),
    ];
    http::Response::builder()
        .header(http::header::CONTENT_TYPE, "application/grpc")
        .body(Body::new(http_body_util::StreamBody::new(
            tokio_stream::iter(frames),
        )))
        .expect("a valid response")
}

impl Inbox {
    /// Waits for the stream of rank `from` (at `address`, for messages) in run `run`,
    /// refusing any other caller.
    pub(crate) async fn accept(
        &mut self,
        from: usize,
        address: &str,
        run: &str,
        timeout: Duration,
    ) -> Result<Link, RingError> {
        let deadline = tokio::time::Instant::now() + timeout;
        loop {
            let offer = match tokio::time::timeout_at(deadline, self.offers.recv()).await {
                Ok(Some(offer)) => offer,
                Ok(None) => return Err(RingError::InboxClosed),
                Err(_) => {
                    return Err(RingError::AcceptTimeout {
                        rank: from,
                        address: address.to_string(),
                        seconds: timeout.as_secs(),
                    });
                }
            };
            let caller = &offer.caller;
            if caller.rank == from as u32 && caller.run == run {
                return Ok(offer.link);
            }
            let refusal = format!(
                "this worker takes the ring stream of rank {from} of run {run}, not of rank {} of run {}",
                caller.rank, caller.run,
            );
            offer.refuse(Status::permission_denied(refusal));
        }
    }

    /// Refuses every later stream: once the ring is connected a caller would otherwise wait
    /// for an answer forever.
    pub(crate) fn refuse_the_rest(mut self) {
        tokio::spawn(async move {
            while let Some(offer) = self.offers.recv().await {
                let refusal = format!(
                    "this worker's ring is connected; the stream of rank {} is refused",
                    offer.caller.rank,
                );
                offer.refuse(Status::failed_precondition(refusal));
            }
        });
    }
}
