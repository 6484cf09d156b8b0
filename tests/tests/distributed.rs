//! The distributed trainer end to end: coordinator and CPU workers as separate processes on
//! loopback, tiny synthetic data.

use std::io::{BufRead, BufReader};
use std::process::{Command, Stdio};

use burn::backend::Autodiff;
use config::TrainConfig;
use integration::*;
use model::train::Replica;
use records::Line;

type Backend = Autodiff<model::backend::Cpu>;

#[test]
fn training_checkpoints_and_resume_as_if_never_stopped() {
    let _one_at_a_time = serial();
    let straight = scratch();
    train(
        straight.path(),
        &["--workers", "2", "--batch-size", "1", "--epochs", "2"],
    );

    // Every worker reported every step; both epochs were checkpointed.
    let steps = step_lines(straight.path());
    assert_eq!(steps.len(), 2 * 2 * 2, "2 workers x 2 epochs x 2 steps");
    for step in &steps {
        let total = step.losses["total"];
        assert!(total.is_finite() && total > 0.0, "{step:?}");
        let parts = step.data_seconds + step.compute_seconds + step.allreduce_seconds;
        assert!(parts <= step.step_seconds + 1e-6, "{step:?}");
    }
    assert_eq!(epoch_lines(straight.path()).len(), 2);
    let last = checkpoint(straight.path(), 1);
    let state = read_json(&last.join("state.json"));
    assert_eq!(state["epoch"], 1);
    assert_eq!(state["global_step"], 4);
    // The second epoch distilled from the first epoch's snapshot.
    let summary = read_json(&last.join("metrics.json"));
    assert!(
        summary["losses"]["distillation"].as_f64().unwrap() > 0.0,
        "{summary}"
    );

    // The checkpoint loads into a replica that hashes as the workers' did.
    let config: TrainConfig = serde_json::from_value(read_json(&last.join("config.json"))).unwrap();
    let mut replica = Replica::<Backend>::new(&config, &Default::default()).unwrap();
    replica
        .load_state_bytes(&std::fs::read(last.join("weights.safetensors")).unwrap())
        .unwrap();
    replica
        .load_optimizer_bytes(&std::fs::read(last.join("optimizer.safetensors")).unwrap())
        .unwrap();
    assert_eq!(
        state["weights_hash"].as_u64().unwrap(),
        replica.weights_hash()
    );

    // The finished run's checkpoint teaches a two-stage run, frozen, from its first epoch on.
    let two_stage = scratch();
    let teacher = last.to_str().unwrap();
    let flags = ["--workers", "2", "--batch-size", "1", "--epochs", "1"];
    train(
        two_stage.path(),
        &[&flags[..], &["--teacher-weights", teacher]].concat(),
    );
    for step in step_lines(two_stage.path()) {
        assert!(step.losses["distillation"] > 0.0, "{step:?}");
    }
    let recorded = read_json(&checkpoint(two_stage.path(), 0).join("config.json"));
    let frozen = &recorded["method"]["teacher_weights"];
    assert_eq!(frozen["folder"], teacher, "{recorded}");
    assert_eq!(frozen["sha256"], state["weights_sha256"], "{recorded}");

    // One epoch, stop, resume for the second: the same weights as straight through.
    let stopped = scratch();
    train(
        stopped.path(),
        &["--workers", "2", "--batch-size", "1", "--epochs", "1"],
    );
    assert!(!checkpoint(stopped.path(), 1).exists());
    resume(stopped.path(), &["--epochs", "2"]);
    let resumed = read_json(&checkpoint(stopped.path(), 1).join("state.json"));
    assert_eq!(resumed["global_step"], 4);
    assert_eq!(
        resumed["weights_hash"], state["weights_hash"],
        "resumed run ends bit-identical to the straight one"
    );
    assert_eq!(
        step_lines(stopped.path()).len(),
        8,
        "metrics continue the file"
    );

    // A finished run has nothing left to resume; a fresh run refuses an old --out.
    let again = Command::new(&binaries().coordinator)
        .args(["--spawn-local", "--resume"])
        .arg("--out")
        .arg(stopped.path())
        .output()
        .unwrap();
    // (A run whose --out has checkpoints is refused without --resume.)
    let fresh = Command::new(&binaries().coordinator)
        .args(["--spawn-local", "--data"])
        .arg(dataset())
        .args(["--split", "synth", "--out"])
        .arg(stopped.path())
        .output()
        .unwrap();
    assert!(!fresh.status.success());
    let refused = String::from_utf8_lossy(&fresh.stderr);
    assert!(
        refused.contains("already holds a run") && refused.contains("--overwrite"),
        "{refused}"
    );
    assert!(!again.status.success());
    assert!(
        String::from_utf8_lossy(&again.stderr).contains("nothing left to train"),
        "{}",
        String::from_utf8_lossy(&again.stderr)
    );
}

#[test]
fn two_workers_equal_one_worker_accumulating_two_micro_batches() {
    assert_two_workers_equal_one_accumulating(1, &[]);
}

/// The authors' step from its second epoch, where their train-mode teacher distils, with drop
/// path: each sample drops the same blocks wherever it trains.
#[test]
fn two_workers_equal_one_worker_accumulating_in_the_authors_step_with_drop_path() {
    assert_two_workers_equal_one_accumulating(
        2,
        &[
            "--variant",
            "authors",
            "--encoder",
            "mpvit-tiny",
            "--drop-path",
            "0.2",
        ],
    );
}

/// Two workers of batch 1 and one worker accumulating two micro-batches of 1, with `extra`
/// flags, end the last of `epochs` with the same weights, and trained them.
fn assert_two_workers_equal_one_accumulating(epochs: usize, extra: &[&str]) {
    let _one_at_a_time = serial();
    let epochs_flag = epochs.to_string();
    let common = [
        &[
            "--batch-size",
            "1",
            "--seed",
            "11",
            "--epochs",
            &epochs_flag,
        ],
        extra,
    ]
    .concat();
    let parallel = scratch();
    train(
        parallel.path(),
        &[&common[..], &["--workers", "2"]].concat(),
    );
    let accumulated = scratch();
    train(
        accumulated.path(),
        &[&common[..], &["--workers", "1", "--grad-accum", "2"]].concat(),
    );
    let last = |dir: &tempfile::TempDir| checkpoint(dir.path(), epochs - 1);
    let weights = |dir: &tempfile::TempDir| read_tensors(&last(dir).join("weights.safetensors"));
    let (a, b) = (weights(&parallel), weights(&accumulated));
    let error = relative_difference(&a, &b);
    assert!(error < 1e-5, "relative difference {error}");
    // And training did change the weights: the comparison is not between two initialisations.
    let untrained = {
        let config: TrainConfig =
            serde_json::from_value(read_json(&last(&parallel).join("config.json"))).unwrap();
        let replica = Replica::<Backend>::new(&config, &Default::default()).unwrap();
        let dir = scratch();
        let path = dir.path().join("init.safetensors");
        std::fs::write(&path, replica.state_bytes()).unwrap();
        read_tensors(&path)
    };
    assert!(relative_difference(&a, &untrained) > 1e-6);
}

#[test]
fn a_worker_with_the_wrong_token_is_refused() {
    let _one_at_a_time = serial();
    let out = scratch();
    let mut coordinator = Command::new(&binaries().coordinator)
        .arg("--data")
        .arg(dataset())
        .args(["--split", "synth", "--height", "64", "--width", "64"])
        .args(BASELINE)
        .args([
            "--workers",
            "1",
            "--listen",
            "127.0.0.1:0",
            "--register-timeout",
            "60",
        ])
        .arg("--out")
        .arg(out.path())
        .env("MONODIST_TOKEN", "the-right-token")
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let mut lines = BufReader::new(coordinator.stderr.take().unwrap()).lines();
    let url = loop {
        let line = lines
            .next()
            .expect("the coordinator logs its address")
            .unwrap();
        if let Some(rest) = line.split("serving on ").nth(1) {
            break rest.split(';').next().unwrap().to_string();
        }
    };
    let worker = Command::new(&binaries().worker)
        .args(["--coordinator", &url, "--listen", "127.0.0.1:0"])
        .env("MONODIST_TOKEN", "a-wrong-token")
        .output()
        .unwrap();
    let _ = coordinator.kill();
    let _ = coordinator.wait();
    assert!(!worker.status.success());
    let stderr = String::from_utf8_lossy(&worker.stderr);
    assert!(stderr.contains("wrong token"), "{stderr}");
    assert!(
        stderr.contains("registering with the coordinator"),
        "{stderr}"
    );

    // And without any token the coordinator does not start at all.
    let refused = Command::new(&binaries().coordinator)
        .arg("--data")
        .arg(dataset())
        .args(["--split", "synth", "--listen", "127.0.0.1:0"])
        .arg("--out")
        .arg(out.path().join("none"))
        .env_remove("MONODIST_TOKEN")
        .output()
        .unwrap();
    assert!(!refused.status.success());
    assert!(String::from_utf8_lossy(&refused.stderr).contains("no token"));
}

#[test]
fn resume_skips_a_corrupt_checkpoint_for_the_one_before() {
    let _one_at_a_time = serial();
    let out = scratch();
    let flags = ["--workers", "2", "--batch-size", "1", "--epochs", "2"];
    train(out.path(), &[&flags[..], &BASELINE].concat());
    let second = checkpoint(out.path(), 1);
    let straight = read_json(&second.join("state.json"))["weights_hash"].clone();
    let weights = second.join("weights.safetensors");
    let mut bytes = std::fs::read(&weights).unwrap();
    for b in &mut bytes[100..104] {
        *b ^= 0xff;
    }
    std::fs::write(&weights, bytes).unwrap();
    // What a crash during a checkpoint write leaves.
    let leftover = out.path().join("checkpoints/.epoch-0003.tmp");
    std::fs::create_dir_all(&leftover).unwrap();

    let resumed = resume(out.path(), &["--epochs", "3", "--keep-last", "2"]);
    let log = String::from_utf8_lossy(&resumed.stderr);
    let skipped = format!(
        "skipped {}: weights.safetensors does not match its digest",
        second.display()
    );
    assert!(log.contains(&skipped), "{log}");
    assert!(
        log.contains(&format!("resuming {}", checkpoint(out.path(), 0).display())),
        "{log}"
    );
    assert!(
        log.contains("left by an interrupted checkpoint write"),
        "{log}"
    );
    assert!(!leftover.exists());
    // The second epoch, trained again from the first's checkpoint, ends as it did the first
    // time; --keep-last 2 removed the first epoch's checkpoint after the rewrite.
    let again = read_json(&second.join("state.json"));
    assert_eq!(again["weights_hash"], straight);
    assert_eq!(
        read_json(&checkpoint(out.path(), 2).join("state.json"))["epoch"],
        2
    );
    assert!(!checkpoint(out.path(), 0).exists());
}

/// Every depth encoder trains with the HR decoder through the coordinator on two workers
/// (whose replicas' weight hashes the coordinator compares every epoch), and the checkpoint
/// records the choice.
#[test]
fn every_encoder_trains_with_the_hr_decoder() {
    let _one_at_a_time = serial();
    for encoder in [
        "resnet18",
        "resnet50",
        "mpvit-tiny",
        "mpvit-small",
        "swin-tiny",
    ] {
        let out = scratch();
        let flags = [
            "--encoder",
            encoder,
            "--decoder",
            "hr",
            "--method",
            "baseline",
        ];
        train(
            out.path(),
            &[
                &flags[..],
                &["--workers", "2", "--batch-size", "1", "--epochs", "1"],
            ]
            .concat(),
        );
        let config = read_json(&checkpoint(out.path(), 0).join("config.json"));
        assert_eq!(config["model"]["encoder"], encoder);
        assert_eq!(config["model"]["decoder"], "hr");
        assert_eq!(step_lines(out.path()).len(), 2 * 2, "{encoder}");
    }
}

/// Validation is computed by every worker on its share of the held-out split and summed over
/// the ring: two workers give the figures one worker accumulating gives, ground-truth metrics
/// included, in metrics.jsonl and the checkpoint's metrics.json.
#[test]
fn validation_figures_are_the_whole_splits_whatever_the_workers() {
    use data::gt::{GroundTruthSource, export_ground_truth, write_ground_truth};
    use data::kitti::{KittiRaw, read_split};
    let _one_at_a_time = serial();
    let dir = scratch();
    // The training lines serve as the held-out split: 8 lines, uneven over 3 ranks' worth.
    let train_split = dataset().join("splits/synth/train_files.txt");
    let lines = std::fs::read_to_string(&train_split).unwrap();
    let val_split = dir.path().join("val_files.txt");
    let val_lines: Vec<&str> = lines.lines().take(7).collect();
    std::fs::write(&val_split, val_lines.join("\n")).unwrap();
    let entries = read_split(&val_split).unwrap();
    let source = GroundTruthSource::Velodyne(Default::default());
    let depths = export_ground_truth(&KittiRaw::new(dataset()), &entries, source, &|| ()).unwrap();
    let val_gt = dir.path().join("val_gt.npz");
    write_ground_truth(&val_gt, &depths).unwrap();
    let validation = |out: &str, shape: &[&str]| {
        let out = dir.path().join(out);
        let flags = ["--val-split", val_split.to_str().unwrap()];
        let gt = ["--val-gt", val_gt.to_str().unwrap(), "--epochs", "1"];
        train(&out, &[shape, &flags, &gt].concat());
        let epoch = epoch_lines(&out).remove(0);
        let recorded = read_json(&checkpoint(&out, 0).join("metrics.json"));
        let recorded: records::EpochSummary = serde_json::from_value(recorded).unwrap();
        assert_eq!(recorded, epoch.summary);
        // TensorBoard's file holds the figures and rank 0's pictures (the coordinator's unit
        // test reads such a file back with TensorBoard itself).
        let events = std::fs::read_dir(out.join("tensorboard"))
            .unwrap()
            .next()
            .unwrap();
        let events = std::fs::read(events.unwrap().path()).unwrap();
        let holds = |needle: &[u8]| events.windows(needle.len()).any(|w| w == needle);
        for needle in [
            &b"val/abs_rel"[..],
            b"val/0/disparity",
            b"val/0/offsets",
            b"\x89PNG",
        ] {
            assert!(holds(needle), "{}", String::from_utf8_lossy(needle));
        }
        epoch.summary.validation
    };
    let two = validation("two", &["--workers", "2", "--batch-size", "1"]);
    let one = validation(
        "one",
        &["--workers", "1", "--batch-size", "1", "--grad-accum", "2"],
    );
    for name in ["loss", "photometric", "smoothness", "abs_rel", "rmse", "a1"] {
        let (a, b) = (two[name], one[name]);
        assert!(a.is_finite() && a >= 0.0, "{name}: {two:?}");
        assert!(
            (a - b).abs() <= 1e-5 * b.abs().max(1.0),
            "{name}: {two:?} vs {one:?}"
        );
    }
    assert!(two["a1"] <= 1.0, "{two:?}");
}

#[test]
fn batches_emptied_by_skip_bad_are_counted_and_never_trained_on() {
    let _one_at_a_time = serial();
    let data = scratch();
    let root = data.path().join("data");
    copy_dir(dataset(), &root);
    // One unreadable frame of each camera: each sample it is part of (target or neighbour)
    // is dropped, and in batches of one that empties the batch.
    let frames = frames_named(&root, "0000000005.");
    assert!(!frames.is_empty(), "frame 5 of the synthetic drive");
    for frame in frames {
        std::fs::write(&frame, b"not an image").unwrap();
    }
    let out = scratch();
    let flags = [
        "--workers",
        "2",
        "--batch-size",
        "1",
        "--epochs",
        "2",
        "--skip-bad",
    ];
    train_on(&root, out.path(), &[&flags[..], &BASELINE].concat());

    let steps = step_lines(out.path());
    let skipped: Vec<_> = steps.iter().filter(|s| s.skipped_batches > 0).collect();
    assert!(!skipped.is_empty(), "no batch was emptied: {steps:?}");
    for step in &skipped {
        assert_eq!(step.images, 0, "{step:?}");
        assert!(step.losses.is_empty(), "{step:?}");
    }
    let counted: u64 = epoch_lines(out.path())
        .iter()
        .map(|e| e.summary.skipped_batches)
        .sum();
    assert_eq!(counted, skipped.len() as u64);
    let weights = read_tensors(&checkpoint(out.path(), 1).join("weights.safetensors"));
    assert!(weights.values().flatten().all(|v| v.is_finite()));
}

/// The camera images under `dir` whose name starts with `prefix` (not the ground truth).
fn frames_named(dir: &std::path::Path, prefix: &str) -> Vec<std::path::PathBuf> {
    let Ok(entries) = std::fs::read_dir(dir) else {
        return Vec::new();
    };
    entries
        .flatten()
        .flat_map(|entry| {
            let path = entry.path();
            if path.is_dir() && entry.file_name() != "proj_depth" {
                frames_named(&path, prefix)
            } else if entry.file_name().to_string_lossy().starts_with(prefix) {
                vec![path]
            } else {
                Vec::new()
            }
        })
        .collect()
}

/// `--save-every-steps 1` checkpoints inside each two-step epoch too (the second epoch's with
/// its teacher), and a resume from either of those ends bit-identical to the run straight
/// through, its metrics.jsonl holding each step once.
#[test]
fn checkpoints_inside_epochs_resume_as_if_never_stopped() {
    let _one_at_a_time = serial();
    let flags = ["--workers", "2", "--batch-size", "1", "--epochs", "2"];
    let straight = scratch();
    train(
        straight.path(),
        &[&flags[..], &["--save-every-steps", "1"]].concat(),
    );
    let checkpoints = straight.path().join("checkpoints");
    let mut names: Vec<String> = std::fs::read_dir(&checkpoints)
        .unwrap()
        .map(|e| e.unwrap().file_name().into_string().unwrap())
        .collect();
    // In the order the run wrote them.
    let written = [
        "epoch-0001-step-000001",
        "epoch-0001",
        "epoch-0002-step-000001",
        "epoch-0002",
    ];
    names.sort_by_key(|name| written.iter().position(|w| w == name));
    assert_eq!(names, written);
    assert!(
        checkpoints
            .join(written[2])
            .join("teacher.safetensors")
            .exists()
    );
    assert!(
        !checkpoints
            .join(written[0])
            .join("teacher.safetensors")
            .exists()
    );
    let inside = read_json(&checkpoints.join(written[2]).join("state.json"));
    assert_eq!(
        (inside["epoch"].as_u64(), inside["step"].as_u64()),
        (Some(1), Some(1))
    );
    assert_eq!(inside["global_step"], 3);
    let inside = metric_lines(straight.path());
    let inside = inside.iter().filter(|l| matches!(l, Line::Checkpoint(_)));
    assert_eq!(inside.count(), 2);
    let finished = read_json(&checkpoint(straight.path(), 1).join("state.json"));

    for (index, resumed_from) in [(0, written[0]), (2, written[2])] {
        let out = scratch();
        copy_dir(straight.path(), out.path());
        // Stopped right after that checkpoint: the newer ones were never written.
        for newer in &written[index + 1..] {
            std::fs::remove_dir_all(out.path().join("checkpoints").join(newer)).unwrap();
        }
        resume(out.path(), &[]);
        let state = read_json(&checkpoint(out.path(), 1).join("state.json"));
        assert_eq!(
            state["weights_hash"], finished["weights_hash"],
            "resumed from {resumed_from}"
        );
        let steps = recorded_steps(out.path());
        let each_once: Vec<(u64, u64)> =
            (0..2).flat_map(|r| (1..=4).map(move |s| (r, s))).collect();
        assert_eq!(steps, each_once, "resumed from {resumed_from}");
        assert_eq!(epoch_lines(out.path()).len(), 2);
    }
}
