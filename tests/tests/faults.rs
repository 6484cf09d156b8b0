//! Faults end to end: a run whose coordinator stops answering must not leave its workers
//! waiting, and a run killed anywhere (coordinator or worker, mid-step or mid-checkpoint)
//! resumes to the weights it would have had. The real coordinator and two CPU worker
//! processes on loopback, tiny data.

use std::io::{BufRead, BufReader};
use std::path::Path;
use std::process::{Child, ChildStderr, Command, Stdio};
use std::sync::mpsc;
use std::time::{Duration, Instant};

use integration::remote::{Running, start_coordinator, start_worker};
use integration::*;
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use records::Line;

/// The workers' --heartbeat-patience in these tests (60 s by default), through the
/// environment the coordinator's local workers inherit.
const PATIENCE: Duration = Duration::from_secs(5);

/// How long a run may take to train its first step: seconds on a quiet machine, minutes
/// on two cores that other builds share.
const STARTUP_BOUND: Duration = Duration::from_secs(900);

/// The coordinator's --heartbeat-timeout in these tests (60 s by default).
const HEARTBEAT_TIMEOUT: u64 = 5;

/// After the patience, a worker tells the coordinator it failed (at most 5 s, since this one
/// cannot answer) and exits; the rest is room for a loaded machine.
const EXIT_BOUND: Duration = Duration::from_secs(30);

#[test]
fn workers_exit_naming_the_coordinator_when_it_stops_answering() {
    let _one_at_a_time = serial();
    let out = scratch();
    let (run, workers) = LocalRun::training(out.path());

    // SIGSTOP: the coordinator's sockets stay open and its kernel still accepts what the
    // workers send, but nothing answers: the hang of issue 32.
    signal("STOP", run.coordinator.id());
    let stopped = Instant::now();
    wait_for(EXIT_BOUND, "both workers to exit", || {
        workers.iter().all(|pid| exited(*pid))
    });
    let took = stopped.elapsed();
    signal("CONT", run.coordinator.id());
    // (The patience counts from a worker's last answer, up to a heartbeat interval before
    // the SIGSTOP: the error says it was the patience, not the time taken.)
    for i in 0..workers.len() {
        let log = std::fs::read_to_string(out.path().join(format!("logs/rank-{i}.log")))
            .expect("a worker log");
        let error = log
            .lines()
            .rev()
            .find(|l| l.starts_with("error: "))
            .unwrap_or_else(|| panic!("worker {i} ended without an error:\n{log}"));
        assert!(
            error.contains("the coordinator did not answer for 5 s"),
            "worker {i}: {error}"
        );
        eprintln!("worker {i} exited {took:.1?} after the SIGSTOP: {error}");
    }
}

#[test]
fn the_coordinator_stops_the_run_naming_a_worker_that_stops_answering() {
    let _one_at_a_time = serial();
    let out = scratch();
    let (mut run, workers) = LocalRun::training(out.path());
    signal("STOP", workers[1]);
    let stopped = Instant::now();
    // The coordinator gives up after --heartbeat-timeout and tells the other worker through
    // its heartbeat.
    let reason = run.wait_for_line(EXIT_BOUND, "stopping the run: ");
    let silent = format!("no heartbeat for {HEARTBEAT_TIMEOUT} s from rank ");
    assert!(reason.contains(&silent), "{reason}");
    let noticed = stopped.elapsed();
    wait_for(EXIT_BOUND, "the worker that kept answering to exit", || {
        exited(workers[0])
    });
    // The coordinator gives its server a few seconds to end its calls, then exits.
    let status = loop {
        if let Some(status) = run.coordinator.try_wait().unwrap() {
            break status;
        }
        assert!(
            stopped.elapsed() < Duration::from_secs(90),
            "the coordinator still runs 90 s after a worker stopped"
        );
        std::thread::sleep(Duration::from_millis(100));
    };
    assert!(!status.success());
    eprintln!(
        "stopped {noticed:.1?} after the SIGSTOP ({reason}); the coordinator exited after {:.1?}",
        stopped.elapsed()
    );
}

#[test]
fn sigterm_stops_the_run_as_cleanly_as_ctrl_c() {
    let _one_at_a_time = serial();
    let out = scratch();
    let (mut run, workers) = LocalRun::training(out.path());
    // What Slurm, Kubernetes and `kill` send.
    signal("TERM", run.coordinator.id());
    let sent = Instant::now();
    let reason = run.wait_for_line(EXIT_BOUND, "stopping the run: ");
    assert!(reason.contains("terminated (SIGTERM)"), "{reason}");
    wait_for(EXIT_BOUND, "both workers to exit", || {
        workers.iter().all(|pid| exited(*pid))
    });
    let status = loop {
        if let Some(status) = run.coordinator.try_wait().unwrap() {
            break status;
        }
        assert!(
            sent.elapsed() < EXIT_BOUND,
            "the coordinator still runs after SIGTERM"
        );
        std::thread::sleep(Duration::from_millis(100));
    };
    assert!(!status.success(), "a stopped run is no success");
    eprintln!(
        "SIGTERM: the run stopped and every process exited within {:.1?}",
        sent.elapsed()
    );
}

/// Epochs of the runs that are killed and resumed: the first checkpoint, then more to
/// interrupt.
const KILL_EPOCHS: usize = 3;

/// Where a trial kills a run.
#[derive(Debug)]
enum Kill {
    /// SIGKILL to the coordinator this long after its first checkpoint.
    CoordinatorAfter(Duration),
    /// SIGKILL to the coordinator as soon as a checkpoint's temporary folder appears.
    CoordinatorWhileWriting,
    /// SIGKILL to the worker of this rank this long after the first checkpoint.
    WorkerAfter(usize, Duration),
}

#[test]
fn a_run_killed_anywhere_resumes_to_the_weights_of_one_never_killed() {
    let _one_at_a_time = serial();
    let clean = scratch();
    let started = Instant::now();
    let mut run = LocalRun::start(clean.path(), KILL_EPOCHS, &[]);
    let status = run.coordinator.wait().unwrap();
    assert!(status.success(), "the clean run fails");
    let took = started.elapsed();
    let expected = final_digest(clean.path());
    drop(run);

    // Delays drawn from a seed, within the clean run's length: they fall mid-step, between
    // steps and at epoch ends alike.
    let mut rng = StdRng::seed_from_u64(34);
    let mut delay = || took.mul_f64(rng.random_range(0.0..0.4));
    let trials = [
        Kill::CoordinatorAfter(delay()),
        Kill::CoordinatorWhileWriting,
        Kill::WorkerAfter(1, delay()),
    ];
    for kill in trials {
        let out = scratch();
        let interrupted = kill_and_resume(out.path(), &kill);
        assert_eq!(
            final_digest(out.path()),
            expected,
            "{kill:?}: the resumed run ends elsewhere than the clean one"
        );
        eprintln!("{kill:?}: {interrupted}; resumed to the clean run's weights");
    }
}

#[test]
fn a_loss_that_is_not_finite_stops_the_run_naming_rank_step_and_the_last_checkpoint() {
    let _one_at_a_time = serial();
    let out = scratch();
    // A learning rate this large (finite, so accepted) throws the weights to around 1e38 in
    // one step: what follows overflows.
    let mut run = LocalRun::start(
        out.path(),
        KILL_EPOCHS,
        &[&BASELINE[..], &["--lr", "1e38"]].concat(),
    );
    let workers = run.worker_pids(2);
    let status = run.coordinator.wait().unwrap();
    assert!(!status.success(), "a run that diverged is no success");
    let last = run
        .lines
        .try_iter()
        .filter(|line| line.starts_with("error: "))
        .last()
        .expect("the coordinator's last words");
    assert!(last.contains("failed: the "), "{last}");
    assert!(last.contains(" is not finite in step "), "{last}");
    assert!(last.contains("; the step is not applied"), "{last}");
    assert!(
        last.contains("the last good checkpoint is ") || last.contains("no checkpoint was written"),
        "{last}"
    );
    wait_for(EXIT_BOUND, "both workers to exit", || {
        workers.iter().all(|pid| exited(*pid))
    });
    // Whatever was checkpointed before holds finite values only.
    for epoch in (0..KILL_EPOCHS).filter(|e| checkpoint(out.path(), *e).exists()) {
        let weights = read_tensors(&checkpoint(out.path(), epoch).join("weights.safetensors"));
        assert!(
            weights.values().flatten().all(|v| v.is_finite()),
            "epoch {epoch}"
        );
    }
    eprintln!("{last}");
}

/// `--max-restarts 1`: a worker killed with SIGKILL, or stopped with SIGSTOP (silent, so
/// the coordinator kills it), inside an epoch at a step drawn from a seed, is replaced, the
/// ring re-forms and the run ends with the weights of a run never faulted; metrics.jsonl
/// counts the restart and holds no worker's step twice.
#[test]
fn a_worker_lost_inside_an_epoch_is_replaced_and_the_run_ends_as_if_never_lost() {
    let _one_at_a_time = serial();
    let clean = scratch();
    let mut run = LocalRun::start(clean.path(), KILL_EPOCHS, &RESTARTS);
    assert!(
        run.coordinator.wait().unwrap().success(),
        "the clean run fails"
    );
    let expected = final_digest(clean.path());
    drop(run);
    // After its first step of an epoch: the second is in flight, no checkpoint under way.
    let mut rng = StdRng::seed_from_u64(32);
    for fault in ["KILL", "STOP", "KILL remote"] {
        let global_step = [1, 3, 5][rng.random_range(0..3)];
        let out = scratch();
        let recovered = match fault {
            "KILL remote" => lose_a_remote_worker(out.path(), global_step),
            signal => lose_a_worker(out.path(), signal, global_step),
        };
        assert_eq!(
            final_digest(out.path()),
            expected,
            "SIG{fault} after step {global_step}: the run ends elsewhere than the clean one"
        );
        let lines = metric_lines(out.path());
        let restarts = lines.iter().filter(|l| matches!(l, Line::Restart(_)));
        assert_eq!(restarts.count(), 1);
        assert_each_step_recorded(out.path(), global_step);
        eprintln!(
            "SIG{fault} to a worker after step {global_step}: ring re-formed {recovered:.1?} \
             later, the run ended with the clean run's weights"
        );
    }
}

const RESTARTS: [&str; 2] = ["--max-restarts", "1"];

/// A run with a restart whose second local worker gets SIG`fault` once step `global_step`
/// is recorded, to its end; how long after the signal the ring re-formed.
fn lose_a_worker(out: &Path, fault: &str, global_step: u64) -> Duration {
    let mut run = LocalRun::start(out, KILL_EPOCHS, &RESTARTS);
    let victim = run.worker_pids(2)[1];
    wait_for(STARTUP_BOUND, "the step before the fault", || {
        step_lines_so_far(out)
            .iter()
            .any(|s| s.global_step == global_step)
    });
    signal(fault, victim);
    let sent = Instant::now();
    run.wait_for_line(STARTUP_BOUND, "ring re-formed");
    let recovered = sent.elapsed();
    assert!(
        run.coordinator.wait().unwrap().success(),
        "the run with SIG{fault} fails"
    );
    recovered
}

/// A run whose workers the test starts, as on a cluster, with a restart: the second one
/// killed once step `global_step` is recorded and a `worker` started at once in its place
/// (it waits until the coordinator counts the silent rank as lost), to the run's end; how
/// long after the kill the ring re-formed.
fn lose_a_remote_worker(out: &Path, global_step: u64) -> Duration {
    let (epochs, timeout) = (KILL_EPOCHS.to_string(), HEARTBEAT_TIMEOUT.to_string());
    let flags = ["--epochs", &epochs, "--heartbeat-timeout", &timeout];
    let (coordinator, lines, address) = start_coordinator(out, &[&flags[..], &RESTARTS].concat());
    let mut coordinator = Running(coordinator);
    let _first = Running(start_worker(out, "0", &address, 0));
    let second = Running(start_worker(out, "1", &address, 0));
    wait_for(STARTUP_BOUND, "the step before the kill", || {
        step_lines_so_far(out)
            .iter()
            .any(|s| s.global_step == global_step)
    });
    signal("KILL", second.0.id());
    let killed = Instant::now();
    let _replacement = Running(start_worker(out, "replacement", &address, 0));
    wait_for_line(&lines, STARTUP_BOUND, "ring re-formed");
    let recovered = killed.elapsed();
    let status = coordinator.wait(STARTUP_BOUND);
    assert!(status.success(), "the remote run with a kill fails");
    recovered
}

/// No (rank, step) twice in `out`'s metrics.jsonl; every step recorded, and after
/// `global_step` by both ranks (a lost worker's report of a step it completed may have died
/// with it: the run goes on after that step).
fn assert_each_step_recorded(out: &Path, global_step: u64) {
    let steps = recorded_steps(out);
    let mut once = steps.clone();
    once.dedup();
    assert_eq!(steps, once, "a (rank, step) recorded twice");
    let total = 2 * KILL_EPOCHS as u64;
    let by = |s: u64| steps.iter().filter(|(_, g)| *g == s).count();
    assert!((1..=total).all(|s| by(s) >= 1), "{steps:?}");
    assert!((global_step + 1..=total).all(|s| by(s) == 2), "{steps:?}");
}

/// Runs, kills as `kill` says, checks that no process of the run is left behind, and
/// resumes to the end; says how far the killed run had come.
fn kill_and_resume(out: &Path, kill: &Kill) -> String {
    let mut run = LocalRun::start(out, KILL_EPOCHS, &[]);
    let workers = run.worker_pids(2);
    let first = checkpoint(out, 0).join("state.json");
    wait_for(STARTUP_BOUND, "the first checkpoint", || first.exists());
    let victim = match *kill {
        Kill::CoordinatorAfter(delay) => {
            std::thread::sleep(delay);
            run.coordinator.id()
        }
        Kill::CoordinatorWhileWriting => {
            // Polled often: the write takes a fraction of a second.
            while !writing_checkpoint(out) && run.coordinator.try_wait().unwrap().is_none() {
                std::thread::sleep(Duration::from_millis(2));
            }
            run.coordinator.id()
        }
        Kill::WorkerAfter(rank, delay) => {
            std::thread::sleep(delay);
            workers[rank]
        }
    };
    let finished = run.coordinator.try_wait().unwrap().is_some();
    if !finished {
        signal("KILL", victim);
    }
    // A killed coordinator's workers give up on it after their patience; a killed worker's
    // run stops and its coordinator ends the other one.
    let _ = run.coordinator.wait();
    wait_for(PATIENCE + EXIT_BOUND, "every worker to exit", || {
        workers.iter().all(|pid| exited(*pid))
    });
    let written = (0..KILL_EPOCHS)
        .filter(|e| checkpoint(out, *e).exists())
        .count();
    drop(run);
    if finished || written == KILL_EPOCHS {
        return format!("killed after the end, {written} checkpoints");
    }
    resume(out, &[]);
    format!("killed with {written} of {KILL_EPOCHS} checkpoints written")
}

/// Whether a checkpoint's hidden temporary folder exists under `out`.
fn writing_checkpoint(out: &Path) -> bool {
    std::fs::read_dir(out.join("checkpoints"))
        .into_iter()
        .flatten()
        .flatten()
        .any(|entry| entry.file_name().to_string_lossy().ends_with(".tmp"))
}

/// The last checkpoint's weights hash and SHA-256.
fn final_digest(out: &Path) -> (serde_json::Value, serde_json::Value) {
    let state = read_json(&checkpoint(out, KILL_EPOCHS - 1).join("state.json"));
    (
        state["weights_hash"].clone(),
        state["weights_sha256"].clone(),
    )
}

/// A coordinator with `--spawn-local`, killed with its workers when dropped.
struct LocalRun {
    coordinator: Child,
    /// The coordinator's log lines, read as they come (and so its pipe never fills).
    lines: mpsc::Receiver<String>,
    workers: Vec<u32>,
}

impl LocalRun {
    /// Two workers in batches of 1, two steps an epoch, for `epochs` epochs, and `extra`
    /// flags.
    fn start(out: &Path, epochs: usize, extra: &[&str]) -> LocalRun {
        let mut coordinator = Command::new(&binaries().coordinator)
            .args(["--spawn-local", "--backend", "cpu", "--workers", "2"])
            .arg("--data")
            .arg(dataset())
            .args(["--split", "synth", "--height", "64", "--width", "64"])
            .args(["--batch-size", "1", "--steps", "2"])
            .args(["--epochs", &epochs.to_string()])
            .args(extra)
            .args(["--heartbeat-timeout", &HEARTBEAT_TIMEOUT.to_string()])
            .arg("--out")
            .arg(out)
            .env_remove("MONODIST_TOKEN")
            .env("RAYON_NUM_THREADS", "1")
            .env(
                "MONODIST_HEARTBEAT_PATIENCE",
                PATIENCE.as_secs().to_string(),
            )
            .stderr(Stdio::piped())
            .spawn()
            .expect("the coordinator starts");
        let lines = forward(coordinator.stderr.take().expect("piped"));
        LocalRun {
            coordinator,
            lines,
            workers: Vec::new(),
        }
    }

    /// A run past its first step, long enough that it is still training when the test
    /// acts, and its two workers' process ids.
    fn training(out: &Path) -> (LocalRun, Vec<u32>) {
        // Monodepth2's step: what these runs test is the control plane, not the method.
        let mut run = LocalRun::start(out, 50, &BASELINE);
        let workers = run.worker_pids(2);
        wait_for(STARTUP_BOUND, "a step in metrics.jsonl", || {
            has_step_line(out)
        });
        (run, workers)
    }

    /// The first coordinator log line from now on that contains `text`.
    fn wait_for_line(&self, limit: Duration, text: &str) -> String {
        wait_for_line(&self.lines, limit, text)
    }

    /// The process ids of the first `count` local workers, as the coordinator logs them.
    fn worker_pids(&mut self, count: usize) -> Vec<u32> {
        let deadline = Instant::now() + Duration::from_secs(60);
        while self.workers.len() < count {
            let left = deadline.saturating_duration_since(Instant::now());
            let line = self
                .lines
                .recv_timeout(left)
                .expect("the coordinator logs its workers");
            if let Some(rest) = line.split("started local worker ").nth(1) {
                let pid = rest.split("(pid ").nth(1).and_then(|p| p.split(')').next());
                self.workers
                    .push(pid.and_then(|p| p.parse().ok()).expect("a pid"));
            }
        }
        self.workers.clone()
    }
}

impl Drop for LocalRun {
    fn drop(&mut self) {
        // SIGKILL ends a stopped process too; the workers would outlive their parent.
        for pid in &self.workers {
            if !exited(*pid) {
                signal("KILL", *pid);
            }
        }
        let _ = self.coordinator.kill();
        let _ = self.coordinator.wait();
    }
}

/// The first of the coordinator's `lines` from now on that contains `text`.
fn wait_for_line(lines: &mpsc::Receiver<String>, limit: Duration, text: &str) -> String {
    let deadline = Instant::now() + limit;
    loop {
        let left = deadline.saturating_duration_since(Instant::now());
        match lines.recv_timeout(left) {
            Ok(line) if line.contains(text) => return line,
            Ok(_) => {}
            Err(_) => panic!("the coordinator logged no `{text}` within {limit:?}"),
        }
    }
}

/// Reads `stderr` line by line on a thread of its own.
fn forward(stderr: ChildStderr) -> mpsc::Receiver<String> {
    let (send, receive) = mpsc::channel();
    std::thread::spawn(move || {
        for line in BufReader::new(stderr).lines().map_while(Result::ok) {
            if send.send(line).is_err() {
                break;
            }
        }
    });
    receive
}

/// Whether metrics.jsonl has a step line (the file grows as this reads: a last line may be
/// incomplete).
fn has_step_line(out: &Path) -> bool {
    !step_lines_so_far(out).is_empty()
}

/// Polls `done` until it holds; panics after `limit`.
fn wait_for(limit: Duration, what: &str, mut done: impl FnMut() -> bool) {
    let started = Instant::now();
    while !done() {
        assert!(started.elapsed() < limit, "no {what} within {limit:?}");
        std::thread::sleep(Duration::from_millis(100));
    }
}

/// Sends SIG`name` to `pid` with kill(1).
fn signal(name: &str, pid: u32) {
    let status = Command::new("kill")
        .arg(format!("-{name}"))
        .arg(pid.to_string())
        .status()
        .expect("kill(1) runs");
    assert!(status.success(), "kill -{name} {pid}");
}

/// Whether `pid` has exited: gone, or a zombie its stopped parent has not reaped.
fn exited(pid: u32) -> bool {
    match std::fs::read_to_string(format!("/proc/{pid}/stat")) {
        // The state follows the command name, which is in parentheses.
        Ok(stat) => stat
            .rsplit_once(')')
            .is_some_and(|(_, rest)| rest.trim_start().starts_with('Z')),
        Err(_) => true,
    }
}
