//! The ring: connecting it, and the all-reduce itself.

use std::time::Duration;

use bytes::Bytes;
use proto::RingChunk;
use proto::auth::Token;
use proto::tls::TlsFiles;
use tokio::sync::mpsc;
use tokio::task::JoinHandle;
use tonic::Status;
use tonic::metadata::MetadataMap;

use crate::RingError;
use crate::layout::Layout;
use crate::peer::{Inbox, Link, RANK_HEADER, RUN_HEADER};
use crate::wire;
use crate::wire_values::WireDtype;

/// Tuning of a ring: chunk size and deadlines.
#[derive(Clone, Debug)]
pub struct RingOptions {
    /// Payload of one chunk on the wire.
    pub piece_bytes: usize,
    /// The format values travel in; every rank of a ring must use the same. A ring of one
    /// sends nothing and rounds nothing.
    pub wire_dtype: WireDtype,
    /// How long to wait for the predecessor to connect.
    pub accept_timeout: Duration,
    /// How long one read may wait for the predecessor's next piece. A rank waits there for
    /// the slowest rank's whole step, so this must exceed the longest step, a GPU's first
    /// (which compiles and tunes kernels for minutes) included. Writes need no deadline of
    /// their own: they queue without blocking (a bounded queue would deadlock the ring, as
    /// every rank sends its first segment before it reads), and a successor that stops
    /// answering fails the outgoing call through HTTP/2 keepalive, which the next write sees.
    pub read_timeout: Duration,
}

impl Default for RingOptions {
    fn default() -> Self {
        RingOptions {
            piece_bytes: 1 << 20,
            wire_dtype: WireDtype::F32,
            accept_timeout: Duration::from_secs(120),
            read_timeout: Duration::from_secs(900),
        }
    }
}

/// Where one rank sits in its ring: what connecting needs besides credentials.
#[derive(Clone, Debug)]
pub struct Place {
    /// This rank: 0 up to `world` (excluded).
    pub rank: usize,
    /// The number of ranks.
    pub world: usize,
    /// Names the run: a stream from another run's rank is refused.
    pub run: String,
    /// Where rank + 1 listens; this rank streams to it.
    pub next_address: String,
    /// Where rank - 1 listens. It dials this rank; its address names it in errors.
    pub prev_address: String,
}

/// One rank's place in the ring. Dropping it leaves the ring at once, without waiting for
/// the next rank as [`Ring::close`] does: what a rank whose neighbour died does, as a dead
/// neighbour never answers.
pub struct Ring {
    rank: usize,
    world: usize,
    piece_len: usize,
    dtype: WireDtype,
    round: u64,
    /// Absent for a ring of one.
    links: Option<Links>,
}

struct Links {
    next: usize,
    next_address: String,
    prev: usize,
    prev_address: String,
    read_timeout: Duration,
    /// The frames of the outgoing stream.
    to_next: mpsc::UnboundedSender<Bytes>,
    /// The outgoing call; taken when it has failed.
    call: Option<JoinHandle<Result<(), Status>>>,
    from_prev: Link,
}

impl Ring {
    /// The trivial ring of a single rank: averaging is the identity.
    pub fn single() -> Ring {
        Ring {
            rank: 0,
            world: 1,
            piece_len: 1,
            dtype: WireDtype::F32,
            round: 0,
            links: None,
        }
    }

    /// Opens the stream to the next rank and waits for the one from the previous rank.
    /// `inbox` outlives the ring: a worker whose ring broke (a rank died) connects a new one
    /// through it, under a new `place.run`, so that the old ring's streams are refused. It
    /// refuses every stream from when this returns until the next connect starts.
    pub async fn connect(
        place: &Place,
        inbox: &mut Inbox,
        token: &Token,
        tls: Option<&TlsFiles>,
        options: &RingOptions,
    ) -> Result<Ring, RingError> {
        let (rank, world) = (place.rank, place.world);
        assert!(
            rank < world,
            "rank {rank} must be below the world size {world}"
        );
        inbox.hold().await;
        let ring = if world == 1 {
            Ok(Ring::single())
        } else {
            Ring::link(place, inbox, token, tls, options).await
        };
        inbox.refuse();
        ring
    }

    /// Connects a ring of several ranks, `inbox` held for the previous rank's stream.
    async fn link(
        place: &Place,
        inbox: &mut Inbox,
        token: &Token,
        tls: Option<&TlsFiles>,
        options: &RingOptions,
    ) -> Result<Ring, RingError> {
        let (rank, world) = (place.rank, place.world);
        let next = (rank + 1) % world;
        let prev = (rank + world - 1) % world;
        let (to_next, call) = open_stream(place, next, token, tls).await?;
        let from_prev = inbox
            .accept(
                prev,
                &place.prev_address,
                &place.run,
                options.accept_timeout,
            )
            .await?;
        tracing::debug!(rank, next, prev, run = place.run, "ring connected");
        Ok(Ring {
            rank,
            world,
            piece_len: (options.piece_bytes / options.wire_dtype.size()).max(1),
            dtype: options.wire_dtype,
            round: 0,
            links: Some(Links {
                to_next,
                next,
                next_address: place.next_address.clone(),
                prev,
                prev_address: place.prev_address.clone(),
                read_timeout: options.read_timeout,
                call: Some(call),
                from_prev,
            }),
        })
    }

    /// This rank, in `0..world`.
    pub fn rank(&self) -> usize {
        self.rank
    }

    /// Ends this rank's part of the ring once the next rank has ended its own: what this rank
    /// sent last may still be in flight when its last all-reduce returns, so a process that
    /// exits right after one must close first.
    pub async fn close(self) {
        let Some(links) = self.links else { return };
        let Links {
            to_next,
            call,
            from_prev,
            ..
        } = links;
        drop((to_next, from_prev));
        if let Some(call) = call {
            // The next rank answers the call when it drops its end of the stream.
            let _ = call.await;
        }
    }

    /// Number of ranks in the ring.
    pub fn world(&self) -> usize {
        self.world
    }

    /// Replaces `data` by its mean over the ranks, bit-identical on every rank. Every rank
    /// must call this the same number of times with buffers of the same length. Fails
    /// (without a usable result) if a peer fails, sends something unexpected, or the mean is
    /// not finite.
    pub async fn all_reduce_mean(&mut self, data: &mut [f32]) -> Result<(), RingError> {
        let (rank, world, round, dtype) = (self.rank, self.world, self.round, self.dtype);
        self.round += 1;
        let Some(links) = self.links.as_mut() else {
            return check_finite(data);
        };
        let layout = Layout::new(data.len(), world, self.piece_len);
        let steps = 2 * (world - 1);
        // Every final value passes through `mean_encode` (this rank's segment) or `copy_into`
        // (the others), which say whether they were finite.
        let mut finite = true;
        // At step t rank r sends segment r - t and receives segment r - t - 1, which it sends
        // on at step t + 1: reduce-scatter for t < N - 1, all-gather after.
        let first = rank;
        for piece in 0..layout.num_pieces(first) {
            let values = &data[layout.piece(first, piece)];
            links
                .send(chunk(round, 0, first, piece, dtype.encode(values)))
                .await?;
        }
        for step in 0..steps {
            let segment = (rank + 2 * world - step - 1) % world;
            for piece in 0..layout.num_pieces(segment) {
                let range = layout.piece(segment, piece);
                let message = links.receive(round, step).await?;
                check_header(&message, links.prev, round, step, segment, piece)?;
                if message.data.len() != range.len() * dtype.size() {
                    return Err(RingError::Size {
                        rank: links.prev,
                        segment,
                        piece,
                        found: message.data.len() / dtype.size(),
                        expected: range.len(),
                    });
                }
                let values = &mut data[range];
                let forward = step + 1 < steps;
                let outgoing = if step + 2 < world {
                    // A partial sum, passed on and not needed here again.
                    dtype.sum_encode(values, &message.data)
                } else if step + 2 == world {
                    // This rank owns the segment: the one place its mean is computed.
                    let (wire, segment_finite) =
                        dtype.mean_encode(values, &message.data, world as f32);
                    finite &= segment_finite;
                    wire
                } else {
                    finite &= dtype.copy_into(values, &message.data);
                    message.data
                };
                if forward {
                    links
                        .send(chunk(round, step + 1, segment, piece, outgoing))
                        .await?;
                }
            }
        }
        if finite { Ok(()) } else { check_finite(data) }
    }
}

impl Links {
    async fn send(&mut self, chunk: RingChunk) -> Result<(), RingError> {
        if wire::encode(chunk)
            .into_iter()
            .all(|frame| self.to_next.send(frame).is_ok())
        {
            return Ok(());
        }
        // The call ended, so it dropped its stream: its result says why.
        let status = match self.call.take() {
            Some(call) => match call.await {
                Ok(Err(status)) => status,
                Ok(Ok(())) => Status::aborted("the next rank ended the stream"),
                Err(e) => Status::internal(format!("the sending task failed: {e}")),
            },
            None => Status::aborted("the stream failed earlier"),
        };
        Err(RingError::Send {
            rank: self.next,
            address: self.next_address.clone(),
            status: Box::new(status),
        })
    }

    /// The previous rank's next chunk, which belongs to `step` of all-reduce `round`.
    async fn receive(&mut self, round: u64, step: usize) -> Result<RingChunk, RingError> {
        let next = self.from_prev.stream.message();
        let outcome = tokio::time::timeout(self.read_timeout, next).await;
        let (rank, address) = (self.prev, || self.prev_address.clone());
        match outcome {
            Ok(Ok(Some(message))) => Ok(message),
            Ok(Ok(None)) => Err(RingError::Closed {
                rank,
                address: address(),
            }),
            Ok(Err(status)) => Err(RingError::Receive {
                rank,
                address: address(),
                status: Box::new(status),
            }),
            Err(_) => Err(RingError::ReadTimeout {
                rank,
                address: address(),
                seconds: self.read_timeout.as_secs(),
                round,
                step,
            }),
        }
    }
}

/// The frames of a stream to rank `next` at `place.next_address`, as rank `place.rank` of
/// run `place.run`, and the call carrying them (which ends with the next rank's answer).
pub(crate) async fn open_stream(
    place: &Place,
    next: usize,
    token: &Token,
    tls: Option<&TlsFiles>,
) -> Result<Outgoing, RingError> {
    let endpoint = proto::transport::endpoint(&place.next_address, tls)
        .map_err(|source| RingError::Address { rank: next, source })?;
    let channel = endpoint
        .connect()
        .await
        .map_err(|source| RingError::Connect {
            rank: next,
            address: place.next_address.clone(),
            source,
        })?;
    let run = &place.run;
    let mut metadata = MetadataMap::new();
    metadata.insert(RANK_HEADER, place.rank.to_string().parse().expect("digits"));
    metadata.insert(
        RUN_HEADER,
        run.parse().map_err(|_| RingError::Protocol {
            rank: next,
            found: format!("run id `{run}`"),
            expected: "a run id of visible ASCII".to_string(),
        })?,
    );
    token.attach_to(&mut metadata);
    let (to_next, outgoing) = mpsc::unbounded_channel();
    Ok((
        to_next,
        tokio::spawn(wire::call(channel, metadata, outgoing)),
    ))
}

/// What [`open_stream`] opens: where to put frames, and the call that sends them.
pub(crate) type Outgoing = (mpsc::UnboundedSender<Bytes>, JoinHandle<Result<(), Status>>);

fn chunk(round: u64, step: usize, segment: usize, piece: usize, data: bytes::Bytes) -> RingChunk {
    RingChunk {
        round,
        step: step as u32,
        segment: segment as u32,
        piece: piece as u32,
        data,
    }
}

fn check_header(
    message: &RingChunk,
    prev: usize,
    round: u64,
    step: usize,
    segment: usize,
    piece: usize,
) -> Result<(), RingError> {
    let found = (message.round, message.step, message.segment, message.piece);
    let expected = (round, step as u32, segment as u32, piece as u32);
    if found == expected {
        return Ok(());
    }
    let describe =
        |(r, t, s, p): (u64, u32, u32, u32)| format!("round {r} step {t} segment {s} piece {p}");
    Err(RingError::Protocol {
        rank: prev,
        found: describe(found),
        expected: describe(expected),
    })
}

fn check_finite(data: &[f32]) -> Result<(), RingError> {
    let mut bad = data.iter().enumerate().filter(|(_, v)| !v.is_finite());
    match bad.next() {
        None => Ok(()),
        Some((first, _)) => Err(RingError::NonFinite {
            count: 1 + bad.count(),
            first,
        }),
    }
}

#[cfg(test)]
mod tests {
    use std::net::SocketAddr;

    use bytes::{BufMut, BytesMut};
    use rand::rngs::StdRng;
    use rand::{Rng, SeedableRng};

    use super::*;
    use crate::loopback::start_peer;

    /// Values each rank reduces: two segments of 32, one piece each.
    const VALUES: usize = 64;
    /// The bytes of the one piece rank 1 expects first (segment 0 of all-reduce 0, step 0).
    const PIECE_BYTES: usize = VALUES / 2 * 4;

    /// Rank 1 of a ring of two whose rank 0 is this test: `frames` go out as rank 0's
    /// stream, which then ends; what rank 1's all-reduce makes of them.
    async fn reduce_after(frames: Vec<Bytes>) -> Result<(), RingError> {
        let token = Token::generate();
        let loopback = SocketAddr::from(([127, 0, 0, 1], 0));
        let (fake, mut fake_inbox) = start_peer(loopback, &token).unwrap();
        let (real, mut inbox) = start_peer(loopback, &token).unwrap();
        let place = Place {
            rank: 1,
            world: 2,
            run: "fuzz".into(),
            next_address: fake.to_string(),
            prev_address: fake.to_string(),
        };
        let options = RingOptions {
            read_timeout: Duration::from_secs(10),
            ..RingOptions::default()
        };
        let connecting = tokio::spawn({
            let token = token.clone();
            async move { Ring::connect(&place, &mut inbox, &token, None, &options).await }
        });
        let fake_place = Place {
            rank: 0,
            world: 2,
            run: "fuzz".into(),
            next_address: real.to_string(),
            prev_address: real.to_string(),
        };
        let (to_real, _call) = open_stream(&fake_place, 1, &token, None).await.unwrap();
        let timeout = Duration::from_secs(10);
        let _from_real = fake_inbox
            .accept(1, "rank 1", "fuzz", timeout)
            .await
            .unwrap();
        let mut ring = connecting.await.unwrap().unwrap();
        for frame in frames {
            to_real.send(frame).unwrap();
        }
        drop(to_real);
        ring.all_reduce_mean(&mut [1.0; VALUES]).await
    }

    /// gRPC's prefix (compression flag, big-endian length) and `body`.
    fn prefixed(compressed: u8, len: u32, body: &[u8]) -> Bytes {
        let mut frame = BytesMut::new();
        frame.put_u8(compressed);
        frame.put_u32(len);
        frame.put_slice(body);
        frame.freeze()
    }

    fn random_bytes(rng: &mut StdRng, max: usize) -> Vec<u8> {
        (0..rng.random_range(1..max))
            .map(|_| rng.random())
            .collect()
    }

    /// One kind of garbage a broken or hostile predecessor could send, chosen by `rng`.
    fn garbage(rng: &mut StdRng) -> Vec<Bytes> {
        let piece = |len: usize| Bytes::from(vec![0u8; len]);
        match rng.random_range(0..6) {
            0 => vec![Bytes::from(random_bytes(rng, 200))],
            1 => vec![prefixed(rng.random_range(1..=255), 4, &[8, 0, 16, 0])],
            2 => {
                let len = rng.random_range(proto::MAX_MESSAGE_BYTES as u32 + 1..=u32::MAX);
                vec![prefixed(0, len, &random_bytes(rng, 100))]
            }
            3 => {
                let body = random_bytes(rng, 100);
                let len = body.len() as u32 + rng.random_range(1..1000);
                vec![prefixed(0, len, &body)]
            }
            4 => {
                let body = random_bytes(rng, PIECE_BYTES);
                vec![prefixed(0, body.len() as u32, &body)]
            }
            _ => {
                let (round, step) = (rng.random_range(0..3), rng.random_range(0..3));
                let (segment, piece_index) = (rng.random_range(0..3), rng.random_range(0..2));
                let in_order = (round, step, segment, piece_index) == (0, 0, 0, 0);
                // In the right place, so of the wrong size.
                let len = if in_order {
                    PIECE_BYTES + 4 * rng.random_range(1..10)
                } else {
                    PIECE_BYTES
                };
                wire::encode(chunk(round, step, segment, piece_index, piece(len))).into()
            }
        }
    }

    /// Random, truncated, oversized, compressed, malformed and out-of-order messages from
    /// the predecessor each fail the all-reduce with an error naming it: no panic, no wait
    /// for the read deadline.
    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn whatever_the_predecessor_sends_fails_the_all_reduce_with_a_typed_error() {
        let mut rng = StdRng::seed_from_u64(32);
        for case in 0..40 {
            let frames = garbage(&mut rng);
            let error = reduce_after(frames.clone()).await.unwrap_err();
            assert!(
                matches!(
                    error,
                    RingError::Receive { rank: 0, .. }
                        | RingError::Protocol { rank: 0, .. }
                        | RingError::Size { rank: 0, .. }
                        | RingError::Closed { rank: 0, .. }
                ),
                "case {case} ({frames:?}): {error}"
            );
        }
    }
}
