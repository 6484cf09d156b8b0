//! One set of HTTP/2 settings for every connection of a run: large flow-control windows (the
//! defaults of 64 KiB throttle multi-megabyte chunks), no Nagle delay, keepalive pings, TLS
//! when configured.
//!
//! Keepalives are what turn a peer that stopped answering into an error on its connection:
//! a process that is stopped (SIGSTOP), hung or behind a broken route leaves its TCP
//! connection open, and without pings every call on it would wait forever. Both ends ping:
//! a client on an idle connection too, a server on every connection it accepted.

use std::time::Duration;

use tonic::transport::{Endpoint, Server};

use crate::tls::{TlsError, TlsFiles, scheme};

/// HTTP/2 stream and connection windows.
pub const WINDOW_BYTES: u32 = 32 << 20;
/// Largest HTTP/2 frame (the default of 16 KiB means 64 frames per chunk).
pub const FRAME_BYTES: u32 = 1 << 20;
/// Time between keepalive pings on a connection that received nothing meanwhile (hyper pings
/// only after this long without a read, so a busy connection sends none).
pub const KEEPALIVE_INTERVAL: Duration = Duration::from_secs(10);
/// How long a ping may go unanswered before its connection is closed and every call on it
/// fails. A ping is answered by the peer's HTTP/2 layer, not by its handlers, so a peer busy
/// training answers within milliseconds; 20 s spares a loaded machine false alarms, and a
/// dead peer is found within [`KEEPALIVE_INTERVAL`] + this (30 s).
pub const KEEPALIVE_TIMEOUT: Duration = Duration::from_secs(20);
/// How long dialling (TCP and TLS) may take.
pub const CONNECT_TIMEOUT: Duration = Duration::from_secs(10);

/// Why a server or endpoint could not be built.
#[derive(Debug, thiserror::Error)]
pub enum TransportError {
    /// A TLS file cannot be read.
    #[error(transparent)]
    Tls(#[from] TlsError),
    /// tonic refused the TLS configuration (bad PEM contents, for instance).
    #[error("invalid TLS configuration: {0}")]
    TlsConfig(#[source] tonic::transport::Error),
    /// The address is not a valid URI.
    #[error("invalid address `{address}`: {source}")]
    Address {
        /// The address, as given.
        address: String,
        /// tonic's error.
        #[source]
        source: tonic::transport::Error,
    },
}

/// A server builder with the run's settings.
pub fn server(tls: Option<&TlsFiles>) -> Result<Server, TransportError> {
    let builder = Server::builder()
        .initial_stream_window_size(WINDOW_BYTES)
        .initial_connection_window_size(WINDOW_BYTES)
        .max_frame_size(FRAME_BYTES)
        .tcp_nodelay(true)
        .http2_keepalive_interval(Some(KEEPALIVE_INTERVAL))
        .http2_keepalive_timeout(Some(KEEPALIVE_TIMEOUT));
    match tls {
        Some(files) => builder
            .tls_config(files.server()?)
            .map_err(TransportError::TlsConfig),
        None => Ok(builder),
    }
}

/// An endpoint for `address`: `host:port`, or a URL whose scheme is replaced by the one the
/// TLS setting implies.
pub fn endpoint(address: &str, tls: Option<&TlsFiles>) -> Result<Endpoint, TransportError> {
    let host = address
        .split_once("://")
        .map_or(address, |(_, rest)| rest)
        .trim_end_matches('/');
    let url = format!("{}://{host}", scheme(tls));
    let endpoint = Endpoint::from_shared(url)
        .map_err(|source| TransportError::Address {
            address: address.to_string(),
            source,
        })?
        .initial_stream_window_size(WINDOW_BYTES)
        .initial_connection_window_size(WINDOW_BYTES)
        .max_frame_size(FRAME_BYTES)
        .tcp_nodelay(true)
        .http2_keep_alive_interval(KEEPALIVE_INTERVAL)
        .keep_alive_timeout(KEEPALIVE_TIMEOUT)
        // The ring's stream and the coordinator's connection sit idle between steps and
        // epochs: a peer that died meanwhile must show before the next call waits on it.
        .keep_alive_while_idle(true)
        .connect_timeout(CONNECT_TIMEOUT);
    match tls {
        Some(files) => endpoint
            .tls_config(files.client()?)
            .map_err(TransportError::TlsConfig),
        None => Ok(endpoint),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn endpoints_take_host_port_or_urls() {
        for address in [
            "127.0.0.1:5000",
            "http://127.0.0.1:5000",
            "https://127.0.0.1:5000/",
        ] {
            let e = endpoint(address, None).unwrap();
            assert_eq!(e.uri().to_string(), "http://127.0.0.1:5000/");
        }
        assert!(endpoint("not a host", None).is_err());
    }

    /// A peer whose process is stopped: the kernel accepts the connection and buffers what
    /// arrives, nothing ever answers. Keepalive turns the wait into an error (here with
    /// short intervals; the run's are [`KEEPALIVE_INTERVAL`] and [`KEEPALIVE_TIMEOUT`]).
    #[tokio::test]
    async fn a_call_to_a_peer_that_never_answers_fails_by_keepalive() {
        let listener = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
        let address = listener.local_addr().unwrap();
        let held = std::thread::spawn(move || listener.accept().map(|(socket, _)| socket));
        let channel = endpoint(&address.to_string(), None)
            .unwrap()
            .http2_keep_alive_interval(Duration::from_millis(200))
            .keep_alive_timeout(Duration::from_millis(300))
            .connect()
            .await
            .unwrap();
        let mut client = crate::coordinator_client::CoordinatorClient::new(channel);
        let call = client.heartbeat(crate::HeartbeatRequest::default());
        let answer = tokio::time::timeout(Duration::from_secs(10), call).await;
        let status = answer.expect("keepalive ends the call").unwrap_err();
        assert_eq!(status.code(), tonic::Code::Unavailable, "{status}");
        drop(held.join());
    }
}
