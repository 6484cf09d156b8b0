//! Training augmentation, drawn once per triplet (METHOD.md, as Monodepth2): a horizontal flip
//! with p = 0.5 and a colour jitter with p = 0.5 (brightness, contrast and saturation factors in
//! [0.8, 1.2], hue shift in [-0.1, 0.1], applied in a random order as torchvision's
//! `ColorJitter`). The same draw applies to all three frames.

use rand::Rng;
use rand::seq::SliceRandom;

/// One colour adjustment of torchvision's `ColorJitter`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum ColorOp {
    /// Multiplies every value by the factor.
    Brightness(f32),
    /// Blends every value with the image's mean gray by the factor (1 leaves the image alone).
    Contrast(f32),
    /// Blends every pixel with its own gray by the factor (0 gives grayscale).
    Saturation(f32),
    /// Rotates the hue by this fraction of a full turn.
    Hue(f32),
}

/// The four adjustments in the order they apply.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ColorJitter {
    /// The adjustments, in the order they apply.
    pub ops: [ColorOp; 4],
}

/// What happens to one triplet.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Augmentation {
    /// Mirror all three frames left to right.
    pub flip: bool,
    /// The colour jitter, if one was drawn.
    pub jitter: Option<ColorJitter>,
}

impl Augmentation {
    /// No flip, no jitter: what validation and evaluation use.
    pub const NONE: Augmentation = Augmentation {
        flip: false,
        jitter: None,
    };

    /// Draws the flip and the jitter (each with p = 0.5) for one triplet.
    pub fn sample(rng: &mut impl Rng) -> Self {
        let do_jitter = rng.random_bool(0.5);
        let flip = rng.random_bool(0.5);
        let jitter = do_jitter.then(|| ColorJitter::sample(rng));
        Augmentation { flip, jitter }
    }
}

impl ColorJitter {
    /// Draws the four factors and their order, as torchvision's `ColorJitter.get_params`.
    pub fn sample(rng: &mut impl Rng) -> Self {
        let mut ops = [
            ColorOp::Brightness(rng.random_range(0.8..=1.2)),
            ColorOp::Contrast(rng.random_range(0.8..=1.2)),
            ColorOp::Saturation(rng.random_range(0.8..=1.2)),
            ColorOp::Hue(rng.random_range(-0.1..=0.1)),
        ];
        ops.shuffle(rng);
        ColorJitter { ops }
    }

    /// Adjusts one planar `[3, H, W]` image in [0, 1] in place.
    pub fn apply(&self, image: &mut [f32]) {
        let plane = image.len() / 3;
        for op in self.ops {
            match op {
                ColorOp::Brightness(f) => {
                    for v in image.iter_mut() {
                        *v = unit(*v * f);
                    }
                }
                ColorOp::Contrast(f) => {
                    let (r, g, b) = planes(image, plane);
                    let sum: f64 = r
                        .iter()
                        .zip(g.iter())
                        .zip(b.iter())
                        .map(|((&r, &g), &b)| f64::from(gray(r, g, b)))
                        .sum();
                    let mean = (sum / plane as f64) as f32;
                    for v in image.iter_mut() {
                        *v = blend(*v, mean, f);
                    }
                }
                ColorOp::Saturation(f) => {
                    let (r, g, b) = planes(image, plane);
                    for ((r, g), b) in r.iter_mut().zip(g.iter_mut()).zip(b.iter_mut()) {
                        let y = gray(*r, *g, *b);
                        *r = blend(*r, y, f);
                        *g = blend(*g, y, f);
                        *b = blend(*b, y, f);
                    }
                }
                ColorOp::Hue(shift) => {
                    let (r, g, b) = planes(image, plane);
                    for ((r, g), b) in r.iter_mut().zip(g.iter_mut()).zip(b.iter_mut()) {
                        [*r, *g, *b] = shift_hue([*r, *g, *b], shift);
                    }
                }
            }
        }
    }
}

/// The red, green and blue planes of a planar image.
fn planes(image: &mut [f32], plane: usize) -> (&mut [f32], &mut [f32], &mut [f32]) {
    let (r, rest) = image.split_at_mut(plane);
    let (g, b) = rest.split_at_mut(plane);
    (r, g, b)
}

// Comparison-based min / max / clamp: `f32::max` and friends also order NaNs, which costs
// extra instructions per lane in these hot loops; pixel values are never NaN.
fn max(a: f32, b: f32) -> f32 {
    if a > b { a } else { b }
}

fn min(a: f32, b: f32) -> f32 {
    if a < b { a } else { b }
}

fn unit(v: f32) -> f32 {
    min(max(v, 0.0), 1.0)
}

/// torchvision's `rgb_to_grayscale` weights.
fn gray(r: f32, g: f32, b: f32) -> f32 {
    0.2989 * r + 0.587 * g + 0.114 * b
}

/// torchvision's `_blend`: `factor * x + (1 - factor) * other`, clamped to [0, 1].
fn blend(x: f32, other: f32, factor: f32) -> f32 {
    unit(factor * x + (1.0 - factor) * other)
}

/// Rotates the hue by `shift` turns through HSV, as torchvision's `adjust_hue` on tensors.
/// Written without branches (selects only) so the per-pixel loop vectorises.
fn shift_hue([r, g, b]: [f32; 3], shift: f32) -> [f32; 3] {
    let value = max(max(r, g), b);
    let chroma = value - min(min(r, g), b);
    let inv_chroma = if chroma > 0.0 { 1.0 / chroma } else { 0.0 };
    let saturation = if value > 0.0 { chroma / value } else { 0.0 };
    // Hue in sixths of a turn, in [-1, 5).
    let h6 = if value == r {
        (g - b) * inv_chroma
    } else if value == g {
        2.0 + (b - r) * inv_chroma
    } else {
        4.0 + (r - g) * inv_chroma
    };
    // h6 / 6 + shift lies in [-1/6 - 0.1, 5/6 + 0.1]: one conditional add wraps it into
    // [0, 1) (a `floor` would be a libm call here, and stop the loop vectorising).
    let h = h6 / 6.0 + shift;
    let h = if h < 0.0 { h + 1.0 } else { h };
    let h6 = h * 6.0;
    // HSV to RGB: channel n is v * (1 - s * clamp(min(k, 4 - k), 0, 1)), k = (n + h6) mod 6,
    // which is torchvision's p / q / t table written per channel.
    let channel = |n: f32| {
        let k = n + h6;
        let k = if k >= 6.0 { k - 6.0 } else { k };
        let ramp = unit(min(k, 4.0 - k));
        unit(value * (1.0 - saturation * ramp))
    };
    [channel(5.0), channel(3.0), channel(1.0)]
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    fn image() -> Vec<f32> {
        // Two pixels, planar: (0.9, 0.2, 0.1) and (0.3, 0.6, 0.5).
        vec![0.9, 0.3, 0.2, 0.6, 0.1, 0.5]
    }

    #[test]
    fn neutral_factors_change_nothing() {
        let jitter = ColorJitter {
            ops: [
                ColorOp::Hue(0.0),
                ColorOp::Brightness(1.0),
                ColorOp::Contrast(1.0),
                ColorOp::Saturation(1.0),
            ],
        };
        let mut img = image();
        jitter.apply(&mut img);
        for (a, b) in img.iter().zip(image()) {
            assert!((a - b).abs() < 1e-6, "{img:?}");
        }
    }

    #[test]
    fn ops_match_their_definitions() {
        let mut img = image();
        ColorJitter {
            ops: [ColorOp::Brightness(1.2); 4],
        }
        .apply(&mut img);
        // 0.9 * 1.2^4 clamps to 1; 0.1 * 1.2^4 = 0.20736.
        assert_eq!(img[0], 1.0);
        assert!((img[4] - 0.20736).abs() < 1e-6);
        // Zero saturation leaves the grey value in every channel.
        let mut img = image();
        ColorJitter {
            ops: [
                ColorOp::Saturation(0.0),
                ColorOp::Brightness(1.0),
                ColorOp::Contrast(1.0),
                ColorOp::Hue(0.0),
            ],
        }
        .apply(&mut img);
        let y = 0.2989 * 0.9 + 0.587 * 0.2 + 0.114 * 0.1;
        assert!((img[0] - y).abs() < 1e-6 && (img[2] - y).abs() < 1e-6);
        // A hue shift of one third of a turn maps pure red to pure green.
        assert_eq!(shift_hue([1.0, 0.0, 0.0], 1.0 / 3.0), [0.0, 1.0, 0.0]);
        // Orange (30 degrees) turned half way round is azure (210 degrees).
        let azure = shift_hue([1.0, 0.5, 0.0], 0.5);
        for (a, b) in azure.iter().zip([0.0, 0.5, 1.0]) {
            assert!((a - b).abs() < 1e-6, "{azure:?}");
        }
        let back = shift_hue(shift_hue([0.9, 0.2, 0.1], 0.07), -0.07);
        for (a, b) in back.iter().zip([0.9, 0.2, 0.1]) {
            assert!((a - b).abs() < 1e-5, "{back:?}");
        }
    }

    #[test]
    fn draws_cover_both_outcomes_and_factor_ranges() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        let draws: Vec<_> = (0..200).map(|_| Augmentation::sample(&mut rng)).collect();
        let flips = draws.iter().filter(|a| a.flip).count();
        let jitters = draws.iter().filter(|a| a.jitter.is_some()).count();
        assert!((60..140).contains(&flips) && (60..140).contains(&jitters));
        for op in draws.iter().filter_map(|a| a.jitter).flat_map(|j| j.ops) {
            match op {
                ColorOp::Hue(h) => assert!((-0.1..=0.1).contains(&h)),
                ColorOp::Brightness(f) | ColorOp::Contrast(f) | ColorOp::Saturation(f) => {
                    assert!((0.8..=1.2).contains(&f))
                }
            }
        }
    }
}
