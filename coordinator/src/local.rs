//! `--spawn-local`: the worker processes of a run on this machine.

use std::fs::File;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};

use anyhow::{Context, Result, bail};
use proto::auth::{TOKEN_ENV, Token};

/// The spawned workers, killed when dropped.
pub struct LocalWorkers {
    children: Vec<Child>,
    logs: PathBuf,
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
    pub tls: Vec<(&'static str, PathBuf)>,
    pub logs: &'a Path,
}

impl LocalWorkers {
    pub fn spawn(options: SpawnOptions) -> Result<Self> {
        std::fs::create_dir_all(options.logs)
            .with_context(|| format!("creating {}", options.logs.display()))?;
        let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
        let threads = (cores / options.count).max(1).to_string();
        let mut children = Vec::with_capacity(options.count);
        for i in 0..options.count {
            let log_path = options.logs.join(format!("worker-{i}.log"));
            let log = File::create(&log_path)
                .with_context(|| format!("creating {}", log_path.display()))?;
            let mut command = Command::new(options.bin);
            command
                .args(["--coordinator", options.coordinator])
                .args(["--backend", options.backend])
                .args(["--listen", "127.0.0.1:0"])
                .env(TOKEN_ENV, options.token.secret())
                .stdin(Stdio::null())
                .stdout(log.try_clone()?)
                .stderr(log);
            for (flag, path) in &options.tls {
                command.arg(flag).arg(path);
            }
            if let Some(device) = options.devices.get(i) {
                command.args(["--device", &device.to_string()]);
            }
            // Share the cores instead of every worker's thread pool claiming all of them.
            if std::env::var_os("RAYON_NUM_THREADS").is_none() {
                command.env("RAYON_NUM_THREADS", &threads);
            }
            let child = command
                .spawn()
                .with_context(|| format!("starting {}", options.bin.display()))?;
            tracing::info!(
                "started local worker {i} (pid {}), log {}",
                child.id(),
                log_path.display()
            );
            children.push(child);
        }
        Ok(LocalWorkers {
            children,
            logs: options.logs.to_path_buf(),
        })
    }

    /// A worker process that has exited unsuccessfully, as a message.
    pub fn failure(&mut self) -> Option<String> {
        self.children
            .iter_mut()
            .enumerate()
            .find_map(|(i, child)| match child.try_wait() {
                Ok(Some(status)) if !status.success() => Some(format!(
                    "local worker {i} (pid {}) exited with {status}; see {}",
                    child.id(),
                    self.logs.join(format!("worker-{i}.log")).display()
                )),
                _ => None,
            })
    }

    /// Waits for the workers to exit after the run finished.
    pub fn wait(mut self) -> Result<()> {
        for (i, child) in self.children.iter_mut().enumerate() {
            let status = child.wait()?;
            if !status.success() {
                bail!("local worker {i} exited with {status}");
            }
        }
        self.children.clear();
        Ok(())
    }
}

impl Drop for LocalWorkers {
    fn drop(&mut self) {
        for child in &mut self.children {
            if let Ok(None) = child.try_wait() {
                let _ = child.kill();
                let _ = child.wait();
            }
        }
    }
}
