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

/// Starts `world` Peer servers on 127.0.0.1 and connects them into a ring; ranks in order.
pub async fn local_ring(world: usize, options: &RingOptions) -> Result<Vec<Ring>, RingError> {
    let token = Token::generate();
    let run = format!("local-{}", std::process::id());
    let mut addresses = Vec::with_capacity(world);
    let mut inboxes = Vec::with_capacity(world);
    for _ in 0..world {
        let (address, inbox) = start_peer(SocketAddr::from(([127, 0, 0, 1], 0)), &token)?;
        addresses.push(address);
        inboxes.push(inbox);
    }
    let connecting: Vec<_> = inboxes
        .into_iter()
        .enumerate()
        .map(|(rank, inbox)| {
            let place = Place {
                rank,
                world,
                run: run.clone(),
                next_address: addresses[(rank + 1) % world].to_string(),
                prev_address: addresses[(rank + world - 1) % world].to_string(),
            };
            let (token, options) = (token.clone(), options.clone());
            tokio::spawn(async move { Ring::connect(&place, inbox, &token, None, &options).await })
        })
        .collect();
    let mut rings = Vec::with_capacity(world);
    for task in connecting {
        rings.push(task.await.expect("connecting does not panic")?);
    }
    Ok(rings)
}
