//! `f32` values on the wire: little-endian, 4 bytes each.

use bytes::Bytes;

/// Values as wire bytes, each value computed by `value(i)`: one pass, through a small block
/// that stays in cache (no zero-filling of the output first).
fn encode_with(len: usize, mut value: impl FnMut(usize) -> f32) -> Bytes {
    const BLOCK: usize = 1024;
    let mut out = Vec::with_capacity(len * 4);
    let mut block = [0u8; BLOCK * 4];
    for start in (0..len).step_by(BLOCK) {
        let n = BLOCK.min(len - start);
        let bytes = &mut block[..n * 4];
        for (i, dst) in bytes.chunks_exact_mut(4).enumerate() {
            dst.copy_from_slice(&value(start + i).to_le_bytes());
        }
        out.extend_from_slice(bytes);
    }
    Bytes::from(out)
}

fn value(bytes: &[u8], i: usize) -> f32 {
    let b = &bytes[4 * i..4 * i + 4];
    f32::from_le_bytes([b[0], b[1], b[2], b[3]])
}

pub fn encode(values: &[f32]) -> Bytes {
    encode_with(values.len(), |i| values[i])
}

/// `local + bytes` on the wire, `local` untouched (a partial sum only passed on).
pub fn sum_encode(local: &[f32], bytes: &[u8]) -> Bytes {
    debug_assert_eq!(bytes.len(), local.len() * 4);
    encode_with(local.len(), |i| local[i] + value(bytes, i))
}

/// `dst = (dst + bytes) / n`, and the result on the wire.
pub fn mean_encode(dst: &mut [f32], bytes: &[u8], n: f32) -> Bytes {
    debug_assert_eq!(bytes.len(), dst.len() * 4);
    encode_with(dst.len(), |i| {
        let mean = (dst[i] + value(bytes, i)) / n;
        dst[i] = mean;
        mean
    })
}

/// `dst = bytes`; `bytes` holds exactly `dst.len()` values.
pub fn copy_into(dst: &mut [f32], bytes: &[u8]) {
    debug_assert_eq!(bytes.len(), dst.len() * 4);
    for (d, b) in dst.iter_mut().zip(bytes.chunks_exact(4)) {
        *d = f32::from_le_bytes([b[0], b[1], b[2], b[3]]);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn roundtrip_and_add() {
        let a = [1.5f32, -0.0, f32::MAX, 3.25e-39];
        let bytes = encode(&a);
        assert_eq!(bytes.len(), 16);
        let mut copy = [0f32; 4];
        copy_into(&mut copy, &bytes);
        assert_eq!(copy.map(f32::to_bits), a.map(f32::to_bits));
        let local = [1f32, 2.0, 0.0, 0.0];
        let incoming = encode(&[0.5, 0.25, 1.0, -1.0]);
        let sum = sum_encode(&local, &incoming);
        copy_into(&mut copy, &sum);
        assert_eq!(copy, [1.5, 2.25, 1.0, -1.0]);
        let mut mean = local;
        let wire = mean_encode(&mut mean, &incoming, 2.0);
        assert_eq!(mean, [0.75, 1.125, 0.5, -0.5]);
        copy_into(&mut copy, &wire);
        assert_eq!(copy, mean);
        // Longer than one block.
        let long: Vec<f32> = (0..2500).map(|i| i as f32 * 0.5).collect();
        let mut back = vec![0f32; long.len()];
        copy_into(&mut back, &encode(&long));
        assert_eq!(back, long);
    }
}
