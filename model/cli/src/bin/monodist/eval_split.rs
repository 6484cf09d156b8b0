//! `evaluate --eval-split`: Monodepth2's split folders (`splits/eigen/test_files.txt`,
//! `splits/eigen_benchmark/test_files.txt`, each beside its `gt_depths.npz`).

use std::path::{Path, PathBuf};

use anyhow::{Result, bail};
use clap::builder::{PossibleValuesParser, TypedValueParser};

use eval::KittiProtocol;

/// The splits folder when --splits-dir is not given: a Monodepth2 checkout's.
pub const DEFAULT_SPLITS_DIR: &str = "splits";

/// Parses Monodepth2's split names into the library's protocol: eval has no clap feature, and
/// the names are Monodepth2's spelling (`eigen_benchmark`), which the flag keeps.
pub fn parser() -> impl TypedValueParser<Value = KittiProtocol> {
    const SPLITS: [KittiProtocol; 2] = [KittiProtocol::Eigen, KittiProtocol::EigenBenchmark];
    PossibleValuesParser::new(SPLITS.map(KittiProtocol::name)).map(|name| {
        SPLITS
            .into_iter()
            .find(|s| s.name() == name)
            .expect("clap accepts only the listed names")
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
