//! Which cuDNN algorithm runs each convolution: chosen once per key by cuDNN's timed search,
//! deterministic ones only (a run stays reproducible), and kept in the kernel-cache folder
//! beside CubeCL's autotune results, so that a later run on the same card and library skips
//! the search.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

/// One measured algorithm of a search, whatever the pass.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Measured {
    /// cuDNN's algorithm number for the pass.
    pub algo: u32,
    /// Whether it ran (a search also lists the algorithms that cannot run the problem).
    pub ok: bool,
    /// Whether its results are the same bits every run.
    pub deterministic: bool,
    /// The math type it ran with (cuDNN's `cudnnMathType_t`).
    pub math: u32,
    /// The workspace it needs, in bytes.
    pub workspace: usize,
    /// Its measured time.
    pub ms: f32,
}

/// The algorithm a key runs with.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Choice {
    /// cuDNN's algorithm number for the pass.
    pub algo: u32,
    /// The math type it was measured with (TF32 allowed or not).
    pub math: u32,
    /// Workspace bytes it needs.
    pub workspace: usize,
    /// Its time in the search, in ms: for the record only.
    pub ms: f32,
}

/// The fastest algorithm that succeeded, is deterministic and fits `workspace_limit` bytes:
/// `measured` is fastest first, as cuDNN returns it.
pub fn pick(measured: &[Measured], workspace_limit: usize) -> Option<Choice> {
    measured
        .iter()
        .filter(|m| m.ok && m.deterministic && m.workspace <= workspace_limit)
        .min_by(|a, b| a.ms.total_cmp(&b.ms))
        .map(|m| Choice {
            algo: m.algo,
            math: m.math,
            workspace: m.workspace,
            ms: m.ms,
        })
}

/// What is known of a key in this process.
#[derive(Clone, Debug, PartialEq)]
pub enum Known {
    /// Read from the cache file, not yet run in this process: its first run is waited for, so
    /// that a failure falls back instead of leaving a wrong result.
    Recorded(Choice),
    /// Ran once here: later runs are queued without waiting.
    Proven(Choice),
    /// cuDNN failed or found no deterministic algorithm: CubeCL runs it.
    Refused(String),
}

/// The choices of one card and library version, and the file they are kept in.
#[derive(Debug, Default)]
pub struct Algorithms {
    known: HashMap<String, Known>,
    file: Option<PathBuf>,
}

impl Algorithms {
    /// The choices recorded in `dir` for `card` and cuDNN `version` (none when `dir` is
    /// `None`, or the file is absent or unreadable: the searches then run again).
    pub fn load(dir: Option<&Path>, card: &str, version: usize) -> Self {
        let file = dir.map(|dir| dir.join("cudnn").join(file_name(card, version)));
        let recorded: HashMap<String, Choice> = file
            .as_ref()
            .and_then(|f| std::fs::read(f).ok())
            .and_then(|bytes| serde_json::from_slice(&bytes).ok())
            .unwrap_or_default();
        let known = recorded
            .into_iter()
            .map(|(key, choice)| (key, Known::Recorded(choice)))
            .collect();
        Algorithms { known, file }
    }

    pub fn get(&self, key: &str) -> Option<&Known> {
        self.known.get(key)
    }

    /// Records what became of `key`; a new choice is written to the file at once (searches
    /// are rare, the file small), so that a run stopped early keeps what it measured.
    pub fn set(&mut self, key: String, known: Known) -> std::io::Result<()> {
        let new_choice = matches!(known, Known::Proven(_))
            && !matches!(
                self.known.get(&key),
                Some(Known::Recorded(_) | Known::Proven(_))
            );
        self.known.insert(key, known);
        match (&self.file, new_choice) {
            (Some(file), true) => self.save(file),
            _ => Ok(()),
        }
    }

    fn save(&self, file: &Path) -> std::io::Result<()> {
        let choices: std::collections::BTreeMap<&str, Choice> = self
            .known
            .iter()
            .filter_map(|(key, known)| match known {
                Known::Recorded(c) | Known::Proven(c) => Some((key.as_str(), *c)),
                Known::Refused(_) => None,
            })
            .collect();
        std::fs::create_dir_all(file.parent().expect("the file is inside the cache folder"))?;
        // Written beside and renamed: a reader never sees half a file.
        let partial = file.with_extension("json.partial");
        std::fs::write(&partial, serde_json::to_vec_pretty(&choices)?)?;
        std::fs::rename(partial, file)
    }
}

/// One file per card model and cuDNN version: another card, or another library, searches anew.
fn file_name(card: &str, version: usize) -> String {
    let card: String = card
        .chars()
        .map(|c| {
            if c.is_ascii_alphanumeric() {
                c.to_ascii_lowercase()
            } else {
                '-'
            }
        })
        .collect();
    format!("{card}-cudnn{version}.json")
}

#[cfg(test)]
mod tests {
    use super::*;

    fn measured(algo: u32, ms: f32, deterministic: bool, workspace: usize) -> Measured {
        Measured {
            algo,
            ok: true,
            deterministic,
            math: 0,
            workspace,
            ms,
        }
    }

    #[test]
    fn the_fastest_deterministic_algorithm_that_fits_is_chosen() {
        let failed = Measured {
            ok: false,
            ..measured(9, 0.01, true, 0)
        };
        let all = [
            failed,
            measured(1, 0.1, false, 0),
            measured(2, 0.2, true, 1 << 30),
            measured(3, 0.3, true, 1 << 20),
            measured(4, 0.4, true, 0),
        ];
        assert_eq!(pick(&all, 1 << 30).map(|c| c.algo), Some(2));
        assert_eq!(pick(&all, 1 << 20).map(|c| c.algo), Some(3));
        assert_eq!(pick(&all, 0).map(|c| c.algo), Some(4));
        assert_eq!(pick(&all[..2], 1 << 30), None);
    }

    #[test]
    fn choices_are_kept_per_card_and_version_and_read_back_unproven() {
        let dir = tempfile::tempdir().unwrap();
        let choice = Choice {
            algo: 6,
            math: 0,
            workspace: 1024,
            ms: 0.5,
        };
        let mut algorithms = Algorithms::load(Some(dir.path()), "NVIDIA H200", 91002);
        algorithms.set("a".into(), Known::Proven(choice)).unwrap();
        algorithms
            .set("b".into(), Known::Refused("no algorithm".into()))
            .unwrap();
        let file = dir.path().join("cudnn/nvidia-h200-cudnn91002.json");
        assert!(file.is_file());
        let read = Algorithms::load(Some(dir.path()), "NVIDIA H200", 91002);
        assert_eq!(read.get("a"), Some(&Known::Recorded(choice)));
        assert_eq!(
            read.get("b"),
            None,
            "a refusal is tried again by a later run"
        );
        let other_version = Algorithms::load(Some(dir.path()), "NVIDIA H200", 90100);
        assert_eq!(other_version.get("a"), None);
        assert_eq!(Algorithms::load(None, "NVIDIA H200", 91002).get("a"), None);
    }

    #[test]
    fn an_unreadable_cache_file_means_searching_again() {
        let dir = tempfile::tempdir().unwrap();
        std::fs::create_dir_all(dir.path().join("cudnn")).unwrap();
        std::fs::write(dir.path().join("cudnn/gpu-cudnn9.json"), "{ not json").unwrap();
        assert_eq!(Algorithms::load(Some(dir.path()), "gpu", 9).get("a"), None);
    }
}
