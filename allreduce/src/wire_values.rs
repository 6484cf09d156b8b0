//! Values on the wire: `f32`, or rounded to a half-width format, little-endian.
//!
//! The arithmetic is always `f32`. A half-width wire rounds (to nearest, ties to even) what it
//! carries: each partial sum as it is passed on, and the mean on the rank that computes it,
//! which keeps the rounded value too, so that every rank still ends with the same bits.

use bytes::Bytes;
use half::slice::HalfFloatSliceExt;
use half::{bf16, f16};

// The wire format is the in-memory one of little-endian machines, so values go out without
// being converted or copied byte by byte.
const _: () = assert!(
    cfg!(target_endian = "little"),
    "the ring sends values as little-endian"
);

/// The format gradients travel in between ranks.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum WireDtype {
    /// The values as they are: the all-reduce is exact up to the order of the sum.
    #[default]
    F32,
    /// bfloat16: half the bytes, `f32`'s range, 8 bits of mantissa.
    Bf16,
    /// IEEE half: half the bytes, 11 bits of mantissa, values beyond 65504 overflow (and
    /// fail the all-reduce as not finite).
    F16,
}

/// One format: its unit on the wire, the conversions, and the ring's four operations, value
/// by value unless the format does better.
trait Format: Sized {
    type Unit: bytemuck::Pod + Send + Sync;
    fn encode(value: f32) -> Self::Unit;
    fn decode(bytes: &[u8]) -> f32;
    /// `value` as a rank reads it off the wire.
    fn round(value: f32) -> f32 {
        Self::decode(bytemuck::bytes_of(&Self::encode(value)))
    }

    fn encode_all(values: &[f32]) -> Bytes {
        wire::<Self>(values.iter().copied())
    }

    fn sum_encode(local: &[f32], bytes: &[u8]) -> Bytes {
        wire::<Self>(local.iter().zip(read::<Self>(bytes)).map(|(v, b)| v + b))
    }

    fn mean_encode(dst: &mut [f32], bytes: &[u8], n: f32) -> (Bytes, bool) {
        let mut finite = true;
        for (d, b) in dst.iter_mut().zip(read::<Self>(bytes)) {
            // Kept as the others will read it.
            *d = Self::round((*d + b) / n);
            finite &= d.is_finite();
        }
        (wire::<Self>(dst.iter().copied()), finite)
    }

    fn copy_into(dst: &mut [f32], bytes: &[u8]) -> bool {
        let mut finite = true;
        for (d, b) in dst.iter_mut().zip(read::<Self>(bytes)) {
            *d = b;
            finite &= d.is_finite();
        }
        finite
    }
}

struct Full;
struct Brain;
struct Half;

impl Format for Full {
    type Unit = f32;
    fn encode(value: f32) -> f32 {
        value
    }
    fn decode(bytes: &[u8]) -> f32 {
        f32::from_le_bytes(bytes.try_into().expect("4 bytes"))
    }
}

impl Format for Brain {
    type Unit = u16;
    fn encode(value: f32) -> u16 {
        bf16::from_f32(value).to_bits()
    }
    fn decode(bytes: &[u8]) -> f32 {
        bf16::from_bits(u16::from_le_bytes(bytes.try_into().expect("2 bytes"))).to_f32()
    }
}

/// f16 a block at a time: the CPU's F16C instructions convert several values at once, where
/// `half`'s per-value conversion checks for them on every call (3x slower than this).
impl Format for Half {
    type Unit = u16;
    fn encode(value: f32) -> u16 {
        f16::from_f32(value).to_bits()
    }
    fn decode(bytes: &[u8]) -> f32 {
        f16::from_bits(u16::from_le_bytes(bytes.try_into().expect("2 bytes"))).to_f32()
    }

    fn encode_all(values: &[f32]) -> Bytes {
        let mut out = Vec::with_capacity(values.len());
        for block in values.chunks(BLOCK) {
            Half::encode_block(block, &mut out);
        }
        Bytes::from_owner(WireUnits(out))
    }

    fn sum_encode(local: &[f32], bytes: &[u8]) -> Bytes {
        let mut out = Vec::with_capacity(local.len());
        let mut incoming = [0f32; BLOCK];
        for (local, bytes) in local.chunks(BLOCK).zip(bytes.chunks(2 * BLOCK)) {
            let incoming = &mut incoming[..local.len()];
            Half::decode_block(bytes, incoming);
            for (i, l) in incoming.iter_mut().zip(local) {
                *i += l;
            }
            Half::encode_block(incoming, &mut out);
        }
        Bytes::from_owner(WireUnits(out))
    }

    fn mean_encode(dst: &mut [f32], bytes: &[u8], n: f32) -> (Bytes, bool) {
        let mut out = Vec::with_capacity(dst.len());
        let mut incoming = [0f32; BLOCK];
        let mut finite = true;
        for (dst, bytes) in dst.chunks_mut(BLOCK).zip(bytes.chunks(2 * BLOCK)) {
            let incoming = &mut incoming[..dst.len()];
            Half::decode_block(bytes, incoming);
            for (d, i) in dst.iter_mut().zip(incoming.iter()) {
                *d = (*d + i) / n;
            }
            let start = out.len();
            Half::encode_block(dst, &mut out);
            // Kept as the others will read it.
            Half::decode_block(bytemuck::cast_slice(&out[start..]), dst);
            finite &= dst.iter().all(|d| d.is_finite());
        }
        (Bytes::from_owner(WireUnits(out)), finite)
    }

    fn copy_into(dst: &mut [f32], bytes: &[u8]) -> bool {
        let mut finite = true;
        for (dst, bytes) in dst.chunks_mut(BLOCK).zip(bytes.chunks(2 * BLOCK)) {
            Half::decode_block(bytes, dst);
            finite &= dst.iter().all(|d| d.is_finite());
        }
        finite
    }
}

/// Values [`Half`] converts at a time: a few KiB, in the L1 cache.
const BLOCK: usize = 1024;

impl Half {
    /// `bytes` (at most [`BLOCK`] units, any alignment) as f32 into `out`, as many values.
    fn decode_block(bytes: &[u8], out: &mut [f32]) {
        let mut units = [f16::ZERO; BLOCK];
        let units = &mut units[..out.len()];
        for (u, b) in units.iter_mut().zip(bytes.chunks_exact(2)) {
            *u = f16::from_bits(u16::from_le_bytes([b[0], b[1]]));
        }
        units.convert_to_f32_slice(out);
    }

    /// `values` (at most [`BLOCK`]) appended to `out` as f16 bits.
    fn encode_block(values: &[f32], out: &mut Vec<u16>) {
        let mut units = [f16::ZERO; BLOCK];
        let units = &mut units[..values.len()];
        units.convert_from_f32_slice(values);
        out.extend(units.iter().map(|u| u.to_bits()));
    }
}

/// Units handed to the transport as they lie in memory: no copy into a byte buffer.
struct WireUnits<U>(Vec<U>);

impl<U: bytemuck::Pod> AsRef<[u8]> for WireUnits<U> {
    fn as_ref(&self) -> &[u8] {
        bytemuck::cast_slice(&self.0)
    }
}

fn wire<F: Format>(values: impl Iterator<Item = f32>) -> Bytes {
    Bytes::from_owner(WireUnits(values.map(F::encode).collect::<Vec<_>>()))
}

fn read<'a, F: Format + 'a>(bytes: &'a [u8]) -> impl Iterator<Item = f32> + 'a {
    bytes
        .chunks_exact(std::mem::size_of::<F::Unit>())
        .map(F::decode)
}

/// `$call` of the format `$dtype` names.
macro_rules! in_format {
    ($dtype:expr, $call:ident($($arg:expr),*)) => {
        match $dtype {
            WireDtype::F32 => Full::$call($($arg),*),
            WireDtype::Bf16 => Brain::$call($($arg),*),
            WireDtype::F16 => Half::$call($($arg),*),
        }
    };
}

impl WireDtype {
    /// Bytes a value takes on the wire.
    pub fn size(self) -> usize {
        match self {
            WireDtype::F32 => 4,
            WireDtype::Bf16 | WireDtype::F16 => 2,
        }
    }

    pub(crate) fn encode(self, values: &[f32]) -> Bytes {
        in_format!(self, encode_all(values))
    }

    /// `local + bytes` on the wire, `local` untouched (a partial sum only passed on).
    pub(crate) fn sum_encode(self, local: &[f32], bytes: &[u8]) -> Bytes {
        debug_assert_eq!(bytes.len(), local.len() * self.size());
        in_format!(self, sum_encode(local, bytes))
    }

    /// `dst = (dst + bytes) / n` as the wire carries it, the result on the wire, and whether
    /// every value is finite.
    pub(crate) fn mean_encode(self, dst: &mut [f32], bytes: &[u8], n: f32) -> (Bytes, bool) {
        debug_assert_eq!(bytes.len(), dst.len() * self.size());
        in_format!(self, mean_encode(dst, bytes, n))
    }

    /// `dst = bytes` (`bytes` holds exactly `dst.len()` values); whether every value is
    /// finite. The finiteness check rides along with the copy: a pass of its own over the
    /// whole buffer is memory-bound and cost an eighth of an all-reduce.
    pub(crate) fn copy_into(self, dst: &mut [f32], bytes: &[u8]) -> bool {
        debug_assert_eq!(bytes.len(), dst.len() * self.size());
        in_format!(self, copy_into(dst, bytes))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const ALL: [WireDtype; 3] = [WireDtype::F32, WireDtype::Bf16, WireDtype::F16];

    #[test]
    fn f32_values_travel_exactly() {
        let f32 = WireDtype::F32;
        let a = [1.5f32, -0.0, f32::MAX, 3.25e-39];
        let bytes = f32.encode(&a);
        assert_eq!(bytes.len(), 16);
        let mut copy = [0f32; 4];
        assert!(f32.copy_into(&mut copy, &bytes));
        assert_eq!(copy.map(f32::to_bits), a.map(f32::to_bits));
        let not_finite = f32.encode(&[1.0, f32::NAN, 0.0, f32::INFINITY]);
        assert!(!f32.copy_into(&mut copy, &not_finite));
        // Longer than one block.
        let long: Vec<f32> = (0..2500).map(|i| i as f32 * 0.5).collect();
        let mut back = vec![0f32; long.len()];
        f32.copy_into(&mut back, &f32.encode(&long));
        assert_eq!(back, long);
    }

    /// Values every format holds exactly: sums and means as in f32, in each format's size.
    #[test]
    fn sums_and_means_are_f32_arithmetic_in_every_format() {
        for dtype in ALL {
            let local = [1f32, 2.0, 0.0, 0.0];
            let incoming = dtype.encode(&[0.5, 0.25, 1.0, -1.0]);
            assert_eq!(incoming.len(), 4 * dtype.size(), "{dtype:?}");
            let mut copy = [0f32; 4];
            dtype.copy_into(&mut copy, &dtype.sum_encode(&local, &incoming));
            assert_eq!(copy, [1.5, 2.25, 1.0, -1.0], "{dtype:?}");
            let mut mean = local;
            let (wire, finite) = dtype.mean_encode(&mut mean, &incoming, 2.0);
            assert!(finite);
            assert_eq!(mean, [0.75, 1.125, 0.5, -0.5], "{dtype:?}");
            dtype.copy_into(&mut copy, &wire);
            assert_eq!(copy, mean, "{dtype:?}");
        }
    }

    /// 1 + 2^-10 is exact in f16 and rounds to 1 in bf16 (8 mantissa bits); 1 + 3 * 2^-9
    /// rounds to the even neighbour 1 + 2^-7 in bf16. The mean's owner keeps what the others
    /// receive; f16 overflows past 65504 and says so.
    #[test]
    fn half_widths_round_to_nearest_even_and_the_owner_keeps_the_rounded_mean() {
        let value = 1.0 + 2f32.powi(-10);
        let tie = 1.0 + 3.0 * 2f32.powi(-9);
        for (dtype, expected) in [
            (WireDtype::F16, [value, tie]),
            (WireDtype::Bf16, [1.0, 1.0 + 2f32.powi(-7)]),
        ] {
            let mut copy = [0f32; 2];
            dtype.copy_into(&mut copy, &dtype.encode(&[value, tie]));
            assert_eq!(copy, expected, "{dtype:?}");
            let mut owner = [2.0 * value, 2.0 * tie];
            let zeros = dtype.encode(&[0.0, 0.0]);
            let (wire, _) = dtype.mean_encode(&mut owner, &zeros, 2.0);
            dtype.copy_into(&mut copy, &wire);
            assert_eq!(owner.map(f32::to_bits), copy.map(f32::to_bits), "{dtype:?}");
            assert_eq!(owner, expected, "{dtype:?}");
        }
        let mut big = [70000.0f32];
        let (_, finite) = WireDtype::F16.mean_encode(&mut big, &WireDtype::F16.encode(&[0.0]), 1.0);
        assert!(!finite && big[0].is_infinite());
        let mut big = [70000.0f32];
        let (_, finite) =
            WireDtype::Bf16.mean_encode(&mut big, &WireDtype::Bf16.encode(&[0.0]), 1.0);
        assert!(finite);
    }

    /// f16's blocks (over several of them and a partial one) give what converting each value
    /// alone gives, in every operation.
    #[test]
    fn f16_blocks_convert_as_each_value_alone() {
        let f16 = WireDtype::F16;
        let values: Vec<f32> = (0..2500)
            .map(|i| (i as f32 * 0.731).sin() * 300.0)
            .collect();
        let alone = |v: f32| half::f16::from_f32(v).to_f32();
        let mut back = vec![0f32; values.len()];
        assert!(f16.copy_into(&mut back, &f16.encode(&values)));
        assert!(back.iter().zip(&values).all(|(b, &v)| *b == alone(v)));
        let mut sums = vec![0f32; values.len()];
        f16.copy_into(&mut sums, &f16.sum_encode(&values, &f16.encode(&values)));
        let expected = values.iter().map(|&v| alone(v + alone(v)));
        assert!(sums.iter().zip(expected).all(|(s, e)| *s == e));
        let mut mean = values.clone();
        let (wire, finite) = f16.mean_encode(&mut mean, &f16.encode(&values), 2.0);
        assert!(finite);
        let expected: Vec<f32> = values
            .iter()
            .map(|&v| alone((v + alone(v)) / 2.0))
            .collect();
        assert_eq!(mean, expected);
        f16.copy_into(&mut back, &wire);
        assert_eq!(back, expected);
    }
}
