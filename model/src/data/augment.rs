//! Training augmentation, drawn once per triplet (METHOD.md, as Monodepth2): a horizontal flip
//! with p = 0.5 and a colour jitter with p = 0.5 (brightness, contrast and saturation factors in
//! [0.8, 1.2], hue shift in [-0.1, 0.1], applied in a random order as torchvision's
//! `ColorJitter`). The same draw applies to all three frames.

use rand::Rng;
use rand::seq::SliceRandom;

/// One colour adjustment of torchvision's `ColorJitter`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum ColorOp {
    Brightness(f32),
    Contrast(f32),
    Saturation(f32),
    Hue(f32),
}

/// The four adjustments in the order they apply.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ColorJitter {
    pub ops: [ColorOp; 4],
}

/// What happens to one triplet.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Augmentation {
    pub flip: bool,
    pub jitter: Option<ColorJitter>,
}

impl Augmentation {
    pub const NONE: Augmentation = Augmentation {
        flip: false,
        jitter: None,
    };

    pub fn sample(rng: &mut impl Rng) -> Self {
        let do_jitter = rng.random_bool(0.5);
        let flip = rng.random_bool(0.5);
        let jitter = do_jitter.then(|| ColorJitter::sample(rng));
        Augmentation { flip, jitter }
    }
}

impl ColorJitter {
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
        let (r, rest) = image.split_at_mut(plane);
        let (g, b) = rest.split_at_mut(plane);
        for op in self.ops {
            match op {
                ColorOp::Brightness(f) => {
                    for v in r.iter_mut().chain(g.iter_mut()).chain(b.iter_mut()) {
                        *v = (*v * f).clamp(0.0, 1.0);
                    }
                }
                ColorOp::Contrast(f) => {
                    let sum: f64 = (0..plane).map(|i| f64::from(gray(r[i], g[i], b[i]))).sum();
                    let mean = (sum / plane as f64) as f32;
                    for v in r.iter_mut().chain(g.iter_mut()).chain(b.iter_mut()) {
                        *v = blend(*v, mean, f);
                    }
                }
                ColorOp::Saturation(f) => {
                    for i in 0..plane {
                        let y = gray(r[i], g[i], b[i]);
                        r[i] = blend(r[i], y, f);
                        g[i] = blend(g[i], y, f);
                        b[i] = blend(b[i], y, f);
                    }
                }
                ColorOp::Hue(shift) => {
                    for i in 0..plane {
                        [r[i], g[i], b[i]] = shift_hue([r[i], g[i], b[i]], shift);
                    }
                }
            }
        }
    }
}

/// torchvision's `rgb_to_grayscale` weights.
fn gray(r: f32, g: f32, b: f32) -> f32 {
    0.2989 * r + 0.587 * g + 0.114 * b
}

/// torchvision's `_blend`: `factor * x + (1 - factor) * other`, clamped to [0, 1].
fn blend(x: f32, other: f32, factor: f32) -> f32 {
    (factor * x + (1.0 - factor) * other).clamp(0.0, 1.0)
}

/// Rotates the hue by `shift` turns through HSV, as torchvision's `adjust_hue` on tensors.
fn shift_hue([r, g, b]: [f32; 3], shift: f32) -> [f32; 3] {
    let max = r.max(g).max(b);
    let min = r.min(g).min(b);
    let chroma = max - min;
    if chroma == 0.0 {
        return [r, g, b];
    }
    let s = chroma / max;
    let rc = (max - r) / chroma;
    let gc = (max - g) / chroma;
    let bc = (max - b) / chroma;
    let h6 = if max == r {
        bc - gc
    } else if max == g {
        2.0 + rc - bc
    } else {
        4.0 + gc - rc
    };
    let h = ((h6 / 6.0 + 1.0) % 1.0 + shift).rem_euclid(1.0);
    let sector = (h * 6.0).floor();
    let f = h * 6.0 - sector;
    let v = max;
    let p = (v * (1.0 - s)).clamp(0.0, 1.0);
    let q = (v * (1.0 - s * f)).clamp(0.0, 1.0);
    let t = (v * (1.0 - s * (1.0 - f))).clamp(0.0, 1.0);
    match (sector as i32).rem_euclid(6) {
        0 => [v, t, p],
        1 => [q, v, p],
        2 => [p, v, t],
        3 => [p, q, v],
        4 => [t, p, v],
        _ => [v, p, q],
    }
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
