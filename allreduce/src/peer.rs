//! The receiving end of a ring link: the [`Peer`] service hands each incoming stream to the
//! [`Inbox`] of this rank, which accepts the one from its predecessor and refuses the rest.

use std::time::Duration;

use proto::auth::{CheckToken, Token};
use proto::peer_server::{Peer, PeerServer};
use proto::{RingAck, RingChunk};
use tokio::sync::{mpsc, oneshot};
use tonic::service::interceptor::InterceptedService;
use tonic::{Request, Response, Status, Streaming};

use crate::RingError;

/// Metadata entries naming the caller of `Peer.Ring`.
pub const RANK_HEADER: &str = "x-monodist-rank";
pub const RUN_HEADER: &str = "x-monodist-run";

/// A stream from a predecessor, and how to answer its call.
pub(crate) struct Link {
    pub stream: Streaming<RingChunk>,
    /// Ends the call; dropping it ends the call successfully.
    pub verdict: oneshot::Sender<Status>,
}

struct Offer {
    rank: Option<u32>,
    run: Option<String>,
    link: Link,
}

/// Serves `Peer`; wrap it in `PeerServer` (with the token check) and serve it.
#[derive(Clone)]
pub struct PeerService {
    offers: mpsc::Sender<Offer>,
}

/// Where this rank picks up its predecessor's stream.
pub struct Inbox {
    offers: mpsc::Receiver<Offer>,
}

impl PeerService {
    pub fn new() -> (PeerService, Inbox) {
        let (offers, receiver) = mpsc::channel(4);
        (PeerService { offers }, Inbox { offers: receiver })
    }

    /// The service to serve: large messages allowed, every call's token checked.
    pub fn into_server(self, token: &Token) -> InterceptedService<PeerServer<Self>, CheckToken> {
        let server = PeerServer::new(self)
            .max_decoding_message_size(proto::MAX_MESSAGE_BYTES)
            .max_encoding_message_size(proto::MAX_MESSAGE_BYTES);
        InterceptedService::new(server, token.check())
    }
}

#[tonic::async_trait]
impl Peer for PeerService {
    async fn ring(
        &self,
        request: Request<Streaming<RingChunk>>,
    ) -> Result<Response<RingAck>, Status> {
        let header = |name: &str| {
            request
                .metadata()
                .get(name)
                .and_then(|v| v.to_str().ok())
                .map(str::to_string)
        };
        let rank = header(RANK_HEADER).and_then(|r| r.parse().ok());
        let run = header(RUN_HEADER);
        let (verdict, answer) = oneshot::channel();
        let link = Link {
            stream: request.into_inner(),
            verdict,
        };
        self.offers
            .send(Offer { rank, run, link })
            .await
            .map_err(|_| Status::unavailable("this worker no longer accepts ring connections"))?;
        match answer.await {
            Ok(refusal) => Err(refusal),
            Err(_) => Ok(Response::new(RingAck {})),
        }
    }
}

impl Inbox {
    /// Waits for the stream of rank `from` in run `run`, refusing any other caller.
    pub(crate) async fn accept(
        &mut self,
        from: usize,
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
                        seconds: timeout.as_secs(),
                    });
                }
            };
            if offer.rank == Some(from as u32) && offer.run.as_deref() == Some(run) {
                return Ok(offer.link);
            }
            let refusal = format!(
                "this worker takes the ring stream of rank {from} of run {run}, not of rank {} of run {}",
                offer.rank.map_or("?".to_string(), |r| r.to_string()),
                offer.run.as_deref().unwrap_or("?"),
            );
            tracing::warn!("{refusal}");
            let _ = offer.link.verdict.send(Status::permission_denied(refusal));
        }
    }
}
