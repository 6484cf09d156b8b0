//! Reading `--gt`, and telling Monodepth2's own `gt_depths.npz` apart from a broken file.
//!
//! Monodepth2's `export_gt_depth.py` saves the maps as one NumPy object array (`descr '|O'`),
//! which NumPy stores as a Python pickle; monodist reads no pickles (unpickling runs
//! arbitrary code in Python, and parsing them here is a format of its own), so such a file
//! is refused with the command that writes one monodist reads.

use std::path::Path;

use anyhow::{Result, bail};

use data::DataError;
use data::gt::{DepthMap, read_ground_truth};

/// The ground truth in `path`, written by `monodist export-gt`; `split` (when known) goes into
/// the advice for a pickled file.
pub fn read_gt(path: &Path, split: Option<&Path>) -> Result<Vec<DepthMap>> {
    match read_ground_truth(path) {
        Ok(gt) => Ok(gt),
        Err(DataError::PickledArray { .. }) => {
            let split = split.map_or("SPLIT_FILE".into(), |s| s.display().to_string());
            bail!(
                "{} holds a pickled NumPy object array (dtype '|O'), as Monodepth2's \
                 export_gt_depth.py writes gt_depths.npz; monodist does not read pickles. \
                 Export the ground truth with `monodist export-gt --data-path KITTI_RAW \
                 --split-file {split} --out gt.npz` (add `--source improved` for \
                 eigen_benchmark) and pass that file with --gt",
                path.display()
            )
        }
        Err(e) => Err(e.into()),
    }
}
