//! `f32` values on the wire: little-endian, 4 bytes each.

use bytes::Bytes;

// The wire format is the in-memory one of little-endian machines, so values go out without
// being converted or copied byte by byte.
const _: () = assert!(
    cfg!(target_endian = "little"),
    "the ring sends f32 as little-endian"
);

/// Values handed to the transport as they lie in memory: no copy into a byte buffer.
struct WireValues(Vec<f32>);

impl AsRef<[u8]> for WireValues {
    fn as_ref(&self) -> &[u8] {
        bytemuck::cast_slice(&self.0)
    }
}

fn wire(values: Vec<f32>) -> Bytes {
    Bytes::from_owner(WireValues(values))
}

fn read(bytes: &[u8]) -> f32 {
    f32::from_le_bytes(bytes.try_into().expect("4 bytes"))
}

pub fn encode(values: &[f32]) -> Bytes {
    wire(values.to_vec())
}

/// `local + bytes` on the wire, `local` untouched (a partial sum only passed on).
pub fn sum_encode(local: &[f32], bytes: &[u8]) -> Bytes {
    debug_assert_eq!(bytes.len(), local.len() * 4);
    wire(
        local
            .iter()
            .zip(bytes.chunks_exact(4))
            .map(|(v, b)| v + read(b))
            .collect(),
    )
}

/// `dst = (dst + bytes) / n`, the result on the wire, and whether every value is finite.
pub fn mean_encode(dst: &mut [f32], bytes: &[u8], n: f32) -> (Bytes, bool) {
    debug_assert_eq!(bytes.len(), dst.len() * 4);
    let mut finite = true;
    for (d, b) in dst.iter_mut().zip(bytes.chunks_exact(4)) {
        *d = (*d + read(b)) / n;
        finite &= d.is_finite();
    }
    (encode(dst), finite)
}

/// `dst = bytes` (`bytes` holds exactly `dst.len()` values); whether every value is finite.
/// The finiteness check rides along with the copy: a pass of its own over the whole buffer
/// is memory-bound and cost an eighth of an all-reduce.
pub fn copy_into(dst: &mut [f32], bytes: &[u8]) -> bool {
    debug_assert_eq!(bytes.len(), dst.len() * 4);
    let mut finite = true;
    for (d, b) in dst.iter_mut().zip(bytes.chunks_exact(4)) {
        *d = read(b);
        finite &= d.is_finite();
    }
    finite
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
        assert!(copy_into(&mut copy, &bytes));
        assert_eq!(copy.map(f32::to_bits), a.map(f32::to_bits));
        assert!(!copy_into(
            &mut copy,
            &encode(&[1.0, f32::NAN, 0.0, f32::INFINITY])
        ));
        let local = [1f32, 2.0, 0.0, 0.0];
        let incoming = encode(&[0.5, 0.25, 1.0, -1.0]);
        let sum = sum_encode(&local, &incoming);
        copy_into(&mut copy, &sum);
        assert_eq!(copy, [1.5, 2.25, 1.0, -1.0]);
        let mut mean = local;
        let (wire, finite) = mean_encode(&mut mean, &incoming, 2.0);
        assert!(finite);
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
