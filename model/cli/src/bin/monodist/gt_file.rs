//! Reading `--gt`, and telling Monodepth2's own `gt_depths.npz` apart from a broken file.
//!
//! Monodepth2's `export_gt_depth.py` saves the maps as one NumPy object array (`descr '|O'`),
//! which NumPy stores as a Python pickle; monodist reads no pickles (unpickling runs
//! arbitrary code in Python, and parsing them here is a format of its own), so such a file
//! is refused with the command that writes one monodist reads.

use std::io::Read;
use std::path::Path;

use anyhow::{Result, bail};

use data::gt::{DepthMap, read_ground_truth};

/// The ground truth in `path`, written by `monodist export-gt`; `split` (when known) goes into
/// the advice for a pickled file.
pub fn read_gt(path: &Path, split: Option<&Path>) -> Result<Vec<DepthMap>> {
    match read_ground_truth(path) {
        Ok(gt) => Ok(gt),
        // Looked into only once reading failed: a good file costs nothing more.
        Err(_) if holds_object_array(path) => {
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

/// Whether a member of the `.npz` at `path` is an object array; false for anything unreadable.
fn holds_object_array(path: &Path) -> bool {
    let Ok(file) = std::fs::File::open(path) else {
        return false;
    };
    let Ok(mut zip) = zip::ZipArchive::new(std::io::BufReader::new(file)) else {
        return false;
    };
    (0..zip.len()).any(|i| {
        zip.by_index(i)
            .ok()
            .and_then(npy_descr)
            .is_some_and(|descr| descr == "|O")
    })
}

/// The `descr` of a `.npy` stream, read from its header alone.
fn npy_descr(mut npy: impl Read) -> Option<String> {
    let mut preamble = [0u8; 10];
    npy.read_exact(&mut preamble).ok()?;
    if &preamble[..6] != b"\x93NUMPY" {
        return None;
    }
    let header_len = match preamble[6] {
        1 => usize::from(u16::from_le_bytes([preamble[8], preamble[9]])),
        // Versions 2 and 3 have a 4-byte length: two more bytes to read.
        2 | 3 => {
            let mut rest = [0u8; 2];
            npy.read_exact(&mut rest).ok()?;
            u32::from_le_bytes([preamble[8], preamble[9], rest[0], rest[1]]) as usize
        }
        _ => return None,
    };
    let mut header = vec![0u8; header_len.min(1 << 16)];
    npy.read_exact(&mut header).ok()?;
    let header = String::from_utf8_lossy(&header);
    let value = header.split("'descr':").nth(1)?.trim_start();
    let quote = value.chars().next().filter(|c| *c == '\'' || *c == '"')?;
    value[1..].split(quote).next().map(str::to_string)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn reads_the_descr_of_each_format_version() {
        let header = b"{'descr': '|O', 'fortran_order': False, 'shape': (2,), }\n";
        let v1 = [
            &b"\x93NUMPY\x01\x00"[..],
            &(header.len() as u16).to_le_bytes(),
            header,
        ]
        .concat();
        assert_eq!(npy_descr(&v1[..]).as_deref(), Some("|O"));
        let v2 = [
            &b"\x93NUMPY\x02\x00"[..],
            &(header.len() as u32).to_le_bytes(),
            header,
        ]
        .concat();
        assert_eq!(npy_descr(&v2[..]).as_deref(), Some("|O"));
        assert_eq!(npy_descr(&b"PK\x03\x04 not npy"[..]), None);
    }
}
