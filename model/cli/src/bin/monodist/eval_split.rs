//! `evaluate --eval-split`: Monodepth2's split folders (`splits/eigen/test_files.txt`,
//! `splits/eigen_benchmark/test_files.txt`, each beside its `gt_depths.npz`), or Make3D.

use std::path::{Path, PathBuf};

use anyhow::{Result, bail};
use clap::builder::{PossibleValuesParser, TypedValueParser};

use eval::KittiProtocol;

/// The splits folder when --splits-dir is not given: a Monodepth2 checkout's.
pub const DEFAULT_SPLITS_DIR: &str = "splits";

/// A test split --eval-split names.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Split {
    /// One of Monodepth2's KITTI test splits.
    Kitti(KittiProtocol),
    /// Make3D's test set.
    Make3d,
}

/// Make3D's name on the command line.
const MAKE3D: &str = "make3d";

/// Parses Monodepth2's split names into the library's protocol (`make3d` for Make3D): eval has
/// no clap feature, and the names are Monodepth2's spelling (`eigen_benchmark`), which the
/// flag keeps.
pub fn parser() -> impl TypedValueParser<Value = Split> {
    const KITTI: [KittiProtocol; 2] = [KittiProtocol::Eigen, KittiProtocol::EigenBenchmark];
    let names = KITTI.map(KittiProtocol::name).into_iter().chain([MAKE3D]);
    PossibleValuesParser::new(names).map(|name| {
        KITTI
            .into_iter()
            .find(|s| s.name() == name)
            .map_or(Split::Make3d, Split::Kitti)
    })
}

/// The files of one evaluation split.
pub struct EvalSplit {
    /// `<dir>/<split>/test_files.txt`.
    pub split_file: PathBuf,
    /// `<dir>/<split>/gt_depths.npz`, the ground truth when --gt is not given.
    pub gt: PathBuf,
}

/// Finds `split` in `splits_dir`, refusing a folder that lacks its test file.
pub fn resolve(splits_dir: &Path, split: KittiProtocol) -> Result<EvalSplit> {
    let folder = splits_dir.join(split.name());
    let split_file = folder.join("test_files.txt");
    if !split_file.is_file() {
        bail!(
            "--eval-split {}: no {} (--splits-dir is Monodepth2's splits/ folder, holding \
             <split>/test_files.txt)",
            split.name(),
            split_file.display()
        );
    }
    Ok(EvalSplit {
        split_file,
        gt: folder.join("gt_depths.npz"),
    })
}
