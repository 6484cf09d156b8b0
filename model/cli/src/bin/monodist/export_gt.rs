//! `monodist export-gt`: ground-truth depth for a split's lines.

use std::path::PathBuf;

use anyhow::Result;
use clap::{Args, ValueEnum};

use data::gt::{GroundTruthSource, VelodyneDepth, export_ground_truth, write_ground_truth};
use data::kitti::{KittiRaw, read_split};

use crate::progress_bar;

/// Where ground truth comes from. The flag's own choice rather than a library enum: the
/// velodyne source takes its depth kind from `--velodyne-depth`.
#[derive(Clone, Copy, ValueEnum)]
enum GtSourceArg {
    /// Project velodyne scans (the Eigen split).
    Velodyne,
    /// Read KITTI's improved depth PNGs (the eigen_benchmark split).
    Improved,
}

#[derive(Args)]
pub struct ExportGtArgs {
    /// KITTI raw root (`<root>/<date>/<drive>/...`).
    #[arg(long)]
    data_path: PathBuf,
    /// Split file (`<date>/<drive> <frame> <l|r>` a line).
    #[arg(long)]
    split_file: PathBuf,
    #[arg(long, value_enum, default_value_t = GtSourceArg::Velodyne)]
    source: GtSourceArg,
    /// Depth stored for velodyne points.
    #[arg(long, value_enum, default_value_t = VelodyneDepth::Forward)]
    velodyne_depth: VelodyneDepth,
    /// Output `.npz`: one H x W float32 array per split line, named 000000, 000001, ...
    #[arg(long, default_value = "gt_depths.npz")]
    out: PathBuf,
}

pub fn run(args: ExportGtArgs) -> Result<()> {
    let entries = read_split(&args.split_file)?;
    let source = match args.source {
        GtSourceArg::Velodyne => GroundTruthSource::Velodyne(args.velodyne_depth),
        GtSourceArg::Improved => GroundTruthSource::Improved,
    };
    println!(
        "-> Exporting ground truth depths for {}",
        args.split_file.display()
    );
    let bar = progress_bar(entries.len(), "ground truth");
    let depths = export_ground_truth(&KittiRaw::new(&args.data_path), &entries, source, &|| {
        bar.inc(1)
    })?;
    bar.finish_and_clear();
    write_ground_truth(&args.out, &depths)?;
    println!(
        "-> Saved {} depth maps to {}",
        depths.len(),
        args.out.display()
    );
    Ok(())
}
