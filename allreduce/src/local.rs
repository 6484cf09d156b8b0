//! A whole ring inside one process, each rank with its own Peer server on loopback: what the
//! tests and the benchmark run.

use std::net::SocketAddr;

use proto::auth::Token;
use tonic::transport::server::TcpIncoming;

use crate::{PeerService, Ring, RingError, RingOptions};

/// Starts `world` Peer servers on 127.0.0.1 and connects them into a ring; ranks in order.
pub async fn local_ring(world: usize, options: &RingOptions) -> Result<Vec<Ring>, RingError> {
    let token = Token::generate();
    let run = format!("local-{}", std::process::id());
    let mut addresses = Vec::with_capacity(world);
    let mut inboxes = Vec::with_capacity(world);
    for _ in 0..world {
        let incoming = TcpIncoming::bind(SocketAddr::from(([127, 0, 0, 1], 0)))
            .map_err(RingError::Listen)?
            .with_nodelay(Some(true));
        addresses.push(incoming.local_addr().map_err(RingError::Listen)?);
        let (service, inbox) = PeerService::new();
        inboxes.push(inbox);
        let server = proto::transport::server(None)
            .map_err(|source| RingError::Address { rank: 0, source })?
            .add_service(service.into_server(&token));
        tokio::spawn(server.serve_with_incoming(incoming));
    }
    let connecting: Vec<_> = inboxes
        .into_iter()
        .enumerate()
        .map(|(rank, mut inbox)| {
            let next = addresses[(rank + 1) % world].to_string();
            let (run, token, options) = (run.clone(), token.clone(), options.clone());
            tokio::spawn(async move {
                Ring::connect(rank, world, &run, &next, &mut inbox, &token, None, &options).await
            })
        })
        .collect();
    let mut rings = Vec::with_capacity(world);
    for task in connecting {
        rings.push(task.await.expect("connecting does not panic")?);
    }
    Ok(rings)
}
