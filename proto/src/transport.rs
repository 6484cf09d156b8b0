//! One set of HTTP/2 settings for every connection of a run: large flow-control windows (the
//! defaults of 64 KiB throttle multi-megabyte chunks), no Nagle delay, TLS when configured.

use std::time::Duration;

use tonic::transport::{Endpoint, Server};

use crate::tls::{TlsError, TlsFiles, scheme};

/// HTTP/2 stream and connection windows.
pub const WINDOW_BYTES: u32 = 32 << 20;
/// Largest HTTP/2 frame (the default of 16 KiB means 64 frames per chunk).
pub const FRAME_BYTES: u32 = 1 << 20;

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
        .tcp_nodelay(true);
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
        .connect_timeout(Duration::from_secs(10));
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
}
