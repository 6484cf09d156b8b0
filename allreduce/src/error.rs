use tonic::Status;

/// Why an all-reduce (or connecting its ring) failed. No partial result is ever returned.
#[derive(Debug, thiserror::Error)]
pub enum RingError {
    #[error("cannot connect to the next rank {rank} at {address}: {source}")]
    Connect {
        rank: usize,
        address: String,
        #[source]
        source: tonic::transport::Error,
    },
    #[error("cannot dial the next rank {rank}: {source}")]
    Address {
        rank: usize,
        #[source]
        source: proto::transport::TransportError,
    },
    #[error(
        "rank {rank} did not connect within {seconds} s (is it running, and is its address reachable?)"
    )]
    AcceptTimeout { rank: usize, seconds: u64 },
    #[error("the stream to the next rank {rank} failed: {status}")]
    Send { rank: usize, status: Box<Status> },
    #[error("the stream from the previous rank {rank} failed: {status}")]
    Receive { rank: usize, status: Box<Status> },
    #[error("the previous rank {rank} closed its stream (did it stop?)")]
    Closed { rank: usize },
    #[error("the previous rank {rank} sent {found}, expected {expected}")]
    Protocol {
        rank: usize,
        found: String,
        expected: String,
    },
    #[error(
        "the previous rank {rank} sent {found} values for segment {segment} piece {piece}, expected {expected}: \
         do all ranks reduce buffers of the same length?"
    )]
    Size {
        rank: usize,
        segment: usize,
        piece: usize,
        found: usize,
        expected: usize,
    },
    #[error(
        "the averaged buffer has {count} non-finite values (first at index {first}); it is not applied"
    )]
    NonFinite { count: usize, first: usize },
    #[error("cannot listen for ring connections: {0}")]
    Listen(#[source] std::io::Error),
    #[error("the Peer service of this rank is gone")]
    InboxClosed,
}
