//! `--spawn-local`: the worker processes of a run on this machine.

use std::fs::File;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};

use anyhow::{Context, Result, bail};
use proto::auth::{TOKEN_ENV, Token};

/// The spawned workers, killed when dropped.
pub struct LocalWorkers {
    workers: Vec<Worker>,
    logs: PathBuf,
}

/// One worker process: its command line, kept to start it again, how often it was, and
/// where it logs.
struct Worker {
    command: Command,
    child: Child,
    restarts: usize,
    log: PathBuf,
    /// The rank the process registered as, once it has.
    rank: Option<usize>,
}

/// A local worker process that exited unsuccessfully.
#[derive(Debug)]
pub struct WorkerFailure {
    /// Which worker, in the order they were spawned (a worker's rank is the coordinator's
    /// choice, at registration; the message names it where the worker got that far).
    pub index: usize,
    /// Its process id.
    pub pid: u32,
    /// What happened and where its log is.
    pub message: String,
}

/// The `worker` binary beside this executable.
pub fn default_worker_bin() -> Result<PathBuf> {
    let exe = std::env::current_exe().context("locating this executable")?;
    let bin = exe.with_file_name(format!("worker{}", std::env::consts::EXE_SUFFIX));
    if !bin.is_file() {
        bail!(
            "no worker binary at {} (build it with `cargo build -p worker`, or pass --worker-bin)",
            bin.display()
        );
    }
    Ok(bin)
}

pub struct SpawnOptions<'a> {
    pub count: usize,
    pub bin: &'a Path,
    pub coordinator: &'a str,
    pub token: &'a Token,
    pub backend: &'a str,
    /// Each worker's `--device`, by rank; empty leaves every worker on its default device.
    pub devices: &'a [usize],
    /// `--tls-cert`, `--tls-key`, `--tls-ca` (and `--tls-client-ca`) to hand on.
    pub tls: Vec<(String, PathBuf)>,
    pub logs: &'a Path,
}

impl SpawnOptions<'_> {
    /// The command line of worker `index`, its output not yet directed.
    fn command(&self, index: usize) -> Command {
        let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
        let threads = (cores / self.count).max(1).to_string();
        let mut command = Command::new(self.bin);
        command
            .args(["--coordinator", self.coordinator])
            .args(["--backend", self.backend])
            .args(["--listen", "127.0.0.1:0"])
            .env(TOKEN_ENV, self.token.secret())
            .stdin(Stdio::null());
        for (flag, path) in &self.tls {
            command.arg(flag).arg(path);
        }
        if let Some(device) = self.devices.get(index) {
            command.args(["--device", &device.to_string()]);
        }
        // Share the cores instead of every worker's thread pool claiming all of them.
        if std::env::var_os("RAYON_NUM_THREADS").is_none() {
            command.env("RAYON_NUM_THREADS", &threads);
        }
        command
    }
}

impl LocalWorkers {
    pub fn spawn(options: SpawnOptions) -> Result<Self> {
        std::fs::create_dir_all(options.logs)
            .with_context(|| format!("creating {}", options.logs.display()))?;
        let logs = options.logs.to_path_buf();
        let workers = (0..options.count)
            .map(|index| {
                let mut command = options.command(index);
                let log = unranked_log(&logs, index, 0);
                let child = start(&mut command, index, &log)?;
                Ok(Worker {
                    command,
                    child,
                    restarts: 0,
                    log,
                    rank: None,
                })
            })
            .collect::<Result<_>>()?;
        Ok(LocalWorkers { workers, logs })
    }

    /// Starts worker `index` again with the same command line, killing it first if it still
    /// runs. Each start logs to a file of its own (`worker-I.restart-K.log` for the Kth
    /// restart until it registers), so that the log of the process that died stays as it
    /// ended.
    pub fn respawn(&mut self, index: usize) -> Result<()> {
        let worker = &mut self.workers[index];
        stop(&mut worker.child);
        worker.restarts += 1;
        worker.log = unranked_log(&self.logs, index, worker.restarts);
        worker.rank = None;
        worker.child = start(&mut worker.command, index, &worker.log)?;
        Ok(())
    }

    /// Names the log of each worker that has registered since the last call by its rank,
    /// the name a reader looks for: `rank-R.log`, then `rank-R.restart-K.log` for the Kth
    /// process that took rank R. `rank_of_pid` is the run's record of who registered.
    pub fn name_logs_by_rank(&mut self, rank_of_pid: impl Fn(u32) -> Option<usize>) {
        let unranked = self
            .workers
            .iter_mut()
            .enumerate()
            .filter(|(_, w)| w.rank.is_none());
        for (index, worker) in unranked {
            let pid = worker.child.id();
            let Some(rank) = rank_of_pid(pid) else {
                continue;
            };
            worker.rank = Some(rank);
            let ranked = ranked_log(&self.logs, rank);
            match std::fs::rename(&worker.log, &ranked) {
                Ok(()) => worker.log = ranked,
                Err(e) => tracing::warn!("cannot rename {}: {e}", worker.log.display()),
            }
            tracing::info!(
                "local worker {index} (pid {pid}) is rank {rank}, log {}",
                worker.log.display()
            );
        }
    }

    /// The index of the worker running as process `pid`, if one does.
    pub fn index_of(&self, pid: u32) -> Option<usize> {
        self.workers.iter().position(|w| w.child.id() == pid)
    }

    /// A worker process that has exited unsuccessfully: which one, and a message naming it
    /// and its log.
    pub fn failure(&mut self) -> Option<WorkerFailure> {
        self.workers
            .iter_mut()
            .enumerate()
            .find_map(|(index, worker)| match worker.child.try_wait() {
                Ok(Some(status)) if !status.success() => {
                    let pid = worker.child.id();
                    // A registered worker's rank is named by whoever reports its loss.
                    let who = match worker.rank {
                        Some(_) => format!("local worker {index} (pid {pid})"),
                        None => format!("local worker {index} (pid {pid}, not registered)"),
                    };
                    let reason = last_error(&worker.log).map(|e| format!(" ({e})"));
                    Some(WorkerFailure {
                        index,
                        pid,
                        message: format!(
                            "{who} exited with {status}{}; see {}",
                            reason.unwrap_or_default(),
                            worker.log.display()
                        ),
                    })
                }
                _ => None,
            })
    }

    /// Waits for the workers to exit after the run finished.
    pub fn wait(mut self) -> Result<()> {
        for (i, worker) in self.workers.iter_mut().enumerate() {
            let status = worker.child.wait()?;
            if !status.success() {
                bail!("local worker {i} exited with {status}");
            }
        }
        self.workers.clear();
        Ok(())
    }
}

/// The last error line in `log` (`error: ...`, as the daemons and clap end), so that a
/// failure says why without opening the log.
fn last_error(log: &Path) -> Option<String> {
    let text = std::fs::read_to_string(log).ok()?;
    let line = text
        .lines()
        .rev()
        .map(str::trim)
        .find(|l| l.starts_with("error:"))?;
    Some(line.to_owned())
}

/// The log of worker `index` after `restarts` restarts, until it registers.
fn unranked_log(logs: &Path, index: usize, restarts: usize) -> PathBuf {
    match restarts {
        0 => logs.join(format!("worker-{index}.log")),
        k => logs.join(format!("worker-{index}.restart-{k}.log")),
    }
}

/// The first free name for the log of a process that registered as `rank`.
fn ranked_log(logs: &Path, rank: usize) -> PathBuf {
    std::iter::once(logs.join(format!("rank-{rank}.log")))
        .chain((1..).map(|k| logs.join(format!("rank-{rank}.restart-{k}.log"))))
        .find(|path| !path.exists())
        .expect("an unbounded sequence of names has a free one")
}

/// Starts `command` as worker `index`, its output going to a new file at `log_path`.
fn start(command: &mut Command, index: usize, log_path: &Path) -> Result<Child> {
    let log = File::create(log_path).with_context(|| format!("creating {}", log_path.display()))?;
    let child = command
        .stdout(log.try_clone()?)
        .stderr(log)
        .spawn()
        .with_context(|| format!("starting {}", command.get_program().display()))?;
    tracing::info!(
        "started local worker {index} (pid {}), log {}",
        child.id(),
        log_path.display()
    );
    Ok(child)
}

/// Kills `child` unless it has exited, and reaps it.
fn stop(child: &mut Child) {
    if let Ok(None) = child.try_wait() {
        let _ = child.kill();
        let _ = child.wait();
    }
}

impl Drop for LocalWorkers {
    fn drop(&mut self) {
        for worker in &mut self.workers {
            stop(&mut worker.child);
        }
    }
}

#[cfg(test)]
mod tests {
    use std::os::unix::fs::PermissionsExt;
    use std::time::{Duration, Instant};

    use super::*;

    /// A stand-in for the worker binary: worker 1 (`--device 1`) fails with status 3, the
    /// other waits to be killed; both say how they were started.
    const FAKE_WORKER: &str = "#!/bin/sh\necho \"started with $*\"\n\
        case \"$*\" in *\"--device 1\"*) echo \"error: device 1 is broken\" >&2; exit 3 ;; esac\n\
        exec sleep 60\n";

    /// The first failure, waiting for it for at most a few seconds.
    fn next_failure(workers: &mut LocalWorkers) -> WorkerFailure {
        let deadline = Instant::now() + Duration::from_secs(10);
        loop {
            if let Some(failure) = workers.failure() {
                return failure;
            }
            assert!(Instant::now() < deadline, "no worker failed");
            std::thread::sleep(Duration::from_millis(20));
        }
    }

    /// Two fake workers on `devices`, logging under `dir/logs`.
    fn fake_workers(dir: &Path, devices: &[usize]) -> LocalWorkers {
        let bin = dir.join("fake-worker");
        std::fs::write(&bin, FAKE_WORKER).unwrap();
        std::fs::set_permissions(&bin, std::fs::Permissions::from_mode(0o755)).unwrap();
        LocalWorkers::spawn(SpawnOptions {
            count: 2,
            bin: &bin,
            coordinator: "http://127.0.0.1:1",
            token: &Token::generate(),
            backend: "ndarray",
            devices,
            tls: Vec::new(),
            logs: &dir.join("logs"),
        })
        .unwrap()
    }

    /// The log at `path` once the fake worker has said how it was started.
    fn started_log(path: &Path) -> String {
        let deadline = Instant::now() + Duration::from_secs(10);
        loop {
            let text = std::fs::read_to_string(path).unwrap_or_default();
            if text.contains("started with") || Instant::now() > deadline {
                return text;
            }
            std::thread::sleep(Duration::from_millis(20));
        }
    }

    #[test]
    fn a_registered_worker_logs_under_its_rank_and_so_does_its_replacement() {
        let dir = tempfile::tempdir().unwrap();
        let logs = dir.path().join("logs");
        let mut workers = fake_workers(dir.path(), &[0, 2]);
        let first = workers.workers[0].child.id();
        // Ranks go by registration: here the second worker registered first.
        workers.name_logs_by_rank(|pid| Some(if pid == first { 1 } else { 0 }));
        assert!(started_log(&logs.join("rank-1.log")).contains("--device 0"));
        assert!(started_log(&logs.join("rank-0.log")).contains("--device 2"));
        workers.respawn(0).unwrap();
        assert!(logs.join("worker-0.restart-1.log").exists());
        let replacement = workers.workers[0].child.id();
        workers.name_logs_by_rank(|pid| (pid == replacement).then_some(1));
        assert!(started_log(&logs.join("rank-1.restart-1.log")).contains("--device 0"));
        let mut names: Vec<_> = std::fs::read_dir(&logs)
            .unwrap()
            .map(|e| e.unwrap().file_name().into_string().unwrap())
            .collect();
        names.sort();
        assert_eq!(names, ["rank-0.log", "rank-1.log", "rank-1.restart-1.log"]);
    }

    #[test]
    fn a_failed_worker_is_named_and_respawned_with_the_same_command_line_and_a_new_log() {
        let dir = tempfile::tempdir().unwrap();
        let logs = dir.path().join("logs");
        let mut workers = fake_workers(dir.path(), &[0, 1]);
        let failure = next_failure(&mut workers);
        assert_eq!(failure.index, 1);
        assert!(
            failure.message.starts_with("local worker 1 (pid ")
                && failure.message.contains(", not registered) exited with")
                && failure
                    .message
                    .contains("exited with exit status: 3 (error: device 1 is broken); see ")
                && failure.message.ends_with("worker-1.log"),
            "{}",
            failure.message
        );
        workers.respawn(1).unwrap();
        let again = next_failure(&mut workers);
        assert_eq!(again.index, 1);
        assert!(
            again.message.ends_with("worker-1.restart-1.log"),
            "{}",
            again.message
        );
        let first = std::fs::read_to_string(logs.join("worker-1.log")).unwrap();
        let second = std::fs::read_to_string(logs.join("worker-1.restart-1.log")).unwrap();
        assert_eq!(first, second);
        assert!(
            first.contains("--coordinator http://127.0.0.1:1"),
            "{first}"
        );
        assert!(first.contains("--device 1"), "{first}");
    }
}
