//! One set of HTTP/2 settings for every connection of a run: large flow-control windows (the
//! defaults of 64 KiB throttle multi-megabyte chunks), no Nagle delay, keepalive pings, TLS
//! when configured.
//!
//! Keepalives are what turn a peer that stopped answering into an error on its connection:
//! a process that is stopped (SIGSTOP), hung or behind a broken route leaves its TCP
//! connection open, and without pings every call on it would wait forever. Both ends ping:
//! a client on an idle connection too, a server on every connection it accepted.

use std::net::SocketAddr;
use std::time::Duration;

use tonic::transport::server::TcpIncoming;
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
    #[error("invalid TLS configuration")]
    TlsConfig(#[source] tonic::transport::Error),
    /// The address is not a valid URI.
    #[error("invalid address `{address}`")]
    Address {
        /// The address, as given.
        address: String,
        /// tonic's error.
        #[source]
        source: tonic::transport::Error,
    },
    /// Another process holds the port to listen on.
    #[error(
        "cannot listen on {0}: the port is taken (a second worker or coordinator on this \
         machine?): give --listen another port, or port 0 for any free one"
    )]
    PortTaken(SocketAddr),
    /// The address cannot be listened on for another reason.
    #[error("cannot listen on {address}")]
    Listen {
        /// The address, as given.
        address: SocketAddr,
        /// The operating system's error.
        #[source]
        source: std::io::Error,
    },
}

/// The connections to `address` (a daemon's `--listen`), without Nagle's delay.
pub fn listen(address: SocketAddr) -> Result<TcpIncoming, TransportError> {
    let incoming = TcpIncoming::bind(address).map_err(|source| match source.kind() {
        std::io::ErrorKind::AddrInUse => TransportError::PortTaken(address),
        _ => TransportError::Listen { address, source },
    })?;
    Ok(incoming.with_nodelay(Some(true)))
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

    /// A Peer service that acknowledges every stream: something to call over TLS.
    struct Acknowledge;

    #[tonic::async_trait]
    impl crate::peer_server::Peer for Acknowledge {
        async fn ring(
            &self,
            _: tonic::Request<tonic::Streaming<crate::RingChunk>>,
        ) -> Result<tonic::Response<crate::RingAck>, tonic::Status> {
            Ok(tonic::Response::new(crate::RingAck {}))
        }
    }

    /// A CA, and PEM files of a certificate for 127.0.0.1 it signed, under `dir/name.*`.
    struct Authority {
        issuer: rcgen::Issuer<'static, rcgen::KeyPair>,
        ca: std::path::PathBuf,
    }

    impl Authority {
        fn new(dir: &std::path::Path, name: &str) -> Authority {
            let mut params = rcgen::CertificateParams::new(Vec::<String>::new()).unwrap();
            params.is_ca = rcgen::IsCa::Ca(rcgen::BasicConstraints::Unconstrained);
            let key = rcgen::KeyPair::generate().unwrap();
            let ca = dir.join(format!("{name}-ca.pem"));
            std::fs::write(&ca, params.self_signed(&key).unwrap().pem()).unwrap();
            let issuer = rcgen::Issuer::new(params, key);
            Authority { issuer, ca }
        }

        /// Certificate and key files of a process whose certificates this CA signs, checking
        /// servers against `run_ca` and (when given) its callers against `client_ca`.
        fn files(&self, dir: &std::path::Path, name: &str, run_ca: &Authority) -> TlsFiles {
            let key = rcgen::KeyPair::generate().unwrap();
            let params = rcgen::CertificateParams::new(vec!["127.0.0.1".to_string()]).unwrap();
            let cert = params.signed_by(&key, &self.issuer).unwrap();
            let (cert_path, key_path) = (
                dir.join(format!("{name}.pem")),
                dir.join(format!("{name}.key")),
            );
            std::fs::write(&cert_path, cert.pem()).unwrap();
            std::fs::write(&key_path, key.serialize_pem()).unwrap();
            TlsFiles {
                cert: cert_path,
                key: key_path,
                ca: run_ca.ca.clone(),
                client_ca: None,
                domain: None,
            }
        }
    }

    /// Serves [`Acknowledge`] on loopback with `tls`; returns its address.
    async fn serve(tls: &TlsFiles) -> String {
        let incoming =
            tonic::transport::server::TcpIncoming::bind("127.0.0.1:0".parse().unwrap()).unwrap();
        let address = incoming.local_addr().unwrap().to_string();
        let router = server(Some(tls))
            .unwrap()
            .add_service(crate::peer_server::PeerServer::new(Acknowledge));
        tokio::spawn(router.serve_with_incoming(incoming));
        address
    }

    /// Whether a Ring call through `endpoint` is answered.
    async fn answered(endpoint: Endpoint) -> bool {
        // The handshake completes on the first call (tonic connects lazily), or fails there.
        let Ok(channel) = endpoint.connect().await else {
            return false;
        };
        let mut client = crate::peer_client::PeerClient::new(channel);
        client.ring(tokio_stream::iter(Vec::new())).await.is_ok()
    }

    #[tokio::test]
    async fn with_a_client_ca_only_callers_it_signed_are_served() {
        let dir = tempfile::tempdir().unwrap();
        let run = Authority::new(dir.path(), "run");
        let outsider = Authority::new(dir.path(), "outsider");
        let mut server_files = run.files(dir.path(), "server", &run);
        let open = serve(&server_files).await;
        server_files.client_ca = Some(run.ca.clone());
        let mutual = serve(&server_files).await;

        let member = run.files(dir.path(), "member", &run);
        let stranger = outsider.files(dir.path(), "stranger", &run);
        let no_identity = |address: &str| {
            let ca = tonic::transport::Certificate::from_pem(std::fs::read(&run.ca).unwrap());
            let config = tonic::transport::ClientTlsConfig::new().ca_certificate(ca);
            Endpoint::from_shared(format!("https://{address}"))
                .unwrap()
                .tls_config(config)
                .unwrap()
        };
        // Without a client CA any caller that trusts the server's certificate is served ...
        assert!(answered(no_identity(&open)).await);
        assert!(answered(endpoint(&open, Some(&stranger)).unwrap()).await);
        // ... with one, only callers whose certificate it signed.
        assert!(answered(endpoint(&mutual, Some(&member)).unwrap()).await);
        assert!(!answered(endpoint(&mutual, Some(&stranger)).unwrap()).await);
        assert!(!answered(no_identity(&mutual)).await);
    }
}
