//! Checkpoints: one folder per completed epoch, written atomically.
//!
//! ```text
//! OUT/checkpoints/epoch-0003/weights.safetensors    student weights and BatchNorm statistics
//!                           /optimizer.safetensors  AdamW moments and step
//!                           /config.json            the TrainConfig
//!                           /state.json             position: epoch, steps, seed, hash
//!                           /metrics.json           the epoch's mean losses and throughput
//! ```
//!
//! Everything is written into a hidden temporary folder, each file fsynced, and the folder
//! renamed into place (then the parent fsynced): a folder named `epoch-*` is always complete.
//! The teacher of the next epoch is the student of this checkpoint, so it is not stored twice.

use std::fs::{self, File};
use std::io::Write;
use std::path::{Path, PathBuf};

use model::config::TrainConfig;
use serde::de::DeserializeOwned;
use serde::{Deserialize, Serialize};

#[derive(Debug, thiserror::Error)]
pub enum CheckpointError {
    #[error("{}: {source}", path.display())]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{}: {source}", path.display())]
    Json {
        path: PathBuf,
        #[source]
        source: serde_json::Error,
    },
    #[error("no complete checkpoint in {}: nothing to resume", .0.display())]
    None(PathBuf),
    #[error("{} already exists: use --resume, or another --out", .0.display())]
    Exists(PathBuf),
}

/// Where the run stands after an epoch: enough to continue as if never stopped (the data
/// order of every epoch follows from `seed` and the epoch index alone).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Position {
    /// The completed epoch, 0-based.
    pub epoch: usize,
    /// Optimiser steps taken since the run began.
    pub global_step: u64,
    pub steps_per_epoch: u64,
    pub seed: u64,
    pub workers: usize,
    /// Samples in the training split.
    pub num_samples: u64,
    pub weights_hash: u64,
    pub protocol_version: u32,
}

/// One epoch's outcome, as read back on resume.
pub struct Checkpoint {
    pub dir: PathBuf,
    pub config: TrainConfig,
    pub position: Position,
    pub weights: Vec<u8>,
    pub optimizer: Vec<u8>,
}

pub fn checkpoints_dir(out: &Path) -> PathBuf {
    out.join("checkpoints")
}

fn epoch_dir(out: &Path, epoch: usize) -> PathBuf {
    checkpoints_dir(out).join(format!("epoch-{:04}", epoch + 1))
}

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> CheckpointError + '_ {
    move |source| CheckpointError::Io {
        path: path.to_path_buf(),
        source,
    }
}

fn write_synced(path: &Path, bytes: &[u8]) -> Result<(), CheckpointError> {
    let mut file = File::create(path).map_err(io(path))?;
    file.write_all(bytes).map_err(io(path))?;
    file.sync_all().map_err(io(path))
}

fn sync_dir(path: &Path) -> Result<(), CheckpointError> {
    File::open(path)
        .and_then(|d| d.sync_all())
        .map_err(io(path))
}

/// Writes the checkpoint of `position.epoch` atomically; returns its folder.
pub fn write(
    out: &Path,
    config: &TrainConfig,
    position: &Position,
    weights: &[u8],
    optimizer: &[u8],
    metrics: &serde_json::Value,
) -> Result<PathBuf, CheckpointError> {
    let parent = checkpoints_dir(out);
    fs::create_dir_all(&parent).map_err(io(&parent))?;
    let target = epoch_dir(out, position.epoch);
    let temp = parent.join(format!(".epoch-{:04}.tmp", position.epoch + 1));
    if temp.exists() {
        fs::remove_dir_all(&temp).map_err(io(&temp))?;
    }
    fs::create_dir(&temp).map_err(io(&temp))?;
    write_synced(&temp.join("weights.safetensors"), weights)?;
    write_synced(&temp.join("optimizer.safetensors"), optimizer)?;
    write_synced(&temp.join("config.json"), json(config)?.as_bytes())?;
    write_synced(&temp.join("metrics.json"), json(metrics)?.as_bytes())?;
    write_synced(&temp.join("state.json"), json(position)?.as_bytes())?;
    sync_dir(&temp)?;
    if target.exists() {
        // A rerun of this epoch after a crash between the rename and a newer checkpoint.
        fs::remove_dir_all(&target).map_err(io(&target))?;
    }
    fs::rename(&temp, &target).map_err(io(&target))?;
    sync_dir(&parent)?;
    Ok(target)
}

/// The newest complete checkpoint under `out`.
pub fn latest(out: &Path) -> Result<Checkpoint, CheckpointError> {
    let parent = checkpoints_dir(out);
    let newest = match fs::read_dir(&parent) {
        Ok(entries) => entries
            .filter_map(Result::ok)
            .filter_map(|e| {
                let name = e.file_name().into_string().ok()?;
                let n: usize = name.strip_prefix("epoch-")?.parse().ok()?;
                Some((n, e.path()))
            })
            .max_by_key(|(n, _)| *n),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => None,
        Err(e) => return Err(io(&parent)(e)),
    };
    let (_, dir) = newest.ok_or_else(|| CheckpointError::None(parent.clone()))?;
    let read = |name: &str| {
        let path = dir.join(name);
        fs::read(&path).map_err(io(&path))
    };
    Ok(Checkpoint {
        config: read_config(&dir.join("config.json"))?,
        position: read_json(&dir.join("state.json"))?,
        weights: read("weights.safetensors")?,
        optimizer: read("optimizer.safetensors")?,
        dir,
    })
}

fn json<T: Serialize + ?Sized>(value: &T) -> Result<String, CheckpointError> {
    serde_json::to_string_pretty(value).map_err(|source| CheckpointError::Json {
        path: PathBuf::from("(serialising)"),
        source,
    })
}

/// Reads a recorded `TrainConfig`; fields added since it was written take their defaults.
fn read_config(path: &Path) -> Result<TrainConfig, CheckpointError> {
    let text = fs::read_to_string(path).map_err(io(path))?;
    TrainConfig::from_recorded_json(&text).map_err(|source| CheckpointError::Json {
        path: path.to_path_buf(),
        source,
    })
}

fn read_json<T: DeserializeOwned>(path: &Path) -> Result<T, CheckpointError> {
    let bytes = fs::read(path).map_err(io(path))?;
    serde_json::from_slice(&bytes).map_err(|source| CheckpointError::Json {
        path: path.to_path_buf(),
        source,
    })
}

/// Refuses to start a fresh run over an existing one.
pub fn ensure_fresh(out: &Path) -> Result<(), CheckpointError> {
    let parent = checkpoints_dir(out);
    let has_any = fs::read_dir(&parent)
        .map(|mut entries| {
            entries.any(|e| {
                e.map(|e| e.file_name().to_string_lossy().starts_with("epoch-"))
                    .unwrap_or(false)
            })
        })
        .unwrap_or(false);
    if has_any {
        return Err(CheckpointError::Exists(parent));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn position(epoch: usize) -> Position {
        Position {
            epoch,
            global_step: 10 * (epoch as u64 + 1),
            steps_per_epoch: 10,
            seed: 3,
            workers: 2,
            num_samples: 40,
            weights_hash: 0xfeed,
            protocol_version: proto::PROTOCOL_VERSION,
        }
    }

    #[test]
    fn the_newest_complete_checkpoint_wins() {
        let out = tempfile::tempdir().unwrap();
        assert!(matches!(latest(out.path()), Err(CheckpointError::None(_))));
        ensure_fresh(out.path()).unwrap();
        let config = TrainConfig::paper("d".into(), "s".into());
        let metrics = serde_json::json!({"loss": 0.5});
        for epoch in [0, 1] {
            write(
                out.path(),
                &config,
                &position(epoch),
                &[epoch as u8; 3],
                b"opt",
                &metrics,
            )
            .unwrap();
        }
        // A temporary folder left by a crash is ignored.
        fs::create_dir_all(checkpoints_dir(out.path()).join(".epoch-0003.tmp")).unwrap();
        let checkpoint = latest(out.path()).unwrap();
        assert_eq!(checkpoint.position, position(1));
        assert_eq!(checkpoint.weights, vec![1u8; 3]);
        assert_eq!(checkpoint.optimizer, b"opt");
        assert_eq!(checkpoint.config, config);
        assert!(checkpoint.dir.ends_with("epoch-0002"));
        assert!(matches!(
            ensure_fresh(out.path()),
            Err(CheckpointError::Exists(_))
        ));
    }

    #[test]
    fn a_checkpoint_from_before_a_field_existed_still_reads() {
        let out = tempfile::tempdir().unwrap();
        let config = TrainConfig::paper("d".into(), "s".into());
        let metrics = serde_json::json!({});
        write(out.path(), &config, &position(0), b"w", b"o", &metrics).unwrap();
        let path = latest(out.path()).unwrap().dir.join("config.json");
        let mut recorded: serde_json::Value =
            serde_json::from_slice(&fs::read(&path).unwrap()).unwrap();
        let method = recorded["method"].as_object_mut().unwrap();
        assert!(method.remove("sources").is_some());
        fs::write(&path, recorded.to_string()).unwrap();
        let read = latest(out.path()).unwrap().config;
        assert_eq!(read, config);
    }
}
