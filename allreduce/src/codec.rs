//! `f32` values on the wire: little-endian, 4 bytes each.

use bytes::Bytes;

pub fn encode(values: &[f32]) -> Bytes {
    let mut out = vec![0u8; values.len() * 4];
    for (dst, v) in out.chunks_exact_mut(4).zip(values) {
        dst.copy_from_slice(&v.to_le_bytes());
    }
    Bytes::from(out)
}

fn values(bytes: &[u8]) -> impl Iterator<Item = f32> + '_ {
    bytes
        .chunks_exact(4)
        .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
}

/// `dst += bytes`, element-wise; `bytes` holds exactly `dst.len()` values.
pub fn add_into(dst: &mut [f32], bytes: &[u8]) {
    debug_assert_eq!(bytes.len(), dst.len() * 4);
    for (d, v) in dst.iter_mut().zip(values(bytes)) {
        *d += v;
    }
}

/// `dst = bytes`; `bytes` holds exactly `dst.len()` values.
pub fn copy_into(dst: &mut [f32], bytes: &[u8]) {
    debug_assert_eq!(bytes.len(), dst.len() * 4);
    for (d, v) in dst.iter_mut().zip(values(bytes)) {
        *d = v;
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
        let mut sum = [1f32, 2.0, 0.0, 0.0];
        add_into(&mut sum, &encode(&[0.5, 0.25, 1.0, -1.0]));
        assert_eq!(sum, [1.5, 2.25, 1.0, -1.0]);
    }
}
