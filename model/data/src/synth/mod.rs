//! Procedural KITTI: textured 3-D streets seen from a stereo rig with a velodyne, written in
//! the exact KITTI raw layout with split files, so every tool that reads KITTI reads it.
//!
//! ```text
//! <out>/<date>/calib_cam_to_cam.txt, calib_velo_to_cam.txt
//! <out>/<date>/<date>_drive_XXXX_sync/image_02/data/%010d.png|jpg   (and image_03)
//! <out>/<date>/<date>_drive_XXXX_sync/velodyne_points/data/%010d.bin
//! <out>/<date>/<date>_drive_XXXX_sync/proj_depth/groundtruth/image_02/%010d.png (and image_03)
//! <out>/splits/synth/train_files.txt, val_files.txt, test_files.txt
//! ```
//!
//! The dense depth maps hold each pixel's exact camera depth in KITTI's uint16/256 format
//! (0 = sky); the velodyne points lie exactly on the scene's surfaces. Everything follows from
//! the seed.

mod linalg;
mod render;
mod rig;
mod scene;
mod texture;

use std::path::{Path, PathBuf};

use rand::Rng;
use rand::seq::SliceRandom;
use rayon::prelude::*;

pub use render::LidarModel;

use super::calib::{cam_to_cam_path, velo_to_cam_path};
use super::gt::{write_depth_png, write_velodyne};
use super::image_io::{ImageFormat, write_rgb};
use super::kitti::{KittiRaw, Side, SplitEntry, write_split};
use super::{DataError, RngStream, stream_rng};
use render::{render_view, scan_lidar};
use rig::{Rig, Trajectory};
use scene::Scene;

/// What to generate; [`Default`] is KITTI-sized.
#[derive(Clone, Debug)]
pub struct SynthConfig {
    /// Seed of every drive's trajectory and scene and of the split assignment.
    pub seed: u64,
    /// Number of drives, numbered from 1.
    pub drives: u32,
    /// Frames per drive (at least 3: test frames are never a drive's first or last).
    pub frames: u32,
    /// Image width, in pixels.
    pub width: u32,
    /// Image height, in pixels.
    pub height: u32,
    /// The recording day, `YYYY_MM_DD`, naming the directories.
    pub date: String,
    /// File type of the camera images.
    pub image_format: ImageFormat,
    /// The velodyne that scans every frame.
    pub lidar: LidarModel,
    /// Share of each drive's usable frames (all but the first and last) for val.
    pub val_fraction: f64,
    /// Share of each drive's usable frames for test (left camera only, as the Eigen split).
    pub test_fraction: f64,
}

impl Default for SynthConfig {
    fn default() -> Self {
        SynthConfig {
            seed: 0,
            drives: 3,
            frames: 40,
            width: 1242,
            height: 375,
            date: "2011_09_26".into(),
            image_format: ImageFormat::Png,
            lidar: LidarModel::default(),
            val_fraction: 0.1,
            test_fraction: 0.2,
        }
    }
}

/// What [`generate`] wrote.
#[derive(Clone, Debug)]
pub struct SynthSummary {
    /// Frames rendered (each: both camera images, their depth maps, one velodyne scan).
    pub frames_written: usize,
    /// Lines of `train_files.txt`.
    pub train: usize,
    /// Lines of `val_files.txt`.
    pub val: usize,
    /// Lines of `test_files.txt`.
    pub test: usize,
    /// `<out>/splits/synth`.
    pub split_dir: PathBuf,
}

/// `<date>/<date>_drive_XXXX_sync` of drive `drive` (numbered from 1).
pub fn drive_folder(date: &str, drive: u32) -> String {
    format!("{date}/{date}_drive_{drive:04}_sync")
}

/// Metres ahead of the last camera position the street extends, and the view distance.
const LOOK_AHEAD: f64 = 300.0;

/// Renders and writes the dataset; `progress` is called once per frame written.
pub fn generate(
    out: &Path,
    config: &SynthConfig,
    progress: &(dyn Fn() + Sync),
) -> Result<SynthSummary, DataError> {
    if config.frames < 3 || config.drives == 0 || config.width < 8 || config.height < 8 {
        return Err(DataError::Config(format!(
            "synth needs at least 1 drive of 3 frames of 8x8 pixels, got {} drives of {} frames of {}x{}",
            config.drives, config.frames, config.width, config.height
        )));
    }
    if !(0.0..=1.0).contains(&(config.val_fraction + config.test_fraction))
        || config.val_fraction < 0.0
        || config.test_fraction < 0.0
    {
        return Err(DataError::Config(
            "val and test fractions must be non-negative and sum to at most 1".into(),
        ));
    }
    let raw = KittiRaw::new(out);
    let rig = Rig::kitti_like(config.width, config.height);
    let day = out.join(&config.date);
    super::write_file(&cam_to_cam_path(&day), rig.cam_to_cam_text().as_bytes())?;
    super::write_file(&velo_to_cam_path(&day), rig.velo_to_cam_text().as_bytes())?;

    let drives: Vec<(String, Trajectory, Scene)> = (1..=config.drives)
        .map(|drive| {
            let mut rng = stream_rng(RngStream::SynthDrive, config.seed, u64::from(drive), 0);
            let trajectory = Trajectory::sample(&mut rng);
            let end = trajectory.distance(config.frames) + LOOK_AHEAD;
            let scene = Scene::generate(&mut rng, -config.lidar.max_range - 10.0, end);
            (drive_folder(&config.date, drive), trajectory, scene)
        })
        .collect();
    let jobs: Vec<(usize, u32)> = (0..drives.len())
        .flat_map(|d| (0..config.frames).map(move |f| (d, f)))
        .collect();
    jobs.par_iter().try_for_each(|&(d, frame)| {
        let (folder, trajectory, scene) = &drives[d];
        let cam0 = trajectory.pose(frame);
        let z = cam0.origin.z;
        let blocks = scene.view(z - config.lidar.max_range - 5.0, z + LOOK_AHEAD);
        for side in [Side::Left, Side::Right] {
            let view = render_view(
                &blocks,
                &rig.camera_pose(&cam0, side),
                &rig,
                scene.texture_seed,
            );
            let ext = config.image_format.extension();
            write_rgb(
                &raw.image_path(folder, frame, side, ext),
                &view.image,
                config.image_format,
            )?;
            write_depth_png(&raw.improved_depth_path(folder, frame, side), &view.depth)?;
        }
        let points = scan_lidar(
            &blocks,
            &rig.velodyne_pose(&cam0),
            &config.lidar,
            scene.texture_seed,
        );
        write_velodyne(&raw.velodyne_path(folder, frame), &points)?;
        progress();
        Ok::<(), DataError>(())
    })?;

    let splits = assign_splits(config, drives.iter().map(|(folder, _, _)| folder.as_str()));
    let split_dir = out.join("splits").join("synth");
    for (name, entries) in [
        ("train", &splits[0]),
        ("val", &splits[1]),
        ("test", &splits[2]),
    ] {
        write_split(&split_dir.join(format!("{name}_files.txt")), entries)?;
    }
    Ok(SynthSummary {
        frames_written: jobs.len(),
        train: splits[0].len(),
        val: splits[1].len(),
        test: splits[2].len(),
        split_dir,
    })
}

/// Train, val and test lines: each drive's frames 1..frames-1 (every one has both neighbours)
/// shuffled and cut by the configured fractions; train and val use both cameras at random,
/// test the left camera (as the Eigen split), each list in drive and frame order.
fn assign_splits<'a>(
    config: &SynthConfig,
    folders: impl Iterator<Item = &'a str>,
) -> [Vec<SplitEntry>; 3] {
    let mut splits: [Vec<SplitEntry>; 3] = Default::default();
    for (d, folder) in folders.enumerate() {
        let mut rng = stream_rng(RngStream::SynthSplit, config.seed, d as u64, 0);
        let mut frames: Vec<u32> = (1..config.frames - 1).collect();
        frames.shuffle(&mut rng);
        let n = frames.len() as f64;
        let n_test = (config.test_fraction * n).round() as usize;
        let n_val = ((config.val_fraction * n).round() as usize).min(frames.len() - n_test);
        let (test, rest) = frames.split_at_mut(n_test);
        let (val, train) = rest.split_at_mut(n_val);
        for (split, frames) in [(0, train), (1, val), (2, test)] {
            frames.sort_unstable();
            for &frame in frames.iter() {
                let side = if split == 2 || rng.random_bool(0.5) {
                    Side::Left
                } else {
                    Side::Right
                };
                splits[split].push(SplitEntry {
                    folder: folder.to_string(),
                    frame,
                    side,
                    line: splits[split].len() + 1,
                });
            }
        }
    }
    splits
}
