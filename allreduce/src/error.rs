use tonic::Status;

/// Why an all-reduce (or connecting its ring) failed. No partial result is ever returned.
#[derive(Debug, thiserror::Error)]
pub enum RingError {
    /// Dialling the next rank failed.
    #[error("cannot connect to the next rank {rank} at {address}: {source}")]
    Connect {
        /// The next rank.
        rank: usize,
        /// Its address, as given.
        address: String,
        /// The transport's error.
        #[source]
        source: tonic::transport::Error,
    },
    /// The next rank's address is not a valid endpoint, or the TLS setting is unusable.
    #[error("cannot dial the next rank {rank}: {source}")]
    Address {
        /// The next rank (0 when starting the local Peer server).
        rank: usize,
        /// Why it was refused.
        #[source]
        source: proto::transport::TransportError,
    },
    /// The previous rank did not connect within
    /// [`RingOptions::accept_timeout`](crate::RingOptions::accept_timeout).
    #[error(
        "the previous rank {rank} at {address} did not connect within {seconds} s (is it running, and is this rank's address reachable from it?)"
    )]
    AcceptTimeout {
        /// The previous rank.
        rank: usize,
        /// Its address.
        address: String,
        /// The timeout, in whole seconds.
        seconds: u64,
    },
    /// The outgoing stream to the next rank ended or failed while sending.
    #[error("the stream to the next rank {rank} at {address} failed: {status}")]
    Send {
        /// The next rank.
        rank: usize,
        /// Its address.
        address: String,
        /// How the outgoing call ended.
        status: Box<Status>,
    },
    /// The incoming stream from the previous rank failed.
    #[error("the stream from the previous rank {rank} at {address} failed: {status}")]
    Receive {
        /// The previous rank.
        rank: usize,
        /// Its address.
        address: String,
        /// The status the stream failed with.
        status: Box<Status>,
    },
    /// The previous rank ended its stream while a piece was still expected.
    #[error("the previous rank {rank} at {address} closed its stream (did it stop?)")]
    Closed {
        /// The previous rank.
        rank: usize,
        /// Its address.
        address: String,
    },
    /// Nothing came from the previous rank for
    /// [`RingOptions::read_timeout`](crate::RingOptions::read_timeout): it (or a rank before
    /// it, whose stall it passes on) stopped, hung or is slower than the timeout allows.
    #[error(
        "the previous rank {rank} at {address} sent nothing for {seconds} s while all-reduce {round} waited for step {step} \
         (is it stalled, or is its step slower than the ring's read timeout?)"
    )]
    ReadTimeout {
        /// The previous rank.
        rank: usize,
        /// Its address.
        address: String,
        /// The timeout, in whole seconds.
        seconds: u64,
        /// The all-reduce since the ring was connected, from 0.
        round: u64,
        /// The ring step waited for.
        step: usize,
    },
    /// The previous rank sent a chunk out of order (round, step, segment or piece), or the run id
    /// is not valid metadata.
    #[error("the previous rank {rank} sent {found}, expected {expected}")]
    Protocol {
        /// The rank at fault.
        rank: usize,
        /// What arrived.
        found: String,
        /// What was expected.
        expected: String,
    },
    /// A piece from the previous rank has the wrong number of values.
    #[error(
        "the previous rank {rank} sent {found} values for segment {segment} piece {piece}, expected {expected}: \
         do all ranks reduce buffers of the same length?"
    )]
    Size {
        /// The previous rank.
        rank: usize,
        /// Segment of the piece.
        segment: usize,
        /// Piece within the segment.
        piece: usize,
        /// Values received.
        found: usize,
        /// Values this rank's layout expects.
        expected: usize,
    },
    /// The mean has NaN or infinite values; the caller must not apply it.
    #[error(
        "the averaged buffer has {count} non-finite values (first at index {first}); it is not applied"
    )]
    NonFinite {
        /// Non-finite values in the buffer.
        count: usize,
        /// Index of the first one.
        first: usize,
    },
    /// Binding or reading the address of the Peer listener failed.
    #[error("cannot listen for ring connections: {0}")]
    Listen(#[source] std::io::Error),
    /// The [`PeerService`](crate::PeerService) feeding this rank's inbox is gone, so no predecessor
    /// can connect.
    #[error("the Peer service of this rank is gone")]
    InboxClosed,
}
