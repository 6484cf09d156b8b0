//! Checkpoints: one folder per completed epoch, and with `--save-every-steps` per step
//! checkpoint inside an epoch, written atomically, verified on every load.
//!
//! ```text
//! OUT/checkpoints/epoch-0003/weights.safetensors    student weights and BatchNorm statistics
//!                           /optimizer.safetensors  AdamW moments and step
//!                           /config.json            the TrainConfig
//!                           /state.json             position: epoch, steps, seed, hashes
//!                           /metrics.json           the epoch's mean losses and throughput
//!                           /MANIFEST               the SHA-256 of each file above
//! OUT/checkpoints/epoch-0004-step-000120/...        120 steps into epoch 4: the same files,
//!                           /teacher.safetensors    and the epoch's teacher when it distils
//! ```
//!
//! Everything is written into a hidden temporary folder (`.epoch-0003.tmp`), each file
//! fsynced, and the folder renamed into place (then the parent fsynced): a folder named
//! `epoch-*` is always complete. The teacher of the next epoch is the student of an epoch's
//! checkpoint, so it is not stored twice; a checkpoint inside an epoch stores its teacher, as
//! the epoch's own checkpoint may be pruned by then.
//!
//! **Digests.** `MANIFEST` holds one line per file, `<sha256>  <name>`: the SHA-256 of the
//! file's bytes as 64 lowercase hex digits, in the format of `sha256sum` (so
//! `sha256sum -c MANIFEST` checks a folder by hand). It is a file of its own rather than a
//! map inside `state.json` so that it covers `state.json` too: damage to any file, the
//! manifest included, makes a digest disagree, never a wrong position pass. `state.json` also
//! records `weights_sha256`, the digest of the weights the replicas agreed on (the bytes
//! rank 0 uploaded, which every replica's `weights_hash` matched); a load checks that
//! `weights.safetensors` is those bytes. A folder without a manifest was written by a
//! monodist older than the digests: it cannot be verified, so it is refused, not trusted.

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::fs::{self, File};
use std::io::Write;
use std::num::NonZeroUsize;
use std::path::{Path, PathBuf};

use config::TrainConfig;
use config::checkpoint_files::{CONFIG, MANIFEST, METRICS, OPTIMIZER, STATE, TEACHER, WEIGHTS};
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

use crate::mark::{Mark, Point};
use crate::run_folder::{Record, RunFolder};

/// What a manifest lists, besides [`TEACHER`] where there is one.
const FILES: [&str; 5] = [WEIGHTS, OPTIMIZER, CONFIG, STATE, METRICS];

#[derive(Debug, thiserror::Error)]
pub enum CheckpointError {
    #[error("{}", path.display())]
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
    #[error("no checkpoint in {} verifies, nothing to resume:{}", .parent.display(), listing(.skipped))]
    NoneVerifies {
        parent: PathBuf,
        skipped: Vec<Skipped>,
    },
    #[error(
        "rank 0 uploaded weights (sha256 {found}) other than those every replica holds \
         (sha256 {agreed}): refused"
    )]
    NotAgreed { found: String, agreed: String },
}

/// Why a checkpoint folder is not trusted. Names the file at fault; the folder is the
/// caller's to name.
#[derive(Debug, thiserror::Error)]
pub enum Rejection {
    #[error("{0} is missing")]
    Missing(&'static str),
    #[error(
        "it has no {MANIFEST}: written by a monodist older than checkpoint digests, its files \
         cannot be verified (resume it with the release that wrote it, or start afresh)"
    )]
    OlderRelease,
    #[error("{file} is unreadable: {source}")]
    Unreadable {
        file: &'static str,
        #[source]
        source: std::io::Error,
    },
    #[error("{MANIFEST} line {line}: {problem}")]
    Manifest { line: usize, problem: String },
    #[error("{MANIFEST} lists no digest of {0}")]
    Unlisted(&'static str),
    #[error("{file} does not match its digest (recorded {recorded}, found {found})")]
    Digest {
        file: &'static str,
        recorded: String,
        found: String,
    },
    #[error("{file} is unreadable JSON: {source}")]
    Json {
        file: &'static str,
        #[source]
        source: serde_json::Error,
    },
    #[error("{WEIGHTS} is not the weights the replicas agreed on ({STATE} records {agreed})")]
    NotAgreed { agreed: String },
}

/// A checkpoint folder passed over on resume, and why.
#[derive(Debug)]
pub struct Skipped {
    pub dir: PathBuf,
    pub reason: Rejection,
}

fn listing(skipped: &[Skipped]) -> String {
    skipped.iter().fold(String::new(), |mut text, s| {
        let _ = write!(text, "\n  {}: {}", s.dir.display(), s.reason);
        text
    })
}

/// Where the run stands at a checkpoint: enough to continue as if never stopped (the data
/// order of every epoch follows from `seed` and the epoch index alone).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Recorded {
    /// The epoch the checkpoint is of, 0-based: completed, unless `step` says otherwise.
    pub epoch: usize,
    /// The steps of `epoch` done, for a checkpoint inside it (`--save-every-steps`); absent at
    /// the epoch's end (and in checkpoints written before there were others).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub step: Option<u64>,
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

impl Recorded {
    /// Where the run goes on from this checkpoint.
    pub fn mark(&self) -> Mark {
        match self.step {
            None => Mark::epoch_start(self.epoch + 1),
            Some(step) => Mark {
                epoch: self.epoch,
                step,
            },
        }
    }

    /// Where the run goes on from this checkpoint, with the run's steps up to it.
    pub fn point(&self) -> Point {
        let Mark { epoch, step } = self.mark();
        Point {
            epoch,
            step,
            global_step: self.global_step,
        }
    }
}

/// The checkpoint folder's name: `epoch-0003` after three epochs, `epoch-0004-step-000120`
/// 120 steps into the fourth (numbered from 1, as the logs do).
fn dir_name(mark: Mark) -> String {
    match mark.step {
        0 => format!("epoch-{:04}", mark.epoch),
        steps => format!("epoch-{:04}-step-{steps:06}", mark.epoch + 1),
    }
}

/// The mark of a checkpoint folder's name, if it is one.
fn parse_dir_name(name: &str) -> Option<Mark> {
    let rest = name.strip_prefix("epoch-")?;
    let (epoch, steps) = match rest.split_once("-step-") {
        None => (rest.parse().ok()?, 0),
        Some((epoch, steps)) => {
            let epoch: usize = epoch.parse().ok()?;
            (
                epoch.checked_sub(1)?,
                steps.parse().ok().filter(|s| *s > 0)?,
            )
        }
    };
    Some(Mark { epoch, step: steps })
}

/// `state.json`: what the checkpoint records of the run, and the digest of the agreed weights.
#[derive(Serialize, Deserialize)]
struct State {
    #[serde(flatten)]
    recorded: Recorded,
    weights_sha256: String,
}

/// One epoch's outcome, as read back (and verified) on resume.
pub struct Checkpoint {
    pub dir: PathBuf,
    pub config: TrainConfig,
    pub recorded: Recorded,
    pub weights: Vec<u8>,
    pub optimizer: Vec<u8>,
    /// The teacher of a checkpoint inside a distilling epoch.
    pub teacher: Option<Vec<u8>>,
}

/// What a checkpoint holds besides its configuration and position.
pub struct Contents<'a> {
    /// The bytes the replicas agreed on, whose SHA-256 is `agreed_sha256`.
    pub weights: &'a [u8],
    pub agreed_sha256: &'a str,
    pub optimizer: &'a [u8],
    /// The epoch's teacher, for a checkpoint inside a distilling epoch.
    pub teacher: Option<&'a [u8]>,
    pub metrics: &'a records::EpochSummary,
}

/// The checkpoint a resume continues from, and the newer folders passed over.
pub struct Found {
    pub checkpoint: Checkpoint,
    pub skipped: Vec<Skipped>,
}

pub fn checkpoints_dir(out: &Path) -> PathBuf {
    RunFolder::new(out).path(Record::Checkpoints)
}

/// The folder of the checkpoint after which the run goes on at `mark`.
pub fn dir_of(out: &Path, mark: Mark) -> PathBuf {
    checkpoints_dir(out).join(dir_name(mark))
}

/// The hidden name a checkpoint folder has while it is written or removed.
fn temp_for(dir: &Path) -> PathBuf {
    let name = dir.file_name().unwrap_or_default().to_string_lossy();
    dir.with_file_name(format!(".{name}.tmp"))
}

fn is_leftover(name: &str) -> bool {
    name.starts_with(".epoch-") && name.ends_with(".tmp")
}

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> CheckpointError + '_ {
    move |source| CheckpointError::Io {
        path: path.to_path_buf(),
        source,
    }
}

/// The SHA-256 of `bytes` in lowercase hex, as `sha256sum` prints it.
fn sha256(bytes: &[u8]) -> String {
    format!("{:x}", Sha256::digest(bytes))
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

/// Writes the checkpoint of `recorded` atomically; returns its folder. The weights must be
/// the bytes the replicas agreed on: other bytes are refused before anything is written.
pub fn write(
    out: &Path,
    config: &TrainConfig,
    recorded: &Recorded,
    contents: &Contents,
) -> Result<PathBuf, CheckpointError> {
    let Contents {
        weights,
        agreed_sha256,
        optimizer,
        teacher,
        metrics,
    } = *contents;
    // Hashed once: the digest checked here goes into state.json and the manifest.
    let weights_sha256 = sha256(weights);
    if weights_sha256 != agreed_sha256 {
        return Err(CheckpointError::NotAgreed {
            found: weights_sha256,
            agreed: agreed_sha256.to_string(),
        });
    }
    let parent = checkpoints_dir(out);
    fs::create_dir_all(&parent).map_err(io(&parent))?;
    let target = dir_of(out, recorded.mark());
    let temp = temp_for(&target);
    if temp.exists() {
        fs::remove_dir_all(&temp).map_err(io(&temp))?;
    }
    fs::create_dir(&temp).map_err(io(&temp))?;
    let state = State {
        recorded: recorded.clone(),
        weights_sha256: weights_sha256.clone(),
    };
    let (config, metrics, state) = (json(config)?, json(metrics)?, json(&state)?);
    let files = [
        (WEIGHTS, weights, weights_sha256),
        (OPTIMIZER, optimizer, sha256(optimizer)),
        (CONFIG, config.as_bytes(), sha256(config.as_bytes())),
        (METRICS, metrics.as_bytes(), sha256(metrics.as_bytes())),
        (STATE, state.as_bytes(), sha256(state.as_bytes())),
    ];
    let teacher = teacher.map(|bytes| (TEACHER, bytes, sha256(bytes)));
    let mut manifest = String::new();
    for (name, bytes, digest) in files.into_iter().chain(teacher) {
        write_synced(&temp.join(name), bytes)?;
        let _ = writeln!(manifest, "{digest}  {name}");
    }
    write_synced(&temp.join(MANIFEST), manifest.as_bytes())?;
    sync_dir(&temp)?;
    if target.exists() {
        // A rerun of this point after a crash between the rename and a newer checkpoint.
        fs::remove_dir_all(&target).map_err(io(&target))?;
    }
    fs::rename(&temp, &target).map_err(io(&target))?;
    sync_dir(&parent)?;
    Ok(target)
}

/// The names and paths in `parent`; none when it does not exist.
fn entries(parent: &Path) -> Result<Vec<(String, PathBuf)>, CheckpointError> {
    match fs::read_dir(parent) {
        Ok(entries) => Ok(entries
            .filter_map(Result::ok)
            .filter_map(|e| Some((e.file_name().into_string().ok()?, e.path())))
            .collect()),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(Vec::new()),
        Err(e) => Err(io(parent)(e)),
    }
}

/// The checkpoint folders in `parent` (complete, as written atomically), oldest first.
fn complete(parent: &Path) -> Result<Vec<(Mark, PathBuf)>, CheckpointError> {
    let mut found: Vec<_> = entries(parent)?
        .into_iter()
        .filter_map(|(name, path)| Some((parse_dir_name(&name)?, path)))
        .collect();
    found.sort();
    Ok(found)
}

/// The newest checkpoint under `out` that verifies, with each newer one and why it did not.
pub fn latest(out: &Path) -> Result<Found, CheckpointError> {
    let parent = checkpoints_dir(out);
    let complete = complete(&parent)?;
    if complete.is_empty() {
        return Err(CheckpointError::None(parent));
    }
    let mut skipped = Vec::new();
    for (_, dir) in complete.into_iter().rev() {
        match load(&dir) {
            Ok(checkpoint) => {
                return Ok(Found {
                    checkpoint,
                    skipped,
                });
            }
            Err(reason) => skipped.push(Skipped { dir, reason }),
        }
    }
    Err(CheckpointError::NoneVerifies { parent, skipped })
}

/// Reads the checkpoint in `dir`, every file checked against the manifest.
pub fn load(dir: &Path) -> Result<Checkpoint, Rejection> {
    let digests = read_manifest(dir)?;
    let verified = |file: &'static str| {
        let bytes = read_file(dir, file)?;
        let (recorded, found) = (&digests[file], sha256(&bytes));
        if *recorded != found {
            let recorded = recorded.clone();
            return Err(Rejection::Digest {
                file,
                recorded,
                found,
            });
        }
        Ok(bytes)
    };
    let state: State = serde_json::from_slice(&verified(STATE)?).map_err(json_in(STATE))?;
    if state.weights_sha256 != digests[WEIGHTS] {
        return Err(Rejection::NotAgreed {
            agreed: state.weights_sha256,
        });
    }
    let weights = verified(WEIGHTS)?;
    let optimizer = verified(OPTIMIZER)?;
    let config = verified(CONFIG)?;
    verified(METRICS)?;
    // Fields added since it was written take their defaults.
    let config = TrainConfig::from_recorded_json(&String::from_utf8_lossy(&config))
        .map_err(json_in(CONFIG))?;
    let recorded = state.recorded;
    let teacher = match digests.contains_key(TEACHER) {
        true => Some(verified(TEACHER)?),
        false if recorded.step.is_some() && config.teacher_from_last_epoch(recorded.epoch) => {
            return Err(Rejection::Missing(TEACHER));
        }
        false => None,
    };
    Ok(Checkpoint {
        dir: dir.to_path_buf(),
        config,
        recorded,
        weights,
        optimizer,
        teacher,
    })
}

fn read_file(dir: &Path, file: &'static str) -> Result<Vec<u8>, Rejection> {
    fs::read(dir.join(file)).map_err(|source| match source.kind() {
        std::io::ErrorKind::NotFound => Rejection::Missing(file),
        _ => Rejection::Unreadable { file, source },
    })
}

fn json_in(file: &'static str) -> impl FnOnce(serde_json::Error) -> Rejection {
    move |source| Rejection::Json { file, source }
}

/// The manifest's digest of each of [`FILES`], and of [`TEACHER`] where it lists one.
fn read_manifest(dir: &Path) -> Result<BTreeMap<&'static str, String>, Rejection> {
    let text = match read_file(dir, MANIFEST) {
        Err(Rejection::Missing(_)) if from_older_release(dir) => Err(Rejection::OlderRelease),
        read => read,
    }?;
    let mut digests = BTreeMap::new();
    for (i, line) in String::from_utf8_lossy(&text).lines().enumerate() {
        let bad = |problem: String| Rejection::Manifest {
            line: i + 1,
            problem,
        };
        let (digest, name) = line
            .split_once("  ")
            .ok_or_else(|| bad("not `<sha256>  <file>`".into()))?;
        let file = FILES
            .into_iter()
            .chain([TEACHER])
            .find(|f| *f == name)
            .ok_or_else(|| bad(format!("`{name}` is no file of a checkpoint")))?;
        let hex = |b: u8| b.is_ascii_digit() || (b'a'..=b'f').contains(&b);
        if digest.len() != 64 || !digest.bytes().all(hex) {
            return Err(bad(format!("`{digest}` is no SHA-256 in lowercase hex")));
        }
        if digests.insert(file, digest.to_string()).is_some() {
            return Err(bad(format!("{file} is listed twice")));
        }
    }
    match FILES.into_iter().find(|f| !digests.contains_key(f)) {
        Some(file) => Err(Rejection::Unlisted(file)),
        None => Ok(digests),
    }
}

/// Whether `dir` looks written by a monodist older than the digests: a position without the
/// agreed weights' digest (rather than a damaged folder of this release).
fn from_older_release(dir: &Path) -> bool {
    fs::read(dir.join(STATE))
        .ok()
        .and_then(|bytes| serde_json::from_slice::<serde_json::Value>(&bytes).ok())
        .is_some_and(|state| state.get("epoch").is_some() && state.get("weights_sha256").is_none())
}

fn json<T: Serialize + ?Sized>(value: &T) -> Result<String, CheckpointError> {
    serde_json::to_string_pretty(value).map_err(|source| CheckpointError::Json {
        path: PathBuf::from("(serialising)"),
        source,
    })
}

/// Removes the hidden folders an interrupted write or prune left under `out`; returns them.
pub fn remove_leftovers(out: &Path) -> Result<Vec<PathBuf>, CheckpointError> {
    let mut removed = Vec::new();
    for (name, path) in entries(&checkpoints_dir(out))? {
        if is_leftover(&name) {
            fs::remove_dir_all(&path).map_err(io(&path))?;
            removed.push(path);
        }
    }
    Ok(removed)
}

/// `--keep-last`: after the checkpoint at `written` is written, removes all but the `count`
/// newest. That checkpoint is safely written by then, so a folder that cannot be removed is
/// worth a warning, not the run.
pub fn prune(out: &Path, written: Mark, count: NonZeroUsize) {
    match remove_older(out, written, count) {
        Ok(removed) => {
            for dir in removed {
                tracing::info!("removed {} (--keep-last {count})", dir.display());
            }
        }
        Err(e) => tracing::warn!("cannot remove an old checkpoint (--keep-last {count}): {e}"),
    }
}

/// Removes all but the `count - 1` newest checkpoints older than the one at `written`. Newer
/// ones (a resume from an older checkpoint leaves them) are replaced as the run catches up.
fn remove_older(
    out: &Path,
    written: Mark,
    count: NonZeroUsize,
) -> Result<Vec<PathBuf>, CheckpointError> {
    let older = complete(&checkpoints_dir(out))?
        .into_iter()
        .filter(|(n, _)| *n < written)
        .rev()
        .skip(count.get() - 1);
    let mut removed = Vec::new();
    for (_, dir) in older {
        // Out of the `epoch-*` names first: a crash midway leaves a leftover that the next
        // start removes, not a partial checkpoint.
        let temp = temp_for(&dir);
        fs::rename(&dir, &temp).map_err(io(&dir))?;
        fs::remove_dir_all(&temp).map_err(io(&temp))?;
        removed.push(dir);
    }
    Ok(removed)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// What the checkpoint at the end of 0-based `epoch` records.
    fn at_end_of(epoch: usize) -> Recorded {
        Recorded {
            epoch,
            step: None,
            global_step: 10 * (epoch as u64 + 1),
            steps_per_epoch: 10,
            seed: 3,
            workers: 2,
            num_samples: 40,
            weights_hash: 0xfeed,
            protocol_version: proto::PROTOCOL_VERSION,
        }
    }

    /// The checkpoint of `epoch` under `out`, its weights `[epoch; 3]`.
    fn write_epoch(out: &Path, epoch: usize) -> TrainConfig {
        let config = TrainConfig::paper("d".into(), "s".into());
        let metrics = records::EpochSummary {
            losses: [("total".to_string(), 0.5)].into(),
            ..Default::default()
        };
        let weights = [epoch as u8; 3];
        let agreed = sha256(&weights);
        let contents = Contents {
            weights: &weights,
            agreed_sha256: &agreed,
            optimizer: b"opt",
            teacher: None,
            metrics: &metrics,
        };
        write(out, &config, &at_end_of(epoch), &contents).unwrap();
        config
    }

    /// The checkpoint `steps` into `epoch` under `out`, its weights `[100 + steps; 3]`, with
    /// a teacher or not.
    fn write_inside(out: &Path, epoch: usize, steps: u64, teacher: Option<&[u8]>) -> PathBuf {
        let config = TrainConfig::paper("d".into(), "s".into());
        let weights = [100 + steps as u8; 3];
        let agreed = sha256(&weights);
        let contents = Contents {
            weights: &weights,
            agreed_sha256: &agreed,
            optimizer: b"opt",
            teacher,
            metrics: &records::EpochSummary::default(),
        };
        let inside = Recorded {
            step: Some(steps),
            ..at_end_of(epoch)
        };
        write(out, &config, &inside, &contents).unwrap()
    }

    fn epoch_dir(out: &Path, epoch: usize) -> PathBuf {
        dir_of(out, Mark::epoch_start(epoch + 1))
    }

    #[test]
    fn weights_other_than_the_agreed_are_refused_and_nothing_is_written() {
        let out = tempfile::tempdir().unwrap();
        let config = TrainConfig::paper("d".into(), "s".into());
        let metrics = records::EpochSummary::default();
        let agreed = sha256(b"agreed");
        let contents = Contents {
            weights: b"other",
            agreed_sha256: &agreed,
            optimizer: b"o",
            teacher: None,
            metrics: &metrics,
        };
        let written = write(out.path(), &config, &at_end_of(0), &contents);
        let refused = written.unwrap_err().to_string();
        assert!(
            refused.starts_with("rank 0 uploaded weights (sha256 "),
            "{refused}"
        );
        assert!(
            refused.ends_with(&format!("(sha256 {agreed}): refused")),
            "{refused}"
        );
        assert!(names(out.path()).is_empty());
    }

    /// Checkpoints of epochs `0..epochs` under `out`.
    fn write_epochs(out: &Path, epochs: usize) -> TrainConfig {
        for epoch in 0..epochs - 1 {
            write_epoch(out, epoch);
        }
        write_epoch(out, epochs - 1)
    }

    /// What `out`'s checkpoints folder holds, sorted.
    fn names(out: &Path) -> Vec<String> {
        let mut names: Vec<_> = entries(&checkpoints_dir(out))
            .unwrap()
            .into_iter()
            .map(|(name, _)| name)
            .collect();
        names.sort();
        names
    }

    /// Replaces `file` in `dir` and its manifest line: what a release that wrote it so
    /// would have left.
    fn rewrite(dir: &Path, file: &str, bytes: &[u8]) {
        fs::write(dir.join(file), bytes).unwrap();
        let manifest = fs::read_to_string(dir.join(MANIFEST)).unwrap();
        let lines: String = manifest
            .lines()
            .map(|line| match line.split_once("  ") {
                Some((_, name)) if name == file => format!("{}  {name}\n", sha256(bytes)),
                _ => format!("{line}\n"),
            })
            .collect();
        fs::write(dir.join(MANIFEST), lines).unwrap();
    }

    fn flip_four_bytes(path: &Path) {
        let mut bytes = fs::read(path).unwrap();
        let n = bytes.len().min(4);
        for b in &mut bytes[..n] {
            *b ^= 0xff;
        }
        fs::write(path, bytes).unwrap();
    }

    #[test]
    fn the_newest_checkpoint_is_written_with_digests_and_verifies() {
        let out = tempfile::tempdir().unwrap();
        assert!(matches!(latest(out.path()), Err(CheckpointError::None(_))));
        let config = write_epochs(out.path(), 2);
        let found = latest(out.path()).unwrap();
        assert!(found.skipped.is_empty());
        let checkpoint = found.checkpoint;
        assert_eq!(checkpoint.recorded, at_end_of(1));
        assert_eq!(checkpoint.weights, vec![1u8; 3]);
        assert_eq!(checkpoint.optimizer, b"opt");
        assert_eq!(checkpoint.config, config);
        assert!(checkpoint.dir.ends_with("epoch-0002"));
        // The manifest is sha256sum's format over every other file.
        let manifest = fs::read_to_string(checkpoint.dir.join(MANIFEST)).unwrap();
        for file in FILES {
            let bytes = fs::read(checkpoint.dir.join(file)).unwrap();
            let line = format!("{:x}  {file}", Sha256::digest(&bytes));
            assert!(manifest.lines().any(|l| l == line), "{line} in\n{manifest}");
        }
        let state: serde_json::Value =
            serde_json::from_slice(&fs::read(checkpoint.dir.join(STATE)).unwrap()).unwrap();
        assert_eq!(state["weights_sha256"], sha256(&[1u8; 3]));
        assert_eq!(state["epoch"], 1);
    }

    #[test]
    fn a_corrupt_checkpoint_is_skipped_for_the_one_before() {
        let out = tempfile::tempdir().unwrap();
        write_epochs(out.path(), 2);
        let newest = epoch_dir(out.path(), 1);
        flip_four_bytes(&newest.join(WEIGHTS));
        let found = latest(out.path()).unwrap();
        assert_eq!(found.checkpoint.recorded, at_end_of(0));
        assert_eq!(found.checkpoint.weights, vec![0u8; 3]);
        let [skipped] = &found.skipped[..] else {
            panic!("one skipped: {:?}", found.skipped)
        };
        assert_eq!(skipped.dir, newest);
        assert!(matches!(
            skipped.reason,
            Rejection::Digest { file: WEIGHTS, .. }
        ));
        let reason = skipped.reason.to_string();
        assert!(
            reason.contains("weights.safetensors does not match"),
            "{reason}"
        );
    }

    #[test]
    fn resume_refuses_when_no_checkpoint_verifies_and_says_why_for_each() {
        let out = tempfile::tempdir().unwrap();
        write_epochs(out.path(), 4);
        let dirs: Vec<_> = (0..4).map(|e| epoch_dir(out.path(), e)).collect();
        // From a monodist older than the digests: no manifest, no agreed weights' digest.
        fs::remove_file(dirs[0].join(MANIFEST)).unwrap();
        let state = serde_json::to_vec(&at_end_of(0)).unwrap();
        fs::write(dirs[0].join(STATE), state).unwrap();
        fs::remove_file(dirs[1].join(OPTIMIZER)).unwrap();
        rewrite(&dirs[2], CONFIG, b"{ not json");
        flip_four_bytes(&dirs[3].join(WEIGHTS));
        let Err(error) = latest(out.path()) else {
            panic!("a corrupt checkpoint was taken")
        };
        let CheckpointError::NoneVerifies { skipped, .. } = &error else {
            panic!("{error}")
        };
        let reasons: Vec<_> = skipped.iter().map(|s| s.reason.to_string()).collect();
        assert!(reasons[0].contains("weights.safetensors does not match"));
        assert!(reasons[1].contains("config.json is unreadable JSON"));
        assert!(reasons[2].contains("optimizer.safetensors is missing"));
        assert!(reasons[3].contains("older than checkpoint digests"));
        let message = error.to_string();
        for (dir, reason) in dirs.iter().rev().zip(&reasons) {
            let line = format!("{}: {reason}", dir.display());
            assert!(message.contains(&line), "{line} in\n{message}");
        }
    }

    #[test]
    fn leftover_temporary_folders_are_ignored_then_removed() {
        let out = tempfile::tempdir().unwrap();
        assert!(remove_leftovers(out.path()).unwrap().is_empty());
        write_epochs(out.path(), 1);
        let leftover = checkpoints_dir(out.path()).join(".epoch-0002.tmp");
        fs::create_dir_all(&leftover).unwrap();
        fs::write(leftover.join(WEIGHTS), b"partial").unwrap();
        assert_eq!(
            latest(out.path()).unwrap().checkpoint.recorded,
            at_end_of(0)
        );
        assert_eq!(
            remove_leftovers(out.path()).unwrap(),
            vec![leftover.clone()]
        );
        assert!(!leftover.exists());
        assert!(epoch_dir(out.path(), 0).exists());
    }

    #[test]
    fn keep_last_prunes_the_oldest_after_each_write() {
        let out = tempfile::tempdir().unwrap();
        let write_and_prune = |epoch: usize, count: usize| {
            write_epoch(out.path(), epoch);
            let written = Mark::epoch_start(epoch + 1);
            prune(out.path(), written, NonZeroUsize::new(count).unwrap());
        };
        (0..4).for_each(|epoch| write_and_prune(epoch, 2));
        assert_eq!(names(out.path()), ["epoch-0003", "epoch-0004"]);
        // Keeping one never removes the checkpoint just written.
        write_and_prune(4, 1);
        assert_eq!(names(out.path()), ["epoch-0005"]);
        // A rerun of an earlier epoch (a resume that skipped newer ones) leaves the newer
        // checkpoints for the run to replace as it catches up.
        write_and_prune(0, 1);
        assert_eq!(names(out.path()), ["epoch-0001", "epoch-0005"]);
    }

    #[test]
    fn a_checkpoint_from_before_a_field_existed_still_reads() {
        let out = tempfile::tempdir().unwrap();
        let config = write_epochs(out.path(), 1);
        let dir = epoch_dir(out.path(), 0);
        let mut recorded: serde_json::Value =
            serde_json::from_slice(&fs::read(dir.join(CONFIG)).unwrap()).unwrap();
        let method = recorded["method"].as_object_mut().unwrap();
        assert!(method.remove("sources").is_some());
        rewrite(&dir, CONFIG, recorded.to_string().as_bytes());
        let read = latest(out.path()).unwrap().checkpoint.config;
        assert_eq!(read, config);
    }

    #[test]
    fn checkpoints_inside_epochs_sort_between_the_epochs_and_keep_their_teacher() {
        let out = tempfile::tempdir().unwrap();
        write_epochs(out.path(), 1);
        let inside = write_inside(out.path(), 1, 20, Some(b"teacher"));
        assert!(inside.ends_with("epoch-0002-step-000020"), "{inside:?}");
        write_inside(out.path(), 1, 5, Some(b"older"));
        let found = latest(out.path()).unwrap().checkpoint;
        assert_eq!(found.dir, inside);
        assert_eq!(found.recorded.mark(), Mark { epoch: 1, step: 20 });
        assert_eq!(found.teacher.as_deref(), Some(&b"teacher"[..]));
        assert_eq!(found.weights, vec![120u8; 3]);
        // The epoch's own checkpoint comes after every one inside it.
        write_epoch(out.path(), 1);
        let found = latest(out.path()).unwrap().checkpoint;
        assert_eq!(found.recorded.mark(), Mark::epoch_start(2));
        assert_eq!(found.teacher, None);
        // A damaged teacher fails its digest; a distilling one without any is refused.
        flip_four_bytes(&inside.join(TEACHER));
        let rejection = load(&inside).err().unwrap();
        assert!(matches!(rejection, Rejection::Digest { file: TEACHER, .. }));
        let bare = write_inside(out.path(), 1, 30, None);
        let rejection = load(&bare).err().unwrap();
        assert!(
            matches!(rejection, Rejection::Missing(TEACHER)),
            "{rejection}"
        );
        let write_and_prune = |steps: u64| {
            write_inside(out.path(), 2, steps, Some(b"t"));
            let written = Mark {
                epoch: 2,
                step: steps,
            };
            prune(out.path(), written, NonZeroUsize::new(2).unwrap());
        };
        write_and_prune(10);
        write_and_prune(20);
        let kept = ["epoch-0003-step-000010", "epoch-0003-step-000020"];
        assert_eq!(names(out.path()), kept);
    }

    #[test]
    fn folder_names_and_marks_agree() {
        for mark in [
            Mark::epoch_start(3),
            Mark {
                epoch: 3,
                step: 120,
            },
            Mark { epoch: 0, step: 1 },
        ] {
            assert_eq!(parse_dir_name(&dir_name(mark)), Some(mark));
        }
        for name in [
            "epoch-0000-step-000003",
            "epoch-0002-step-000000",
            "epoch-x",
            "e-1",
        ] {
            assert_eq!(parse_dir_name(name), None, "{name}");
        }
    }
}
