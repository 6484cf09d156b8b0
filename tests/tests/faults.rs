//! Faults end to end: a run whose coordinator stops answering must not leave its workers
//! waiting. The real coordinator and two CPU worker processes on loopback, tiny data.

use std::io::{BufRead, BufReader};
use std::path::Path;
use std::process::{Child, ChildStderr, Command, Stdio};
use std::sync::mpsc;
use std::time::{Duration, Instant};

use integration::*;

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
    let out = tempfile::tempdir().unwrap();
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
        let log = std::fs::read_to_string(out.path().join(format!("logs/worker-{i}.log")))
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
    let out = tempfile::tempdir().unwrap();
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
    let out = tempfile::tempdir().unwrap();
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

/// A coordinator with `--spawn-local`, killed with its workers when dropped.
struct LocalRun {
    coordinator: Child,
    /// The coordinator's log lines, read as they come (and so its pipe never fills).
    lines: mpsc::Receiver<String>,
    workers: Vec<u32>,
}

impl LocalRun {
    /// Long enough a run that it is still training when the test acts.
    fn start(out: &Path) -> LocalRun {
        let mut coordinator = Command::new(&binaries().coordinator)
            .args(["--spawn-local", "--backend", "cpu", "--workers", "2"])
            .arg("--data")
            .arg(dataset())
            .args(["--split", "synth", "--height", "64", "--width", "64"])
            .args(["--batch-size", "1", "--steps", "2", "--epochs", "50"])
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

    /// A run past its first step, and its two workers' process ids.
    fn training(out: &Path) -> (LocalRun, Vec<u32>) {
        let mut run = LocalRun::start(out);
        let workers = run.worker_pids(2);
        wait_for(STARTUP_BOUND, "a step in metrics.jsonl", || {
            has_step_line(out)
        });
        (run, workers)
    }

    /// The first coordinator log line from now on that contains `text`.
    fn wait_for_line(&self, limit: Duration, text: &str) -> String {
        let deadline = Instant::now() + limit;
        loop {
            let left = deadline.saturating_duration_since(Instant::now());
            match self.lines.recv_timeout(left) {
                Ok(line) if line.contains(text) => return line,
                Ok(_) => {}
                Err(_) => panic!("the coordinator logged no `{text}` within {limit:?}"),
            }
        }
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
    let text = std::fs::read_to_string(out.join("metrics.jsonl")).unwrap_or_default();
    text.lines().any(|line| {
        serde_json::from_str::<serde_json::Value>(line).is_ok_and(|v| v["kind"] == "step")
    })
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
