//! Joining the all-reduce ring, and joining it again when it re-forms (`--max-restarts`).

use allreduce::{Inbox, Place, Ring, RingOptions};
use anyhow::{Context, Result};
use proto::RecoverReply;
use proto::auth::Token;
use proto::tls::TlsFiles;

use crate::heartbeat::Abort;

/// What joining the ring needs: where this rank sits and its inbox, kept for every ring it
/// joins, as its Peer service stays on the same port.
pub struct RingJoin {
    pub place: Place,
    pub options: RingOptions,
    pub inbox: Inbox,
    pub token: Token,
    pub tls: Option<TlsFiles>,
}

impl RingJoin {
    /// Connects the ring at `place`, unless the run is stopped first.
    pub fn connect(&mut self, runtime: &tokio::runtime::Runtime, abort: &Abort) -> Result<Ring> {
        let ring = runtime.block_on(abort.guard(async {
            let tls = self.tls.as_ref();
            let inbox = &mut self.inbox;
            Ok(Ring::connect(&self.place, inbox, &self.token, tls, &self.options).await?)
        }));
        ring.context("connecting the all-reduce ring")
    }

    /// Takes the streams of the next ring from now on (see [`Inbox::hold`]).
    pub fn hold(&mut self, runtime: &tokio::runtime::Runtime) {
        runtime.block_on(self.inbox.hold());
    }

    /// The place in the ring `reply` re-formed.
    pub fn reform(&mut self, reply: &RecoverReply) {
        self.place.run = reply.run_id.clone();
        self.place.next_address = reply.next_peer.clone();
        self.place.prev_address = reply.prev_peer.clone();
    }
}
