//! Procedural surface colours: multi-octave value noise, lane markings, paving tiles, bricks and
//! windows, all functions of the world-space hit point, so every view of a surface agrees (the
//! photometric loss then has consistent gradients to follow).
//!
//! Patterns finer than the pixel footprint fade to their mean colour, so distant surfaces do
//! not alias into noise that changes from frame to frame.

use super::linalg::Vec3;
use super::scene::{GROUND_Y, Hit, Material, ROAD_HALF_WIDTH};

pub type Rgb = [f32; 3];

/// A 64-bit integer hash of a lattice point, mapped to [0, 1).
fn hash(seed: u64, x: i64, y: i64, z: i64) -> f32 {
    let mut h = seed
        ^ (x as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15)
        ^ (y as u64).wrapping_mul(0xC2B2_AE3D_27D4_EB4F)
        ^ (z as u64).wrapping_mul(0x1656_67B1_9E37_79F9);
    h ^= h >> 33;
    h = h.wrapping_mul(0xFF51_AFD7_ED55_8CCD);
    h ^= h >> 33;
    h = h.wrapping_mul(0xC4CE_B9FE_1A85_EC53);
    h ^= h >> 33;
    (h >> 40) as f32 / (1u64 << 24) as f32
}

fn smoothstep(t: f64) -> f64 {
    t * t * (3.0 - 2.0 * t)
}

/// Value noise in [0, 1): hashed lattice values, smoothly interpolated.
fn value_noise(seed: u64, p: Vec3) -> f32 {
    let (fx, fy, fz) = (p.x.floor(), p.y.floor(), p.z.floor());
    let (ix, iy, iz) = (fx as i64, fy as i64, fz as i64);
    let (tx, ty, tz) = (
        smoothstep(p.x - fx),
        smoothstep(p.y - fy),
        smoothstep(p.z - fz),
    );
    let lerp = |a: f64, b: f64, t: f64| a + (b - a) * t;
    let corner = |dx, dy, dz| f64::from(hash(seed, ix + dx, iy + dy, iz + dz));
    let x00 = lerp(corner(0, 0, 0), corner(1, 0, 0), tx);
    let x10 = lerp(corner(0, 1, 0), corner(1, 1, 0), tx);
    let x01 = lerp(corner(0, 0, 1), corner(1, 0, 1), tx);
    let x11 = lerp(corner(0, 1, 1), corner(1, 1, 1), tx);
    lerp(lerp(x00, x10, ty), lerp(x01, x11, ty), tz) as f32
}

/// How much of a pattern of the given period survives at a pixel footprint (metres per
/// pixel): all of it above 4 pixels a period, none below 2.
fn detail(period: f64, footprint: f64) -> f32 {
    (((period / footprint) - 2.0) / 2.0).clamp(0.0, 1.0) as f32
}

/// Fractal (multi-octave) value noise in [0, 1); octaves from `wavelength` down, halving.
fn fbm(seed: u64, p: Vec3, wavelength: f64, octaves: u32, footprint: f64) -> f32 {
    let mut sum = 0.0;
    let mut total = 0.0;
    let mut amplitude = 1.0;
    let mut lambda = wavelength;
    for octave in 0..octaves {
        let w = detail(lambda, footprint);
        let n = value_noise(seed.wrapping_add(u64::from(octave)), p * (1.0 / lambda));
        sum += amplitude * (w * n + (1.0 - w) * 0.5);
        total += amplitude;
        amplitude *= 0.5;
        lambda *= 0.5;
    }
    sum / total
}

fn mix(a: Rgb, b: Rgb, t: f32) -> Rgb {
    [
        a[0] + (b[0] - a[0]) * t,
        a[1] + (b[1] - a[1]) * t,
        a[2] + (b[2] - a[2]) * t,
    ]
}

fn scale(c: Rgb, s: f32) -> Rgb {
    [c[0] * s, c[1] * s, c[2] * s]
}

fn grey(v: f32) -> Rgb {
    [v, v, v]
}

/// Distance from `v` to the nearest multiple of `period`.
fn to_grid(v: f64, period: f64) -> f64 {
    let r = v.rem_euclid(period);
    r.min(period - r)
}

/// A surface's own colour at the hit point, before lighting.
pub fn albedo(hit: &Hit, footprint: f64, seed: u64) -> Rgb {
    let p = hit.point;
    // Surface coordinates: `along` runs horizontally on the face, `up` is height above ground.
    let along = if hit.normal.x != 0.0 { p.z } else { p.x };
    let up = GROUND_Y - p.y;
    let grime = 0.85 + 0.3 * fbm(seed ^ 0xD1, p, 6.0, 3, footprint);
    let colour = match hit.material {
        Material::Ground => ground(p, footprint, seed),
        Material::Facade { style } => facade(style, along, up, p, footprint, seed),
        Material::Car { paint } => {
            let body = scale(
                mix(paint, grey(0.5), 0.3),
                0.9 + 0.2 * fbm(seed ^ 0xCA, p, 0.8, 4, footprint),
            );
            let glass = (0.95..1.35).contains(&up) && hit.normal.y == 0.0;
            let tyres = up < 0.35 && hit.normal.y == 0.0;
            if glass {
                mix(grey(0.5), [0.12, 0.14, 0.18], detail(0.4, footprint))
            } else if tyres {
                mix(body, grey(0.08), detail(0.35, footprint).max(0.5))
            } else {
                body
            }
        }
        Material::Pole => {
            let band = (to_grid(up, 0.5) < 0.05) as u8 as f32 * detail(0.5, footprint);
            mix(
                grey(0.55 + 0.15 * fbm(seed ^ 0x90, p, 0.3, 3, footprint)),
                grey(0.2),
                band,
            )
        }
    };
    scale(colour, grime)
}

fn ground(p: Vec3, footprint: f64, seed: u64) -> Rgb {
    let ax = p.x.abs();
    if ax < ROAD_HALF_WIDTH {
        let asphalt = 0.27
            + 0.2 * (fbm(seed ^ 0xA5, p, 4.0, 6, footprint) - 0.5)
            + 0.12 * (fbm(seed ^ 0xA6, p, 0.25, 3, footprint) - 0.5);
        let asphalt = [asphalt, asphalt, asphalt * 1.04];
        let centre_dash = ax < 0.08 && p.z.rem_euclid(9.0) < 3.0;
        let lane_edge = (ax - 3.4).abs() < 0.08;
        if centre_dash || lane_edge {
            mix(asphalt, grey(0.88), detail(0.32, footprint).max(0.35))
        } else {
            asphalt
        }
    } else {
        let tile = 0.6;
        let cell = ((p.x / tile).floor() as i64, (p.z / tile).floor() as i64);
        let grout = to_grid(p.x, tile).min(to_grid(p.z, tile)) < 0.02;
        let shade = 0.52
            + 0.14 * (hash(seed ^ 0x7, cell.0, 0, cell.1) - 0.5)
            + 0.12 * (fbm(seed ^ 0x71, p, 0.15, 3, footprint) - 0.5);
        let tile_colour = [shade * 1.02, shade, shade * 0.95];
        let w = detail(tile, footprint);
        if grout {
            mix(tile_colour, grey(0.3), w)
        } else {
            tile_colour
        }
    }
}

const FACADE_COLOURS: [Rgb; 5] = [
    [0.58, 0.27, 0.2],
    [0.8, 0.72, 0.56],
    [0.56, 0.56, 0.6],
    [0.86, 0.85, 0.8],
    [0.45, 0.5, 0.42],
];

fn facade(style: u32, along: f64, up: f64, p: Vec3, footprint: f64, seed: u64) -> Rgb {
    let base = FACADE_COLOURS[style as usize % FACADE_COLOURS.len()];
    let wall = if (style / 8).is_multiple_of(2) {
        // Running-bond bricks: 25 cm x 8 cm, odd rows offset by half a brick.
        let (brick_w, brick_h) = (0.25, 0.08);
        let row = (up / brick_h).floor() as i64;
        let offset = if row % 2 == 0 { 0.0 } else { brick_w / 2.0 };
        let col = ((along + offset) / brick_w).floor() as i64;
        let mortar = to_grid(up, brick_h) < 0.008 || to_grid(along + offset, brick_w) < 0.008;
        let brick = scale(
            base,
            0.8 + 0.35 * hash(seed ^ u64::from(style), col, row, 0),
        );
        let mean = scale(base, 0.95);
        let w = detail(brick_h, footprint);
        if mortar {
            mix(mean, grey(0.7), w)
        } else {
            mix(mean, brick, w)
        }
    } else {
        scale(
            base,
            0.8 + 0.35 * fbm(seed ^ 0xF0 ^ u64::from(style), p, 1.5, 6, footprint),
        )
    };
    // Windows on a 2.6 m x 3 m grid above the ground floor.
    let in_window = up > 2.5
        && (0.6..1.9).contains(&along.rem_euclid(2.6))
        && (0.9..2.4).contains(&up.rem_euclid(3.0));
    if in_window {
        let glass = scale(
            [0.16, 0.19, 0.24],
            0.7 + 0.6 * fbm(seed ^ 0x61, p, 1.0, 3, footprint),
        );
        mix(wall, glass, detail(2.6, footprint))
    } else {
        wall
    }
}

/// Unit vector towards the sun (up, to the left and behind the start of the street).
const TO_SUN: Vec3 = Vec3::new(0.371_391, -0.742_781, -0.557_086);

/// Lambertian shading with ambient light: what the camera sees.
pub fn shade(hit: &Hit, footprint: f64, seed: u64) -> Rgb {
    let light = 0.45 + 0.55 * hit.normal.dot(TO_SUN).max(0.0) as f32;
    scale(albedo(hit, footprint, seed), light)
}

/// The sky at infinity, a function of direction only: a gradient with clouds.
pub fn sky(dir: Vec3, seed: u64) -> Rgb {
    let d = dir.normalized();
    let elevation = (-d.y).max(0.0);
    let base = mix(
        [0.82, 0.86, 0.92],
        [0.33, 0.52, 0.82],
        (elevation * 2.5).min(1.0) as f32,
    );
    let height = elevation.max(0.04);
    let cloud_plane = Vec3::new(d.x / height, 0.0, d.z / height);
    let density = fbm(seed ^ 0xC1, cloud_plane, 1.2, 5, 0.0);
    let cloud = ((density - 0.45) / 0.25).clamp(0.0, 1.0);
    mix(base, grey(0.96), cloud)
}

/// Luminance in [0, 1], used as the synthetic lidar reflectance.
pub fn luminance(c: Rgb) -> f32 {
    (0.299 * c[0] + 0.587 * c[1] + 0.114 * c[2]).clamp(0.0, 1.0)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn noise_is_bounded_and_varied() {
        let samples: Vec<f32> = (0..500)
            .map(|i| {
                fbm(
                    1,
                    Vec3::new(i as f64 * 0.37, 0.1, i as f64 * 0.11),
                    2.0,
                    5,
                    0.0,
                )
            })
            .collect();
        assert!(samples.iter().all(|v| (0.0..1.0).contains(v)));
        let mean = samples.iter().sum::<f32>() / samples.len() as f32;
        let var = samples.iter().map(|v| (v - mean).powi(2)).sum::<f32>() / samples.len() as f32;
        assert!(var > 1e-3, "variance {var}");
    }

    #[test]
    fn fine_octaves_fade_with_distance() {
        // With a footprint far larger than every octave, fbm is its mean everywhere.
        let far = fbm(1, Vec3::new(3.3, 0.0, 7.1), 0.5, 4, 10.0);
        assert_eq!(far, 0.5);
        assert_eq!(detail(1.0, 0.1), 1.0);
        assert_eq!(detail(1.0, 0.6), 0.0);
    }
}
