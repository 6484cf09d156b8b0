//! Rings on loopback: a whole ring inside one process (what the tests and the benchmark run),
//! and the Peer server one rank of a ring starts.

use std::net::SocketAddr;

use proto::auth::Token;
use tonic::transport::server::TcpIncoming;

use crate::{Inbox, PeerService, Place, Ring, RingError, RingOptions};

/// Starts a Peer server on `address` (port 0 picks a free one) checking `token`; returns the
/// address it listens on and the inbox its incoming ring stream arrives in.
pub fn start_peer(address: SocketAddr, token: &Token) -> Result<(SocketAddr, Inbox), RingError> {
    let incoming = TcpIncoming::bind(address)
        .map_err(RingError::Listen)?
        .with_nodelay(Some(true));
    let address = incoming.local_addr().map_err(RingError::Listen)?;
    let (service, inbox) = PeerService::new();
    let server = proto::transport::server(None)
        .map_err(|source| RingError::Address { rank: 0, source })?
        .add_service(service.into_server(token));
    tokio::spawn(server.serve_with_incoming(incoming));
    Ok((address, inbox))
}

/// One rank's Peer server on 127.0.0.1: what a worker process keeps from ring to ring.
pub struct LocalPeer {
    /// Where it listens.
    pub address: SocketAddr,
    /// Where its incoming ring streams arrive.
    pub inbox: Inbox,
}

impl LocalPeer {
    /// A Peer server on a free port of 127.0.0.1, checking `token`.
    pub fn start(token: &Token) -> Result<LocalPeer, RingError> {
        let (address, inbox) = start_peer(SocketAddr::from(([127, 0, 0, 1], 0)), token)?;
        Ok(LocalPeer { address, inbox })
    }
}

/// The ranks of rings on loopback, which connect as often as asked: a ring broken by a rank
/// that died is re-formed by the same servers and the replacement's new one.
pub struct LocalRanks {
    /// The run's token.
    pub token: Token,
    /// By rank.
    pub peers: Vec<LocalPeer>,
}

impl LocalRanks {
    /// `world` Peer servers, checking a new token.
    pub fn start(world: usize) -> Result<LocalRanks, RingError> {
        let token = Token::generate();
        let peers = (0..world)
            .map(|_| LocalPeer::start(&token))
            .collect::<Result<_, _>>()?;
        Ok(LocalRanks { token, peers })
    }

    /// Connects every rank into a ring of run `run`; rings in rank order.
    pub async fn connect(
        &mut self,
        run: &str,
        options: &RingOptions,
    ) -> Result<Vec<Ring>, RingError> {
        let world = self.peers.len();
        // Every rank holds before any dials, as the workers do before they report ready: a
        // rank still refusing between rings would refuse a quicker predecessor's stream.
        for peer in &mut self.peers {
            peer.inbox.hold().await;
        }
        let addresses: Vec<_> = self.peers.iter().map(|p| p.address.to_string()).collect();
        let connecting: Vec<_> = std::mem::take(&mut self.peers)
            .into_iter()
            .enumerate()
            .map(|(rank, mut peer)| {
                let place = Place {
                    rank,
                    world,
                    run: run.to_string(),
                    next_address: addresses[(rank + 1) % world].clone(),
                    prev_address: addresses[(rank + world - 1) % world].clone(),
                };
                let (token, options) = (self.token.clone(), options.clone());
                tokio::spawn(async move {
                    let ring = Ring::connect(&place, &mut peer.inbox, &token, None, &options).await;
                    (peer, ring)
                })
            })
            .collect();
        let mut rings = Vec::with_capacity(world);
        let mut failure = None;
        for task in connecting {
            let (peer, ring) = task.await.expect("connecting does not panic");
            self.peers.push(peer);
            match ring {
                Ok(ring) => rings.push(ring),
                Err(e) => failure = failure.or(Some(e)),
            }
        }
        failure.map_or(Ok(rings), Err)
    }
}

/// Starts `world` Peer servers on 127.0.0.1 and connects them into a ring; ranks in order.
pub async fn local_ring(world: usize, options: &RingOptions) -> Result<Vec<Ring>, RingError> {
    let run = format!("local-{}", std::process::id());
    LocalRanks::start(world)?.connect(&run, options).await
}
