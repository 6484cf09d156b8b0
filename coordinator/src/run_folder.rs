//! What a run keeps in `--out`, each record named once, and the two rules around it: a fresh
//! start refuses a folder that holds a run (unless `--overwrite`), and a start that fails
//! before recording anything leaves the folder as it found it.

use std::fs;
use std::io;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};

/// One thing a run writes in `--out`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Record {
    /// `metrics.jsonl`: a line per step, epoch, checkpoint and restart.
    Metrics,
    /// `checkpoints/`: the folders `--resume` continues from.
    Checkpoints,
    /// `tensorboard/`: the event files (unless `--tensorboard` puts them elsewhere).
    TensorBoard,
    /// `logs/`: the local workers' output.
    Logs,
}

impl Record {
    const ALL: [Record; 4] = [
        Record::Metrics,
        Record::Checkpoints,
        Record::TensorBoard,
        Record::Logs,
    ];

    fn name(self) -> &'static str {
        match self {
            Record::Metrics => "metrics.jsonl",
            Record::Checkpoints => "checkpoints",
            Record::TensorBoard => "tensorboard",
            Record::Logs => "logs",
        }
    }

    /// Whether a folder holding this record holds a run: the logs of a start that failed
    /// before training do not, so the next start may go ahead (and replace them).
    fn is_of_a_run(self) -> bool {
        self != Record::Logs
    }
}

/// `--out`.
#[derive(Clone, Debug)]
pub struct RunFolder {
    root: PathBuf,
}

/// What `--out` held before this start touched it.
#[derive(Debug)]
pub struct Found {
    existed: bool,
    records: Vec<Record>,
}

impl RunFolder {
    pub fn new(root: &Path) -> Self {
        RunFolder {
            root: root.to_path_buf(),
        }
    }

    pub fn root(&self) -> &Path {
        &self.root
    }

    pub fn path(&self, record: Record) -> PathBuf {
        self.root.join(record.name())
    }

    /// The records present and not empty.
    fn present(&self) -> Vec<Record> {
        Record::ALL
            .into_iter()
            .filter(|&record| !is_empty(&self.path(record)))
            .collect()
    }

    /// What the folder holds now, before this start writes anything.
    pub fn survey(&self) -> Found {
        Found {
            existed: self.root.exists(),
            records: self.present(),
        }
    }

    /// A fresh start: refuses a folder that holds a run, or with `overwrite` removes the
    /// run's records (and nothing else), saying which.
    pub fn prepare_fresh(&self, overwrite: bool) -> Result<()> {
        let held: Vec<Record> = self.present();
        let of_a_run: Vec<&str> = held
            .iter()
            .filter(|record| record.is_of_a_run())
            .map(|record| record.name())
            .collect();
        if of_a_run.is_empty() {
            return Ok(());
        }
        if !overwrite {
            bail!(
                "--out {} already holds a run ({}): --resume continues it, --overwrite starts \
                 over in it (removing those), or choose another --out",
                self.root.display(),
                of_a_run.join(", ")
            );
        }
        for record in held {
            remove(&self.path(record))?;
        }
        tracing::warn!(
            "--overwrite: removed {} from {}",
            of_a_run.join(", "),
            self.root.display()
        );
        Ok(())
    }

    /// After a failed start: when it recorded no step, removes what it created, so that the
    /// folder is as `before` found it. The local workers' logs stay: they say why.
    pub fn undo_failed_start(&self, before: &Found) -> Result<()> {
        if !is_empty(&self.path(Record::Metrics)) {
            return Ok(());
        }
        for record in Record::ALL {
            if record != Record::Logs && !before.records.contains(&record) {
                remove(&self.path(record))?;
            }
        }
        if !before.existed && is_empty(&self.root) {
            remove(&self.root)?;
        }
        Ok(())
    }
}

/// Whether `path` is missing, an empty file or an empty folder.
fn is_empty(path: &Path) -> bool {
    match fs::metadata(path) {
        Err(_) => true,
        Ok(meta) if meta.is_dir() => fs::read_dir(path).map_or(true, |mut e| e.next().is_none()),
        Ok(meta) => meta.len() == 0,
    }
}

/// Removes the file or folder at `path`, if there is one.
fn remove(path: &Path) -> Result<()> {
    let removed = match fs::metadata(path) {
        Err(_) => return Ok(()),
        Ok(meta) if meta.is_dir() => fs::remove_dir_all(path),
        Ok(_) => fs::remove_file(path),
    };
    match removed {
        Err(e) if e.kind() != io::ErrorKind::NotFound => {
            Err(e).with_context(|| format!("removing {}", path.display()))
        }
        _ => Ok(()),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn folder() -> (tempfile::TempDir, RunFolder) {
        let dir = tempfile::tempdir().unwrap();
        let folder = RunFolder::new(&dir.path().join("out"));
        (dir, folder)
    }

    #[test]
    fn a_folder_holding_a_run_is_refused_then_cleared_by_overwrite_keeping_other_files() {
        let (_dir, folder) = folder();
        fs::create_dir_all(folder.path(Record::Checkpoints).join("epoch-0001")).unwrap();
        fs::write(folder.path(Record::Metrics), "{}\n").unwrap();
        fs::write(folder.root().join("my-notes.txt"), "mine").unwrap();
        let refused = folder.prepare_fresh(false).unwrap_err().to_string();
        assert!(
            refused.contains("already holds a run (metrics.jsonl, checkpoints)")
                && refused.contains("--resume")
                && refused.contains("--overwrite"),
            "{refused}"
        );
        folder.prepare_fresh(true).unwrap();
        assert!(!folder.path(Record::Metrics).exists());
        assert!(!folder.path(Record::Checkpoints).exists());
        assert!(folder.root().join("my-notes.txt").exists());
        folder.prepare_fresh(false).unwrap();
    }

    #[test]
    fn the_logs_of_a_failed_start_or_empty_records_do_not_make_a_run() {
        let (_dir, folder) = folder();
        fs::create_dir_all(folder.path(Record::Logs)).unwrap();
        fs::write(folder.path(Record::Logs).join("worker-0.log"), "error: x").unwrap();
        fs::create_dir_all(folder.path(Record::TensorBoard)).unwrap();
        fs::write(folder.path(Record::Metrics), "").unwrap();
        folder.prepare_fresh(false).unwrap();
    }

    #[test]
    fn a_start_that_recorded_nothing_leaves_the_folder_as_it_found_it_but_the_logs() {
        let (_dir, folder) = folder();
        let before = folder.survey();
        fs::create_dir_all(folder.path(Record::TensorBoard)).unwrap();
        fs::write(
            folder.path(Record::TensorBoard).join("events.out"),
            "header",
        )
        .unwrap();
        fs::write(folder.path(Record::Metrics), "").unwrap();
        fs::create_dir_all(folder.path(Record::Checkpoints)).unwrap();
        folder.undo_failed_start(&before).unwrap();
        assert!(!folder.root().exists());

        let before = folder.survey();
        fs::create_dir_all(folder.path(Record::Logs)).unwrap();
        fs::write(folder.path(Record::Logs).join("worker-0.log"), "error: x").unwrap();
        fs::write(folder.path(Record::Metrics), "").unwrap();
        folder.undo_failed_start(&before).unwrap();
        assert!(!folder.path(Record::Metrics).exists());
        assert!(folder.path(Record::Logs).join("worker-0.log").exists());
    }

    #[test]
    fn a_start_that_recorded_a_step_keeps_everything() {
        let (_dir, folder) = folder();
        let before = folder.survey();
        fs::create_dir_all(folder.path(Record::TensorBoard)).unwrap();
        fs::write(folder.path(Record::Metrics), "{\"step\": 1}\n").unwrap();
        folder.undo_failed_start(&before).unwrap();
        assert!(folder.path(Record::Metrics).exists());
        assert!(folder.path(Record::TensorBoard).exists());
    }
}
