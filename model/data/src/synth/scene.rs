//! A procedural street: a ground plane (road, lane markings, pavements), and axis-aligned boxes
//! for buildings, parked cars and poles on both sides, extending along +z. World coordinates
//! follow the camera convention: x right, y down, z forward; the ground is `y = GROUND_Y`.

use rand::Rng;

use super::linalg::Vec3;

/// Camera height above the road (KITTI's colour cameras sit 1.65 m up).
pub const GROUND_Y: f64 = 1.65;
/// Half-width of the asphalt (two lanes plus parking).
pub const ROAD_HALF_WIDTH: f64 = 5.5;

/// What a surface is made of; the texture follows from it and the hit point.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Material {
    /// The ground plane; asphalt, markings or pavement depending on x.
    Ground,
    /// A building front; `style` picks colours and brick or plaster.
    Facade {
        style: u32,
    },
    Car {
        paint: [f32; 3],
    },
    Pole,
}

#[derive(Clone, Copy, Debug)]
pub struct Block {
    pub min: Vec3,
    pub max: Vec3,
    pub material: Material,
}

#[derive(Clone, Copy, Debug)]
pub struct Hit {
    /// Ray parameter: distance in units of the ray direction's length.
    pub t: f64,
    pub point: Vec3,
    /// Outward unit normal (axis-aligned).
    pub normal: Vec3,
    pub material: Material,
}

#[derive(Clone, Debug)]
pub struct Scene {
    /// Sorted by `min.z`, which lets a forward ray stop early.
    blocks: Vec<Block>,
    /// Seeds the textures.
    pub texture_seed: u64,
}

impl Scene {
    /// A street covering `z_start..z_end`.
    pub fn generate(rng: &mut impl Rng, z_start: f64, z_end: f64) -> Scene {
        let mut blocks = Vec::new();
        for side in [-1.0, 1.0] {
            let mut z = z_start;
            while z < z_end {
                let length = rng.random_range(8.0..25.0);
                let setback = rng.random_range(7.0..12.0);
                let depth = rng.random_range(6.0..15.0);
                let height = rng.random_range(4.0..18.0);
                blocks.push(side_box(
                    side,
                    setback,
                    setback + depth,
                    height,
                    z,
                    z + length,
                    Material::Facade {
                        style: rng.random(),
                    },
                ));
                let gap = if rng.random_bool(0.3) {
                    rng.random_range(2.0..6.0)
                } else {
                    0.0
                };
                z += length + gap;
            }
            let mut z = z_start + rng.random_range(0.0..10.0);
            while z < z_end {
                if rng.random_bool(0.6) {
                    let centre = rng.random_range(3.6..5.0);
                    let length = rng.random_range(3.8..4.8);
                    let paint = [rng.random(), rng.random(), rng.random()];
                    blocks.push(side_box(
                        side,
                        centre - 0.9,
                        centre + 0.9,
                        rng.random_range(1.4..1.7),
                        z,
                        z + length,
                        Material::Car { paint },
                    ));
                    z += length;
                }
                z += rng.random_range(2.0..14.0);
            }
            let mut z = z_start + rng.random_range(0.0..15.0);
            while z < z_end {
                blocks.push(side_box(side, 5.9, 6.1, 4.5, z, z + 0.2, Material::Pole));
                z += rng.random_range(15.0..30.0);
            }
        }
        blocks.sort_by(|a, b| a.min.z.total_cmp(&b.min.z));
        Scene {
            blocks,
            texture_seed: rng.random(),
        }
    }

    /// The blocks overlapping `z_min..=z_max` in z, in the scene's sorted order.
    pub fn view(&self, z_min: f64, z_max: f64) -> Vec<Block> {
        self.blocks
            .iter()
            .filter(|b| b.max.z >= z_min && b.min.z <= z_max)
            .copied()
            .collect()
    }
}

/// A box on one side of the road (`side` = -1 left, +1 right) between `near` and `far` metres
/// from the centre line, standing on the ground.
fn side_box(
    side: f64,
    near: f64,
    far: f64,
    height: f64,
    z0: f64,
    z1: f64,
    material: Material,
) -> Block {
    let (x0, x1) = if side < 0.0 {
        (-far, -near)
    } else {
        (near, far)
    };
    Block {
        min: Vec3::new(x0, GROUND_Y - height, z0),
        max: Vec3::new(x1, GROUND_Y, z1),
        material,
    }
}

/// The nearest surface along `origin + t * dir`, t > 0, among the ground and `blocks` (sorted
/// by `min.z`, as [`Scene::view`] returns them).
pub fn trace(blocks: &[Block], origin: Vec3, dir: Vec3) -> Option<Hit> {
    let mut best: Option<Hit> = None;
    if dir.y > 0.0 {
        let t = (GROUND_Y - origin.y) / dir.y;
        if t > 0.0 {
            best = Some(Hit {
                t,
                point: origin + dir * t,
                normal: Vec3::new(0.0, -1.0, 0.0),
                material: Material::Ground,
            });
        }
    }
    for block in blocks {
        if let Some(hit) = &best {
            // Moving forward, a block starting beyond the current hit cannot be nearer.
            if dir.z > 0.0 && block.min.z > hit.point.z {
                break;
            }
        }
        if let Some((t, normal)) = intersect_box(block, origin, dir)
            && best.as_ref().is_none_or(|h| t < h.t)
        {
            best = Some(Hit {
                t,
                point: origin + dir * t,
                normal,
                material: block.material,
            });
        }
    }
    best
}

/// Slab test: the entry parameter and face normal of a ray starting outside the box.
fn intersect_box(block: &Block, o: Vec3, d: Vec3) -> Option<(f64, Vec3)> {
    let mut t_enter = f64::NEG_INFINITY;
    let mut t_exit = f64::INFINITY;
    let mut normal = Vec3::default();
    let axes = [
        (o.x, d.x, block.min.x, block.max.x, Vec3::new(1.0, 0.0, 0.0)),
        (o.y, d.y, block.min.y, block.max.y, Vec3::new(0.0, 1.0, 0.0)),
        (o.z, d.z, block.min.z, block.max.z, Vec3::new(0.0, 0.0, 1.0)),
    ];
    for (o, d, lo, hi, axis) in axes {
        if d == 0.0 {
            if o < lo || o > hi {
                return None;
            }
            continue;
        }
        let (t0, t1) = ((lo - o) / d, (hi - o) / d);
        let (near, far, face) = if t0 < t1 {
            (t0, t1, -axis)
        } else {
            (t1, t0, axis)
        };
        if near > t_enter {
            t_enter = near;
            normal = face;
        }
        t_exit = t_exit.min(far);
    }
    (t_enter <= t_exit && t_enter > 0.0).then_some((t_enter, normal))
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    #[test]
    fn ground_and_box_hits_are_exact() {
        let wall = Block {
            min: Vec3::new(-1.0, -5.0, 10.0),
            max: Vec3::new(1.0, GROUND_Y, 12.0),
            material: Material::Pole,
        };
        let hit = trace(&[wall], Vec3::default(), Vec3::new(0.0, 0.0, 1.0)).unwrap();
        assert_eq!(hit.t, 10.0);
        assert_eq!(hit.normal, Vec3::new(0.0, 0.0, -1.0));
        let down = Vec3::new(0.0, 0.5, 1.0);
        let hit = trace(&[wall], Vec3::default(), down).unwrap();
        assert_eq!(hit.material, Material::Ground);
        assert!((hit.point.y - GROUND_Y).abs() < 1e-12);
        assert!((hit.t - GROUND_Y / 0.5).abs() < 1e-12);
        assert!(trace(&[wall], Vec3::default(), Vec3::new(0.0, -1.0, 0.2)).is_none());
    }

    #[test]
    fn street_leaves_the_lanes_free() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
        let scene = Scene::generate(&mut rng, -10.0, 200.0);
        let blocks = scene.view(f64::NEG_INFINITY, f64::INFINITY);
        assert!(blocks.len() > 20);
        assert!(blocks.iter().all(|b| b.min.x >= 2.5 || b.max.x <= -2.5));
        assert!(blocks.windows(2).all(|w| w[0].min.z <= w[1].min.z));
    }
}
