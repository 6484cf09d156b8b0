//! Ray casting: camera images with exact depth, and velodyne scans, from a [`Scene`] view.

use image::RgbImage;
use rayon::prelude::*;

use super::linalg::{Pose, Vec3};
use super::rig::Rig;
use super::scene::{Block, trace};
use super::texture::{albedo, luminance, shade, sky};
use crate::gt::DepthMap;

/// A colour image and its true depth (camera z in metres; 0 for sky).
pub struct RenderedView {
    pub image: RgbImage,
    pub depth: DepthMap,
}

/// Renders what a rectified camera at `pose` sees. Pixel (u, v) looks through the point
/// `K^-1 (u, v, 1)`, the convention of Monodepth2's back-projection, so its depth is exactly
/// the z of the surface point on that ray.
pub fn render_view(blocks: &[Block], pose: &Pose, rig: &Rig, texture_seed: u64) -> RenderedView {
    let (width, height) = (rig.width as usize, rig.height as usize);
    let mut pixels = vec![0u8; width * height * 3];
    let mut depth = vec![0.0f32; width * height];
    pixels
        .par_chunks_mut(width * 3)
        .zip(depth.par_chunks_mut(width))
        .enumerate()
        .for_each(|(v, (row_rgb, row_depth))| {
            for u in 0..width {
                let ray = Vec3::new(
                    (u as f64 - rig.cx) / rig.fx,
                    (v as f64 - rig.cy) / rig.fy,
                    1.0,
                );
                let dir = pose.rotation.mul_vec(ray);
                let colour = match trace(blocks, pose.origin, dir) {
                    Some(hit) => {
                        row_depth[u] = hit.t as f32;
                        // Metres a pixel spans at the hit, stretched by the viewing angle.
                        let cosine = hit.normal.dot(dir.normalized()).abs().max(0.2);
                        let footprint = hit.t / rig.fx.min(rig.fy) / cosine;
                        shade(&hit, footprint, texture_seed)
                    }
                    None => sky(dir, texture_seed),
                };
                for (dst, c) in row_rgb[u * 3..u * 3 + 3].iter_mut().zip(colour) {
                    *dst = (c.clamp(0.0, 1.0) * 255.0).round() as u8;
                }
            }
        });
    RenderedView {
        image: RgbImage::from_raw(rig.width, rig.height, pixels).expect("buffer is W x H x 3"),
        depth: DepthMap {
            height,
            width,
            data: depth,
        },
    }
}

/// A spinning multi-beam lidar, like KITTI's Velodyne HDL-64E.
#[derive(Clone, Copy, Debug)]
pub struct LidarModel {
    /// Laser rings, evenly spread from `max_elevation_deg` down to `min_elevation_deg`.
    pub rings: u32,
    /// Elevation of the highest ring, in degrees (up is positive).
    pub max_elevation_deg: f64,
    /// Elevation of the lowest ring, in degrees.
    pub min_elevation_deg: f64,
    /// Firings per revolution.
    pub azimuth_steps: u32,
    /// Nearest distance a return is kept at, in metres.
    pub min_range: f64,
    /// Farthest distance a return is kept at, in metres.
    pub max_range: f64,
}

impl Default for LidarModel {
    fn default() -> Self {
        LidarModel {
            rings: 64,
            max_elevation_deg: 2.0,
            min_elevation_deg: -24.8,
            azimuth_steps: 2000,
            min_range: 0.9,
            max_range: 120.0,
        }
    }
}

/// One revolution from a velodyne at `pose`: points (x, y, z, reflectance) in velodyne
/// coordinates, exactly on the scene's surfaces.
pub fn scan_lidar(
    blocks: &[Block],
    pose: &Pose,
    lidar: &LidarModel,
    texture_seed: u64,
) -> Vec<[f32; 4]> {
    (0..lidar.rings)
        .into_par_iter()
        .flat_map_iter(|ring| {
            let fraction = if lidar.rings > 1 {
                f64::from(ring) / f64::from(lidar.rings - 1)
            } else {
                0.0
            };
            let elevation = (lidar.max_elevation_deg
                + (lidar.min_elevation_deg - lidar.max_elevation_deg) * fraction)
                .to_radians();
            (0..lidar.azimuth_steps).filter_map(move |step| {
                let azimuth =
                    std::f64::consts::TAU * f64::from(step) / f64::from(lidar.azimuth_steps);
                let local = Vec3::new(
                    elevation.cos() * azimuth.cos(),
                    elevation.cos() * azimuth.sin(),
                    elevation.sin(),
                );
                let hit = trace(blocks, pose.origin, pose.rotation.mul_vec(local))?;
                if !(lidar.min_range..=lidar.max_range).contains(&hit.t) {
                    return None;
                }
                let point = local * hit.t;
                let reflectance = luminance(albedo(&hit, 0.0, texture_seed));
                Some([point.x as f32, point.y as f32, point.z as f32, reflectance])
            })
        })
        .collect()
}
