//! Maps as pictures. A disparity map in magma, normalised as Monodepth2's `test_simple.py`
//! does: `Normalize(vmin=disp.min(), vmax=np.percentile(disp, 95))`, values outside clipped.
//! Signed maps (offsets) in red-blue, symmetric about 0.
//!
//! The 256 bins are matplotlib's; the colours are `colorous`' (d3's tables of matplotlib's,
//! evaluated through a B-spline), within two levels of what matplotlib's
//! `(to_rgba(x) * 255).astype(np.uint8)` gives for magma.

use image::RgbImage;

/// Colours of matplotlib's 256-entry `ListedColormap`s.
const LEVELS: usize = 256;

/// The picture of a row-major `height x width` disparity map.
pub fn magma(disp: &[f32], height: usize, width: usize) -> RgbImage {
    assert_eq!(
        disp.len(),
        height * width,
        "disparity is not {height} x {width}"
    );
    let lut: Vec<[u8; 3]> = (0..LEVELS)
        .map(|i| colorous::MAGMA.eval_rational(i, LEVELS).as_array())
        .collect();
    let vmin = disp.iter().copied().fold(f32::INFINITY, f32::min);
    let vmax = percentile(disp, 95.0);
    let pixels = disp
        .iter()
        .flat_map(|&d| lut[level(d, vmin, vmax)])
        .collect();
    RgbImage::from_raw(width as u32, height as u32, pixels).expect("3 bytes a pixel")
}

/// The picture of a row-major `height x width` signed map in ColorBrewer's red-blue: 0 is
/// the middle's near-white, the largest magnitude either way the deepest red (negative) or
/// blue (positive), so that equal magnitudes read alike on both sides.
pub fn red_blue(values: &[f32], height: usize, width: usize) -> RgbImage {
    assert_eq!(
        values.len(),
        height * width,
        "map is not {height} x {width}"
    );
    let lut: Vec<[u8; 3]> = (0..LEVELS)
        .map(|i| colorous::RED_BLUE.eval_rational(i, LEVELS).as_array())
        .collect();
    let largest = values.iter().fold(0f32, |m, v| m.max(v.abs()));
    // An all-zero map is all middle, not (as an empty range normalises) all lowest.
    let middle = |v: f32| match largest > 0.0 {
        true => level(v, -largest, largest),
        false => LEVELS / 2,
    };
    let pixels = values.iter().flat_map(|&v| lut[middle(v)]).collect();
    RgbImage::from_raw(width as u32, height as u32, pixels).expect("3 bytes a pixel")
}

/// The colour index matplotlib picks: `floor(t * 256)` of the normalised value, with values
/// below and above the range taking the end colours (its default under/over colours), and
/// everything at the lowest colour when the range is empty (`Normalize` then gives 0).
fn level(d: f32, vmin: f32, vmax: f32) -> usize {
    if vmax <= vmin {
        return 0;
    }
    let t = (d - vmin) / (vmax - vmin);
    ((t * LEVELS as f32).floor().max(0.0) as usize).min(LEVELS - 1)
}

/// NumPy's default (`linear`) percentile: the value at rank `q / 100 * (n - 1)` of the sorted
/// values, interpolated between its neighbours.
fn percentile(values: &[f32], q: f64) -> f32 {
    let rank = q / 100.0 * (values.len() - 1) as f64;
    let below = rank.floor() as usize;
    let mut v = values.to_vec();
    let (_, &mut lo, upper) = v.select_nth_unstable_by(below, f32::total_cmp);
    // The next value in sorted order is the smallest of those above.
    let hi = upper.iter().copied().reduce(f32::min).unwrap_or(lo);
    let frac = rank - below as f64;
    (f64::from(lo) + (f64::from(hi) - f64::from(lo)) * frac) as f32
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn numpy_percentiles() {
        let v = [5.0, 1.0, 4.0, 2.0, 3.0];
        assert_eq!(percentile(&v, 50.0), 3.0);
        assert_eq!(percentile(&v, 100.0), 5.0);
        assert_eq!(percentile(&v, 0.0), 1.0);
        // np.percentile([1, 2, 3, 4, 5], 95) == 4.8
        assert!((percentile(&v, 95.0) - 4.8).abs() < 1e-6);
        assert_eq!(percentile(&[7.0], 95.0), 7.0);
    }

    #[test]
    fn levels_clip_at_both_ends() {
        assert_eq!(level(0.0, 0.0, 1.0), 0);
        assert_eq!(level(0.5, 0.0, 1.0), 128);
        assert_eq!(level(1.0, 0.0, 1.0), 255);
        assert_eq!(level(3.0, 0.0, 1.0), 255);
        assert_eq!(level(-1.0, 0.0, 1.0), 0);
        assert_eq!(level(2.0, 2.0, 2.0), 0);
    }

    #[test]
    fn agrees_with_matplotlib_within_two_levels() {
        // matplotlib's _magma_data entries 0, 128 and 255, as test_simple.py turns them to bytes.
        let reference = [
            (0, [0.001462, 0.000466, 0.013866]),
            (128, [0.716387, 0.214982, 0.475290]),
            (255, [0.987053, 0.991438, 0.749504]),
        ];
        for (index, rgb) in reference {
            let ours = colorous::MAGMA.eval_rational(index, LEVELS).as_array();
            for (c, v) in ours.iter().zip(rgb) {
                let theirs = (v * 255.0_f64) as u8;
                assert!(
                    c.abs_diff(theirs) <= 2,
                    "entry {index}: {ours:?} vs {rgb:?}"
                );
            }
        }
    }

    /// Zero sits in the pale middle, and opposite offsets of one size take the two ends.
    #[test]
    fn red_blue_is_symmetric_about_zero() {
        let img = red_blue(&[-2.0, 0.0, 2.0, 1.0], 1, 4);
        let [left, zero, right, half] = [0, 1, 2, 3].map(|x| img.get_pixel(x, 0).0);
        assert!(left[0] > 90 && left[2] < 60, "deep red: {left:?}");
        assert!(right[2] > 90 && right[0] < 60, "deep blue: {right:?}");
        assert!(zero.iter().all(|&c| c > 200), "pale: {zero:?}");
        assert!(half[2] > half[0] && half != right, "paler blue: {half:?}");
        let flat = red_blue(&[0.0; 4], 2, 2);
        assert!(flat.pixels().all(|p| p.0 == zero), "all zero is all pale");
    }

    #[test]
    fn far_is_dark_and_near_is_bright() {
        let disp: Vec<f32> = (0..100).map(|i| i as f32).collect();
        let img = magma(&disp, 10, 10);
        let far = img.get_pixel(0, 0).0;
        let near = img.get_pixel(9, 9).0;
        assert!(far.iter().all(|&c| c < 10), "{far:?}");
        assert!(near[0] > 240 && near[2] > 150, "{near:?}");
    }
}
