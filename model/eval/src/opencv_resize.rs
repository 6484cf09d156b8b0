//! OpenCV's `cv2.resize` on single-channel float32 images, reproduced operation for operation
//! so that evaluations agree with Monodepth2's to float rounding.

/// Source index and interpolation weight of one output coordinate, as OpenCV's
/// `resizeGeneric_` computes them for `INTER_LINEAR`: centres aligned
/// (`(d + 0.5) * scale - 0.5`, in double, then float), clamped at the borders with weight 0.
fn linear_taps(dst_len: usize, src_len: usize) -> Vec<(usize, f32)> {
    let scale = 1.0 / (dst_len as f64 / src_len as f64);
    (0..dst_len)
        .map(|d| {
            let f = ((d as f64 + 0.5) * scale - 0.5) as f32;
            let s = f.floor();
            let frac = f - s;
            let s = s as i64;
            if s < 0 {
                (0, 0.0)
            } else if s >= src_len as i64 - 1 {
                (src_len - 1, 0.0)
            } else {
                (s as usize, frac)
            }
        })
        .collect()
}

/// `cv2.resize(src, (dst_w, dst_h))` (bilinear) of a row-major `src_h x src_w` image.
pub fn resize_linear(
    src: &[f32],
    src_h: usize,
    src_w: usize,
    dst_h: usize,
    dst_w: usize,
) -> Vec<f32> {
    assert_eq!(src.len(), src_h * src_w, "source is not {src_h} x {src_w}");
    let x_taps = linear_taps(dst_w, src_w);
    let y_taps = linear_taps(dst_h, src_h);
    // Horizontal pass per source row, then a vertical blend of two rows, as OpenCV does.
    let horizontal = |row: usize| -> Vec<f32> {
        let s = &src[row * src_w..(row + 1) * src_w];
        x_taps
            .iter()
            .map(|&(x, a)| {
                if x + 1 < src_w {
                    s[x] * (1.0 - a) + s[x + 1] * a
                } else {
                    s[x]
                }
            })
            .collect()
    };
    let rows: Vec<Vec<f32>> = (0..src_h).map(horizontal).collect();
    let mut out = Vec::with_capacity(dst_h * dst_w);
    for &(y, b) in &y_taps {
        let r0 = &rows[y];
        let r1 = &rows[(y + 1).min(src_h - 1)];
        out.extend(r0.iter().zip(r1).map(|(&p, &q)| p * (1.0 - b) + q * b));
    }
    out
}

/// `cv2.resize(src, (dst_w, dst_h), interpolation=cv2.INTER_NEAREST)`: source index
/// `floor(d * src / dst)`.
pub fn resize_nearest(
    src: &[f32],
    src_h: usize,
    src_w: usize,
    dst_h: usize,
    dst_w: usize,
) -> Vec<f32> {
    assert_eq!(src.len(), src_h * src_w, "source is not {src_h} x {src_w}");
    let index = |d: usize, dst: usize, src: usize| {
        let scale = 1.0 / (dst as f64 / src as f64);
        ((d as f64 * scale).floor() as usize).min(src - 1)
    };
    let xs: Vec<usize> = (0..dst_w).map(|x| index(x, dst_w, src_w)).collect();
    let mut out = Vec::with_capacity(dst_h * dst_w);
    for y in 0..dst_h {
        let row = index(y, dst_h, src_h) * src_w;
        out.extend(xs.iter().map(|&x| src[row + x]));
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn identity_and_known_values() {
        let src: Vec<f32> = (0..12).map(|v| v as f32).collect();
        assert_eq!(resize_linear(&src, 3, 4, 3, 4), src);
        assert_eq!(resize_nearest(&src, 3, 4, 3, 4), src);
        // Upsampling a 1x2 row [0, 1] to 1x4: centres at -0.25, 0.25, 0.75, 1.25 in source
        // pixels -> 0 (clamped), 0.25, 0.75, 1 (clamped).
        assert_eq!(
            resize_linear(&[0.0, 1.0], 1, 2, 1, 4),
            vec![0.0, 0.25, 0.75, 1.0]
        );
        assert_eq!(
            resize_nearest(&[0.0, 1.0], 1, 2, 1, 4),
            vec![0.0, 0.0, 1.0, 1.0]
        );
        // Halving averages pairs.
        assert_eq!(
            resize_linear(&[1.0, 3.0, 5.0, 7.0], 1, 4, 1, 2),
            vec![2.0, 6.0]
        );
    }
}
