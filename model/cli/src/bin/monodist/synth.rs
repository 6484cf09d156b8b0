//! `monodist synth`: a procedural dataset in the KITTI raw layout.

use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::Args;

use data::image_io::ImageFormat;
use data::synth::{SynthConfig, generate};

use crate::progress_bar;

#[derive(Args)]
pub struct SynthArgs {
    /// Output root (created); gets `<date>/...` and `splits/synth/`.
    #[arg(long)]
    out: PathBuf,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    #[arg(long, default_value_t = 3)]
    drives: u32,
    /// Frames per drive (at least 3).
    #[arg(long, default_value_t = 40)]
    frames: u32,
    #[arg(long, default_value_t = 1242)]
    width: u32,
    #[arg(long, default_value_t = 375)]
    height: u32,
    /// Recording day naming the directories (YYYY_MM_DD).
    #[arg(long, default_value = "2011_09_26")]
    date: String,
    /// Image files: png as KITTI's raw download, jpg (quality 92) as Monodepth2's conversion.
    #[arg(long, value_enum, default_value_t = ImageFormat::Png)]
    image_format: ImageFormat,
    /// Velodyne firings per revolution and laser.
    #[arg(long, default_value_t = 2000)]
    lidar_azimuth_steps: u32,
    #[arg(long, default_value_t = 64)]
    lidar_rings: u32,
    /// Share of each drive's usable frames listed in val_files.txt.
    #[arg(long, default_value_t = 0.1)]
    val_fraction: f64,
    /// Share of each drive's usable frames listed in test_files.txt.
    #[arg(long, default_value_t = 0.2)]
    test_fraction: f64,
}

pub fn run(args: SynthArgs) -> Result<()> {
    let config = SynthConfig {
        seed: args.seed,
        drives: args.drives,
        frames: args.frames,
        width: args.width,
        height: args.height,
        date: args.date,
        image_format: args.image_format,
        lidar: data::synth::LidarModel {
            rings: args.lidar_rings,
            azimuth_steps: args.lidar_azimuth_steps,
            ..Default::default()
        },
        val_fraction: args.val_fraction,
        test_fraction: args.test_fraction,
    };
    let bar = progress_bar((config.drives * config.frames) as usize, "rendering frames");
    let summary = generate(&args.out, &config, &|| bar.inc(1))
        .with_context(|| format!("generating a synthetic dataset in {}", args.out.display()))?;
    bar.finish_and_clear();
    println!(
        "-> Wrote {} frames to {}; splits in {}: {} train, {} val, {} test",
        summary.frames_written,
        args.out.display(),
        summary.split_dir.display(),
        summary.train,
        summary.val,
        summary.test
    );
    Ok(())
}
