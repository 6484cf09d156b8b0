//! Harness for the end-to-end tests: builds the binaries, makes a tiny synthetic dataset, runs
//! the coordinator (which starts its workers) and reads what a run leaves behind.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::sync::{Mutex, MutexGuard, OnceLock};

use data::synth::{SynthConfig, generate};
use records::{EpochLine, Line, StepLine};

pub mod remote;

pub struct Binaries {
    pub coordinator: PathBuf,
    pub worker: PathBuf,
}

/// `coordinator` and `worker`, built once per test process in the tests' profile; the
/// coordinator finds the worker beside itself.
pub fn binaries() -> &'static Binaries {
    static BINARIES: OnceLock<Binaries> = OnceLock::new();
    BINARIES.get_or_init(|| {
        let build = |name: &str| {
            // The workspace's manifest selects its default members and resolves features as
            // the README's `cargo test --release` at the root did, so the dependencies it built
            // are reused; `-p NAME` resolves them for NAME alone and rebuilds every crate whose
            // features differ (the model crate among them).
            package_env()
                .fold(escargot::CargoBuild::new(), |build, key| {
                    build.env_remove(key)
                })
                .manifest_path(concat!(env!("CARGO_MANIFEST_DIR"), "/../Cargo.toml"))
                .bin(name)
                .current_release()
                .run()
                .unwrap_or_else(|e| panic!("building {name}: {e}"))
                .path()
                .to_path_buf()
        };
        let worker = build("worker");
        let coordinator = build("coordinator");
        assert_eq!(
            worker.parent(),
            coordinator.parent(),
            "binaries side by side"
        );
        Binaries {
            coordinator,
            worker,
        }
    })
}

/// What cargo tells this test process about the package under test. A cargo started from here
/// must not inherit it: `ring`'s build script watches CARGO_PKG_NAME and CARGO_MANIFEST_DIR,
/// and their values here rebuilt ring, rustls and tonic, and again in the next `cargo test`.
fn package_env() -> impl Iterator<Item = String> {
    const SET_BY_CARGO: [&str; 7] = [
        "CARGO_PKG_",
        "CARGO_MANIFEST_",
        "CARGO_CRATE_",
        "CARGO_BIN_",
        "CARGO_PRIMARY_PACKAGE",
        "CARGO_TARGET_TMPDIR",
        "CARGO_RUSTC_CURRENT_DIR",
    ];
    std::env::vars_os()
        .filter_map(|(key, _)| key.into_string().ok())
        .filter(|key| SET_BY_CARGO.iter().any(|prefix| key.starts_with(prefix)))
}

/// A synthetic KITTI-layout dataset of 8 training triplets, made once per test process.
pub fn dataset() -> &'static Path {
    static DATA: OnceLock<tempfile::TempDir> = OnceLock::new();
    DATA.get_or_init(|| {
        let dir = scratch();
        let config = SynthConfig {
            seed: 5,
            drives: 1,
            frames: 10,
            width: 96,
            height: 64,
            val_fraction: 0.0,
            test_fraction: 0.0,
            ..SynthConfig::default()
        };
        generate(dir.path(), &config, &|| ()).expect("synthetic dataset");
        dir
    })
    .path()
}

/// A fresh folder for a run's `--out`: in memory (`/dev/shm`) where the machine has one. Every
/// checkpoint writes and fsyncs about 360 MB (weights and AdamW's moments), which on a disk
/// costs a run seconds; what these tests check is what the run does, and the checkpoint's
/// durability has tests of its own (`coordinator/src/checkpoint.rs`).
pub fn scratch() -> tempfile::TempDir {
    let memory = Path::new("/dev/shm");
    match memory.is_dir().then(|| tempfile::tempdir_in(memory)) {
        Some(Ok(dir)) => dir,
        _ => tempfile::tempdir().expect("a temporary folder"),
    }
}

/// A copy of the folder `from` in `to`, which must not exist yet.
pub fn copy_dir(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap_or_else(|e| panic!("{}: {e}", to.display()));
    for entry in std::fs::read_dir(from)
        .expect("a readable folder")
        .flatten()
    {
        let target = to.join(entry.file_name());
        if entry.path().is_dir() {
            copy_dir(&entry.path(), &target);
        } else {
            std::fs::copy(entry.path(), &target)
                .unwrap_or_else(|e| panic!("{}: {e}", target.display()));
        }
    }
}

/// Monodepth2's step, the cheaper one, for runs whose subject is not the method (those about
/// resuming, replacing and equivalence keep the paper's: its teacher must survive them).
pub const BASELINE: [&str; 2] = ["--method", "baseline"];

/// Runs share two cores: one at a time.
pub fn serial() -> MutexGuard<'static, ()> {
    static LOCK: Mutex<()> = Mutex::new(());
    LOCK.lock().unwrap_or_else(|poisoned| poisoned.into_inner())
}

/// A fresh run: the coordinator with two-step epochs at 64x64 on the test dataset, its
/// workers started by itself, plus `extra` flags.
pub fn train(out: &Path, extra: &[&str]) -> Output {
    train_on(dataset(), out, extra)
}

/// [`train`] on the dataset at `data` (laid out as [`dataset`]'s).
pub fn train_on(data: &Path, out: &Path, extra: &[&str]) -> Output {
    let data = data.to_str().expect("a UTF-8 temporary path");
    let mut args = vec!["--data", data, "--split", "synth"];
    args.extend(["--height", "64", "--width", "64", "--steps", "2"]);
    args.extend(extra);
    coordinator(out, &args)
}

/// `--resume` of the run in `out`, plus `extra` flags.
pub fn resume(out: &Path, extra: &[&str]) -> Output {
    coordinator(out, &[&["--resume"], extra].concat())
}

/// The coordinator with `--spawn-local` on `out`; panics with its output and the worker logs
/// when it fails.
fn coordinator(out: &Path, args: &[&str]) -> Output {
    let output = Command::new(&binaries().coordinator)
        .args([
            "--spawn-local",
            "--backend",
            "cpu",
            "--heartbeat-timeout",
            "120",
        ])
        .arg("--out")
        .arg(out)
        .args(args)
        .env_remove("MONODIST_TOKEN")
        // One kernel thread per worker: the same float reduction order in every run.
        .env("RAYON_NUM_THREADS", "1")
        .output()
        .expect("the coordinator starts");
    if !output.status.success() {
        let mut logs = String::new();
        for entry in std::fs::read_dir(out.join("logs"))
            .into_iter()
            .flatten()
            .flatten()
        {
            let text = std::fs::read_to_string(entry.path()).unwrap_or_default();
            logs.push_str(&format!("--- {}\n{text}\n", entry.path().display()));
        }
        panic!(
            "coordinator {args:?} failed ({}):\n{}\n{logs}",
            output.status,
            String::from_utf8_lossy(&output.stderr)
        );
    }
    output
}

/// The folder of the checkpoint after 0-based `epoch`.
pub fn checkpoint(out: &Path, epoch: usize) -> PathBuf {
    out.join("checkpoints")
        .join(format!("epoch-{:04}", epoch + 1))
}

pub fn read_json(path: &Path) -> serde_json::Value {
    let text = std::fs::read_to_string(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    serde_json::from_str(&text).unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}

/// Every tensor of a safetensors file, as f32 values by name.
pub fn read_tensors(path: &Path) -> BTreeMap<String, Vec<f32>> {
    let bytes = std::fs::read(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let file = safetensors::SafeTensors::deserialize(&bytes).expect("valid safetensors");
    file.tensors()
        .into_iter()
        .map(|(name, view)| {
            assert_eq!(view.dtype(), safetensors::Dtype::F32, "{name}");
            let values = view
                .data()
                .chunks_exact(4)
                .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
                .collect();
            (name, values)
        })
        .collect()
}

/// The largest difference between two sets of tensors relative to the largest magnitude.
pub fn relative_difference(a: &BTreeMap<String, Vec<f32>>, b: &BTreeMap<String, Vec<f32>>) -> f64 {
    assert_eq!(
        a.keys().collect::<Vec<_>>(),
        b.keys().collect::<Vec<_>>(),
        "same tensors"
    );
    let mut diff = 0f64;
    let mut scale = 0f64;
    for (name, x) in a {
        let y = &b[name];
        assert_eq!(x.len(), y.len(), "{name}");
        for (p, q) in x.iter().zip(y) {
            diff = diff.max((*p as f64 - *q as f64).abs());
            scale = scale.max((*p as f64).abs());
        }
    }
    diff / scale.max(f64::MIN_POSITIVE)
}

/// Every line of `out`'s metrics.jsonl, of a run that has ended: a line that does not parse
/// fails the test.
pub fn metric_lines(out: &Path) -> Vec<Line> {
    let path = out.join("metrics.jsonl");
    let text = std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let parse = |l: &str| Line::parse(l).unwrap_or_else(|| panic!("not a metrics line: {l}"));
    text.lines().map(parse).collect()
}

/// The step lines of `out`'s metrics.jsonl, of a run that has ended.
pub fn step_lines(out: &Path) -> Vec<StepLine> {
    steps_of(metric_lines(out))
}

/// The step lines of a run still going: none before the file exists, and a last line the
/// coordinator is still writing is left out.
pub fn step_lines_so_far(out: &Path) -> Vec<StepLine> {
    let text = std::fs::read_to_string(out.join("metrics.jsonl")).unwrap_or_default();
    steps_of(records::lines(&text))
}

fn steps_of(lines: Vec<Line>) -> Vec<StepLine> {
    let steps = lines.into_iter();
    steps
        .filter_map(|l| if let Line::Step(s) = l { Some(s) } else { None })
        .collect()
}

/// The epoch lines of `out`'s metrics.jsonl, of a run that has ended.
pub fn epoch_lines(out: &Path) -> Vec<EpochLine> {
    let epochs = metric_lines(out).into_iter();
    epochs
        .filter_map(|l| {
            if let Line::Epoch(e) = l {
                Some(e)
            } else {
                None
            }
        })
        .collect()
}

/// Each step line's (rank, global step) in `out`'s metrics.jsonl, sorted.
pub fn recorded_steps(out: &Path) -> Vec<(u64, u64)> {
    let mut steps: Vec<(u64, u64)> = step_lines(out)
        .iter()
        .map(|s| (u64::from(s.rank), s.global_step))
        .collect();
    steps.sort();
    steps
}
