//! The receiving end of a ring link: the `Peer` service hands each incoming stream to the
//! [`Inbox`] of this rank, which accepts the one from its predecessor and refuses the rest.
//!
//! One inbox serves every ring a worker process joins (a ring re-formed after a worker died
//! is a new ring of the same listener): while a connect waits, the inbox refuses the streams
//! of other ranks and runs; between connects it refuses every stream at once, as no one will
//! ever read it. A fresh inbox holds the streams that arrive before its first connect, as a
//! predecessor may dial before this rank is ready.

use std::convert::Infallible;
use std::future::Future;
use std::pin::Pin;
use std::sync::Arc;
use std::task::{Context, Poll};
use std::time::Duration;

use bytes::Bytes;
use http_body::Frame;
use proto::auth::{CheckToken, Token};
use tokio::sync::{Mutex, mpsc, oneshot};
use tokio::task::AbortHandle;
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

/// Serves `Peer` (written by hand over HTTP/2, see the `wire` module); serve it through
/// [`PeerService::into_server`].
#[derive(Clone)]
pub struct PeerService {
    offers: mpsc::Sender<Offer>,
}

/// Where this rank picks up its predecessor's stream, for every ring it joins.
pub struct Inbox {
    /// Shared with the refuser between connects, which holds the lock while it runs.
    offers: Arc<Mutex<mpsc::Receiver<Offer>>>,
    /// The refuser, while no connect waits.
    refuser: Option<AbortHandle>,
}

impl PeerService {
    /// A service and the inbox it hands incoming ring streams to.
    pub fn new() -> (PeerService, Inbox) {
        let (offers, receiver) = mpsc::channel(4);
        let inbox = Inbox {
            offers: Arc::new(Mutex::new(receiver)),
            refuser: None,
        };
        (PeerService { offers }, inbox)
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
    /// Stops refusing: the streams that arrive from now on wait for the next
    /// [`Ring::connect`](crate::Ring::connect). A rank about to re-form its ring holds before
    /// it tells the others it is ready, so that a predecessor quicker to dial the new ring is
    /// not refused.
    pub async fn hold(&mut self) {
        if let Some(refuser) = self.refuser.take() {
            refuser.abort();
        }
        // The aborted refuser lets go of the lock once it has stopped; it refuses an offer in
        // the same poll that receives it, so none is lost in between.
        drop(self.offers.lock().await);
    }

    /// Waits for the stream of rank `from` (at `address`, for messages) in run `run`,
    /// refusing any other caller.
    pub(crate) async fn accept(
        &mut self,
        from: usize,
        address: &str,
        run: &str,
        timeout: Duration,
    ) -> Result<Link, RingError> {
        self.hold().await;
        let deadline = tokio::time::Instant::now() + timeout;
        let mut offers = self.offers.lock().await;
        loop {
            let offer = match tokio::time::timeout_at(deadline, offers.recv()).await {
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
                "this worker waits for the ring stream of rank {from} of run {run}, not of rank {} of run {}",
                caller.rank, caller.run,
            );
            offer.refuse(Status::permission_denied(refusal));
        }
    }

    /// Refuses every stream until the next [`Inbox::hold`]: no connect waits for one, and a
    /// caller would otherwise wait for an answer forever.
    pub(crate) fn refuse(&mut self) {
        if self.refuser.is_some() {
            return;
        }
        let offers = Arc::clone(&self.offers);
        let refuser = tokio::spawn(async move {
            let mut offers = offers.lock_owned().await;
            while let Some(offer) = offers.recv().await {
                let refusal = format!(
                    "this worker waits for no ring stream now (its ring is connected, or not yet \
                     re-formed); the stream of rank {} of run {} is refused",
                    offer.caller.rank, offer.caller.run,
                );
                offer.refuse(Status::failed_precondition(refusal));
            }
        });
        self.refuser = Some(refuser.abort_handle());
    }
}

#[cfg(test)]
mod tests {
    use std::net::SocketAddr;
    use std::time::Duration;

    use proto::auth::Token;
    use tokio::task::JoinHandle;
    use tonic::{Code, Status};

    use crate::loopback::LocalPeer;
    use crate::ring::{Outgoing, open_stream};
    use crate::{Place, Ring, RingError, RingOptions};

    /// Rank `rank` of a ring of two in run `run`, its one neighbour at `other`.
    fn place(rank: usize, run: &str, other: SocketAddr) -> Place {
        Place {
            rank,
            world: 2,
            run: run.to_string(),
            next_address: other.to_string(),
            prev_address: other.to_string(),
        }
    }

    /// `real` connecting as rank 1 of run `run`, whose rank 0 is this test at `test`.
    fn connect_rank_1(
        mut real: LocalPeer,
        test: SocketAddr,
        run: &str,
        token: &Token,
    ) -> JoinHandle<(LocalPeer, Result<Ring, RingError>)> {
        let (place, token) = (place(1, run, test), token.clone());
        tokio::spawn(async move {
            let options = RingOptions::default();
            let ring = Ring::connect(&place, &mut real.inbox, &token, None, &options).await;
            (real, ring)
        })
    }

    /// A stream to `real` as rank 0 of run `run`.
    async fn stream_of_rank_0(real: SocketAddr, run: &str, token: &Token) -> Outgoing {
        open_stream(&place(0, run, real), 1, token, None)
            .await
            .unwrap()
    }

    /// How `real` answers a stream of rank 0 of run `run`; it must answer within seconds.
    async fn answer(real: SocketAddr, run: &str, token: &Token) -> Status {
        let (_frames, call) = stream_of_rank_0(real, run, token).await;
        let answer = tokio::time::timeout(Duration::from_secs(5), call).await;
        answer.expect("answered promptly").unwrap().unwrap_err()
    }

    /// Connects `real` as rank 1 of run `run` with this test (`test`) as rank 0.
    async fn connect(
        real: LocalPeer,
        test: &mut LocalPeer,
        run: &str,
        token: &Token,
    ) -> (LocalPeer, Ring) {
        let address = real.address;
        let connecting = connect_rank_1(real, test.address, run, token);
        let _to_real = stream_of_rank_0(address, run, token).await;
        let timeout = Duration::from_secs(10);
        test.inbox.accept(1, "rank 1", run, timeout).await.unwrap();
        let (real, ring) = connecting.await.unwrap();
        (real, ring.unwrap())
    }

    fn assert_refused_between_rings(refusal: &Status) {
        assert_eq!(refusal.code(), Code::FailedPrecondition, "{refusal}");
        assert!(
            refusal.message().contains("waits for no ring stream now"),
            "{refusal}"
        );
    }

    /// Between rings nobody reads the inbox: a stream, of the last run or of one to come, is
    /// answered at once rather than left waiting.
    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn while_no_connect_waits_every_stream_is_refused_at_once() {
        let token = Token::generate();
        let mut test = LocalPeer::start(&token).unwrap();
        let real = LocalPeer::start(&token).unwrap();
        let address = real.address;
        let (_real, ring) = connect(real, &mut test, "run.0", &token).await;
        assert_refused_between_rings(&answer(address, "run.0", &token).await);
        // Its neighbour died: the ring is abandoned, the inbox kept for the next one.
        drop(ring);
        for run in ["run.0", "run.1"] {
            assert_refused_between_rings(&answer(address, run, &token).await);
        }
    }

    /// A ring re-formed under a new run refuses the old run's streams: while it connects,
    /// saying which it waits for, and once it is connected.
    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn a_re_formed_ring_refuses_the_streams_of_the_old_run() {
        let token = Token::generate();
        let mut test = LocalPeer::start(&token).unwrap();
        let real = LocalPeer::start(&token).unwrap();
        let address = real.address;
        let (real, old) = connect(real, &mut test, "run.0", &token).await;
        drop(old);
        let connecting = connect_rank_1(real, test.address, "run.1", &token);
        // Its stream to rank 0 arrives once it waits for rank 0's.
        let timeout = Duration::from_secs(10);
        let _from_real = test.inbox.accept(1, "rank 1", "run.1", timeout).await;
        let stale = answer(address, "run.0", &token).await;
        assert_eq!(stale.code(), Code::PermissionDenied, "{stale}");
        assert!(
            stale.message().contains(
                "waits for the ring stream of rank 0 of run run.1, not of rank 0 of run run.0"
            ),
            "{stale}"
        );
        let _to_real = stream_of_rank_0(address, "run.1", &token).await;
        let (_real, ring) = connecting.await.unwrap();
        let _ring = ring.unwrap();
        assert_refused_between_rings(&answer(address, "run.0", &token).await);
    }
}
