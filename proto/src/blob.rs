//! Large byte strings (weights, optimizer state) as streams of [`BlobChunk`]s, and their
//! checked reassembly.

use bytes::Bytes;
use tokio_stream::{Stream, StreamExt};
use tonic::Status;

use crate::{BLOB_CHUNK_BYTES, BlobChunk, BlobId, BlobKind};

/// Largest blob accepted (the weights of the largest encoders are a few hundred MB).
pub const MAX_BLOB_BYTES: u64 = 4 << 30;

/// Why a blob stream could not be reassembled.
#[derive(Debug, thiserror::Error)]
pub enum BlobError {
    /// The stream ended before its first chunk; holds the blob's name.
    #[error("the stream of {0} ended before its first chunk")]
    Empty(String),
    /// A chunk names another blob or another total length than the first.
    #[error("{blob}: chunk {found} in a stream of {expected}")]
    MixedIds {
        /// The blob, as [`describe`] names it.
        blob: String,
        /// The odd chunk's id and total length.
        found: String,
        /// The first chunk's id and total length.
        expected: String,
    },
    /// A chunk does not start where the previous one ended (missing or reordered chunks).
    #[error("{blob}: chunk at offset {found}, expected {expected}")]
    Offset {
        /// The blob, as [`describe`] names it.
        blob: String,
        /// Byte offset of the chunk.
        found: u64,
        /// Bytes received so far, where it should start.
        expected: u64,
    },
    /// The announced length exceeds [`MAX_BLOB_BYTES`].
    #[error("{blob}: {len} bytes announced, above the limit of {MAX_BLOB_BYTES}")]
    TooLarge {
        /// The blob, as [`describe`] names it.
        blob: String,
        /// Announced length, in bytes.
        len: u64,
    },
    /// The chunks add up to more or fewer bytes than announced.
    #[error("{blob}: {received} of {total} bytes received")]
    Length {
        /// The blob, as [`describe`] names it.
        blob: String,
        /// Bytes received (by the chunk that overflowed, or in all).
        received: u64,
        /// Announced length, in bytes.
        total: u64,
    },
    /// The stream itself failed: the status, and the blob's name.
    #[error("{blob}: {0}", blob = .1)]
    Transport(Status, String),
}

/// `kind@epoch`, for messages.
pub fn describe(id: &BlobId) -> String {
    let kind = BlobKind::try_from(id.kind)
        .map(|k| {
            k.as_str_name()
                .trim_start_matches("BLOB_KIND_")
                .to_lowercase()
        })
        .unwrap_or_else(|_| format!("kind {}", id.kind));
    match id.step {
        0 => format!("{kind} (epoch {})", id.epoch),
        step => format!("{kind} (epoch {}, step {step})", id.epoch),
    }
}

/// `data` cut into chunks of at most [`BLOB_CHUNK_BYTES`] (one empty chunk for empty data).
pub fn chunks(id: BlobId, data: Bytes) -> impl Iterator<Item = BlobChunk> + Send + 'static {
    let total = data.len();
    let count = total.div_ceil(BLOB_CHUNK_BYTES).max(1);
    (0..count).map(move |i| {
        let start = i * BLOB_CHUNK_BYTES;
        let end = (start + BLOB_CHUNK_BYTES).min(total);
        BlobChunk {
            id: Some(id),
            total_len: total as u64,
            offset: start as u64,
            data: data.slice(start..end),
        }
    })
}

/// A blob stream whose first chunk has arrived: what it names and announces, for the receiver
/// to rule on before it takes in any more (an upload too large for its kind is refused here,
/// not after buffering it).
pub struct IncomingBlob<S> {
    stream: S,
    first: BlobChunk,
    id: BlobId,
}

impl<S> IncomingBlob<S>
where
    S: Stream<Item = Result<BlobChunk, Status>> + Unpin,
{
    /// Waits for the first chunk; refuses a length above [`MAX_BLOB_BYTES`].
    pub async fn open(mut stream: S) -> Result<Self, BlobError> {
        let first = match stream.next().await {
            Some(chunk) => chunk.map_err(|s| BlobError::Transport(s, "blob".to_string()))?,
            None => return Err(BlobError::Empty("blob".to_string())),
        };
        let id = first.id.unwrap_or_default();
        if first.total_len > MAX_BLOB_BYTES {
            return Err(BlobError::TooLarge {
                blob: describe(&id),
                len: first.total_len,
            });
        }
        Ok(IncomingBlob { stream, first, id })
    }

    /// The blob the first chunk names.
    pub fn id(&self) -> BlobId {
        self.id
    }

    /// The length the first chunk announces, in bytes.
    pub fn total_len(&self) -> u64 {
        self.first.total_len
    }

    /// Receives the rest, checking that every chunk names this blob and that they tile its
    /// announced length exactly (so that it never holds more than announced).
    pub async fn read(self) -> Result<Vec<u8>, BlobError> {
        let IncomingBlob {
            mut stream,
            first,
            id,
        } = self;
        let name = describe(&id);
        let total = first.total_len;
        let mut data = Vec::with_capacity(total as usize);
        let mut next = Some(first);
        loop {
            let chunk = match next.take() {
                Some(chunk) => chunk,
                None => match stream.next().await {
                    Some(chunk) => chunk.map_err(|s| BlobError::Transport(s, name.clone()))?,
                    None => break,
                },
            };
            let chunk_id = chunk.id.unwrap_or_default();
            if chunk_id != id || chunk.total_len != total {
                return Err(BlobError::MixedIds {
                    found: format!("{} of {} bytes", describe(&chunk_id), chunk.total_len),
                    expected: format!("{name} of {total} bytes"),
                    blob: name,
                });
            }
            if chunk.offset != data.len() as u64 {
                return Err(BlobError::Offset {
                    blob: name,
                    found: chunk.offset,
                    expected: data.len() as u64,
                });
            }
            if data.len() as u64 + chunk.data.len() as u64 > total {
                return Err(BlobError::Length {
                    blob: name,
                    received: data.len() as u64 + chunk.data.len() as u64,
                    total,
                });
            }
            data.extend_from_slice(&chunk.data);
        }
        if data.len() as u64 != total {
            return Err(BlobError::Length {
                blob: name,
                received: data.len() as u64,
                total,
            });
        }
        Ok(data)
    }
}

/// Reassembles a stream of chunks whose announced length needs no ruling beyond
/// [`MAX_BLOB_BYTES`] (a download from the coordinator).
pub async fn collect<S>(stream: S) -> Result<(BlobId, Vec<u8>), BlobError>
where
    S: Stream<Item = Result<BlobChunk, Status>> + Unpin,
{
    let incoming = IncomingBlob::open(stream).await?;
    let id = incoming.id();
    Ok((id, incoming.read().await?))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn id() -> BlobId {
        BlobId {
            kind: BlobKind::CheckpointWeights as i32,
            epoch: 3,
            step: 12,
        }
    }

    async fn roundtrip(chunks: Vec<BlobChunk>) -> Result<(BlobId, Vec<u8>), BlobError> {
        collect(tokio_stream::iter(chunks.into_iter().map(Ok))).await
    }

    #[tokio::test]
    async fn chunks_reassemble() {
        for len in [0, 1, BLOB_CHUNK_BYTES, 2 * BLOB_CHUNK_BYTES + 7] {
            let data: Vec<u8> = (0..len).map(|i| (i % 251) as u8).collect();
            let parts: Vec<_> = chunks(id(), Bytes::from(data.clone())).collect();
            assert_eq!(parts.len(), len.div_ceil(BLOB_CHUNK_BYTES).max(1));
            let (got_id, got) = roundtrip(parts).await.unwrap();
            assert_eq!(got_id, id());
            assert_eq!(got, data);
        }
    }

    #[tokio::test]
    async fn broken_streams_are_refused() {
        let data = Bytes::from(vec![1u8; 2 * BLOB_CHUNK_BYTES + 1]);
        let mut parts: Vec<_> = chunks(id(), data.clone()).collect();
        parts.pop();
        let short = roundtrip(parts).await.unwrap_err().to_string();
        assert_eq!(
            short,
            format!(
                "checkpoint_weights (epoch 3, step 12): {} of {} bytes received",
                2 * BLOB_CHUNK_BYTES,
                2 * BLOB_CHUNK_BYTES + 1
            )
        );
        let mut parts: Vec<_> = chunks(id(), data.clone()).collect();
        parts.swap(0, 1);
        assert!(matches!(
            roundtrip(parts).await,
            Err(BlobError::Offset { .. })
        ));
        let mut parts: Vec<_> = chunks(id(), data).collect();
        parts[1].id = Some(BlobId {
            kind: BlobKind::CheckpointOptimizer as i32,
            ..id()
        });
        assert!(matches!(
            roundtrip(parts).await,
            Err(BlobError::MixedIds { .. })
        ));
        assert!(matches!(roundtrip(vec![]).await, Err(BlobError::Empty(_))));
    }
}
