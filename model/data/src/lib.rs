//! Host-side data: KITTI raw layout and split files, calibration, image decoding, the training
//! loader, ground truth export and procedural scenes.
//!
//! Everything here produces plain `Vec<f32>` with documented shapes, so the data pipeline stays
//! independent of the tensor backend.

pub mod augment;
pub mod calib;
pub mod gt;
pub mod image_io;
pub mod kitti;
pub mod loader;
pub mod npy;
pub mod synth;

use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

/// Every way reading or writing data can fail; each names the file (and line) at fault.
#[derive(Debug, thiserror::Error)]
pub enum DataError {
    /// A file or directory cannot be read, written or created.
    #[error("{}", path.display())]
    Io {
        /// The file or directory.
        path: PathBuf,
        /// The I/O error.
        #[source]
        source: std::io::Error,
    },
    /// A split file line is not `folder frame side`.
    #[error("{}:{line}: {message}", path.display())]
    SplitLine {
        /// The split file.
        path: PathBuf,
        /// Line number, from 1.
        line: usize,
        /// What is wrong with it.
        message: String,
    },
    /// A split line's triplet has frames that exist neither as `.jpg` nor as `.png`.
    #[error(
        "{}:{line}: `{sample}` needs frames that do not exist: {} (pass --skip-missing to skip such lines)",
        split.display(),
        list_paths(missing)
    )]
    MissingFrames {
        /// The split file.
        split: PathBuf,
        /// Line number, from 1.
        line: usize,
        /// The line, as `folder frame side`.
        sample: String,
        /// The first missing frames, as `.jpg` paths (`.png` is accepted too).
        missing: Vec<PathBuf>,
    },
    /// An image cannot be decoded.
    #[error("cannot decode image {}: {message}", path.display())]
    Decode {
        /// The image file.
        path: PathBuf,
        /// The decoder's message.
        message: String,
    },
    /// A frame of a triplet differs in size from its centre frame.
    #[error(
        "{} is {}x{} but {} of the same triplet is {}x{}: all frames of a triplet must have one size",
        path.display(), found.0, found.1, reference.display(), expected.0, expected.1
    )]
    ImageSize {
        /// The odd frame.
        path: PathBuf,
        /// Its size, `(width, height)` in pixels.
        found: (u32, u32),
        /// The centre frame of the triplet.
        reference: PathBuf,
        /// Its size, `(width, height)` in pixels.
        expected: (u32, u32),
    },
    /// A KITTI calibration file is malformed or lacks a key.
    #[error("malformed calibration file {}{}: {message}", path.display(), line_suffix(*line))]
    Calib {
        /// The calibration file.
        path: PathBuf,
        /// Line number, from 1, when one line is at fault.
        line: Option<usize>,
        /// What is wrong.
        message: String,
    },
    /// A `.npy` (or an `.npz` member) holds a NumPy object array (`descr '|O'`), which NumPy
    /// stores as a Python pickle (as Monodepth2's `gt_depths.npz`); pickles are not read.
    #[error("{} holds a pickled NumPy object array (dtype '|O'), which monodist does not read", path.display())]
    PickledArray {
        /// The file.
        path: PathBuf,
    },
    /// A file holds something other than its format promises (see [`DataError::format`]).
    #[error("malformed file {}: {message}", path.display())]
    Format {
        /// The file.
        path: PathBuf,
        /// What is wrong.
        message: String,
    },
    /// A configuration of the loader or of synthetic data is invalid, or the loader thread cannot
    /// start.
    #[error("invalid configuration: {0}")]
    Config(String),
}

impl DataError {
    /// An I/O error on `path`.
    pub fn io(path: &Path, source: std::io::Error) -> Self {
        DataError::Io {
            path: path.to_path_buf(),
            source,
        }
    }

    /// `path` holds something other than its format promises.
    pub fn format(path: &Path, message: impl Into<String>) -> Self {
        DataError::Format {
            path: path.to_path_buf(),
            message: message.into(),
        }
    }
}

fn list_paths(paths: &[PathBuf]) -> String {
    let mut out = String::new();
    for (i, p) in paths.iter().enumerate() {
        if i > 0 {
            out.push_str(", ");
        }
        let _ = write!(out, "{} (or .png)", p.display());
    }
    out
}

fn line_suffix(line: Option<usize>) -> String {
    line.map(|l| format!(":{l}")).unwrap_or_default()
}

/// Reads a whole file, naming it on failure.
pub(crate) fn read_file(path: &Path) -> Result<Vec<u8>, DataError> {
    std::fs::read(path).map_err(|e| DataError::io(path, e))
}

/// Creates `path`'s parent directories and writes `bytes`, naming the file on failure.
pub(crate) fn write_file(path: &Path, bytes: &[u8]) -> Result<(), DataError> {
    if let Some(parent) = path.parent() {
        std::fs::create_dir_all(parent).map_err(|e| DataError::io(parent, e))?;
    }
    std::fs::write(path, bytes).map_err(|e| DataError::io(path, e))
}

/// The independent random streams of the data pipeline.
#[derive(Clone, Copy, Debug)]
pub(crate) enum RngStream {
    EpochOrder = 0,
    Augmentation = 1,
    SynthDrive = 2,
    SynthSplit = 3,
    TieBreakNoise = 4,
    BatchDraws = 5,
}

/// The seed of the random draws a training step makes for a batch (drop path), from the run's
/// seed, the epoch and the batch's first sample: a batch draws the same on whichever rank or
/// micro-batch it lands, and after a resume, as its samples' augmentation does.
pub fn batch_draws_seed(seed: u64, epoch: u64, first_sample: u64) -> u64 {
    use rand::RngCore;
    stream_rng(RngStream::BatchDraws, seed, epoch, first_sample).next_u64()
}

/// A deterministic generator for one stream and three counters (e.g. seed, epoch, sample):
/// the 32-byte ChaCha seed is their concatenation, so distinct inputs never share a stream.
pub(crate) fn stream_rng(stream: RngStream, a: u64, b: u64, c: u64) -> ChaCha8Rng {
    let mut seed = [0u8; 32];
    for (chunk, v) in seed.chunks_exact_mut(8).zip([stream as u64, a, b, c]) {
        chunk.copy_from_slice(&v.to_le_bytes());
    }
    ChaCha8Rng::from_seed(seed)
}
