//! The monodist wire protocol (`proto/monodist.proto`, package `monodist.v1`): the generated
//! messages and tonic services, and what both ends of every connection must agree on — the
//! protocol version, the message size limit, the shared token, TLS and blob streaming.

pub mod auth;
pub mod blob;
pub mod codec;
pub mod tls;
pub mod transport;

/// The generated code of package `monodist.v1`.
pub mod v1 {
    tonic::include_proto!("monodist.v1");
}

pub use v1::*;

/// Version of the protocol; a worker whose version differs is refused at registration.
/// Bump it on every incompatible change of `monodist.proto` or of the semantics around it.
pub const PROTOCOL_VERSION: u32 = 1;

/// Largest message either end accepts (tonic's default is 4 MiB); chunks stay well below it.
pub const MAX_MESSAGE_BYTES: usize = 64 << 20;

/// Payload of one blob chunk.
pub const BLOB_CHUNK_BYTES: usize = 1 << 20;
