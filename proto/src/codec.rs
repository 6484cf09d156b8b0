//! prost encoding with buffers sized for megabyte chunks: tonic's defaults (8 KiB buffers
//! grown in 8 KiB steps, batches of 32 KiB) cost a reallocation and a copy every few
//! kilobytes of a weights or gradient chunk.

use std::marker::PhantomData;

use tonic::codec::{BufferSettings, Codec};
use tonic_prost::{ProstCodec, ProstDecoder, ProstEncoder};

/// Initial size and growth step of the encode and decode buffers.
pub const BUFFER_BYTES: usize = 256 << 10;
/// Bytes of ready messages batched into one write.
pub const YIELD_BYTES: usize = 4 << 20;

/// The codec of every generated service (`codec_path` in `build.rs`).
#[derive(Debug)]
pub struct ChunkCodec<T, U>(PhantomData<(T, U)>);

impl<T, U> Default for ChunkCodec<T, U> {
    fn default() -> Self {
        ChunkCodec(PhantomData)
    }
}

impl<T, U> Codec for ChunkCodec<T, U>
where
    T: prost::Message + Send + 'static,
    U: prost::Message + Default + Send + 'static,
{
    type Encode = T;
    type Decode = U;
    type Encoder = ProstEncoder<T>;
    type Decoder = ProstDecoder<U>;

    fn encoder(&mut self) -> Self::Encoder {
        ProstCodec::<T, U>::raw_encoder(BufferSettings::new(BUFFER_BYTES, YIELD_BYTES))
    }

    fn decoder(&mut self) -> Self::Decoder {
        ProstCodec::<T, U>::raw_decoder(BufferSettings::new(BUFFER_BYTES, YIELD_BYTES))
    }
}
