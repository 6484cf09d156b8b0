//! Runs whose workers the test starts itself, as on a cluster: a coordinator without
//! `--spawn-local` on a loopback port, and `worker --coordinator URL` processes.

use std::fs::File;
use std::io::{BufRead, BufReader};
use std::net::SocketAddr;
use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::sync::mpsc;
use std::time::{Duration, Instant};

use crate::{binaries, dataset};

/// The run's shared secret.
pub const TOKEN: &str = "remote-token";

/// The coordinator of a run of two workers on `out` (64x64, batch 1, two-step epochs, plus
/// `extra` flags), listening on a loopback port; its log lines as they come, and its address.
pub fn start_coordinator(
    out: &Path,
    extra: &[&str],
) -> (Child, mpsc::Receiver<String>, SocketAddr) {
    let mut child = Command::new(&binaries().coordinator)
        .arg("--data")
        .arg(dataset())
        .args(["--split", "synth", "--height", "64", "--width", "64"])
        .args(["--workers", "2", "--batch-size", "1", "--steps", "2"])
        .args(["--listen", "127.0.0.1:0"])
        .args(extra)
        .arg("--out")
        .arg(out)
        .env("MONODIST_TOKEN", TOKEN)
        .stderr(Stdio::piped())
        .spawn()
        .expect("the coordinator starts");
    let (send, lines) = mpsc::channel();
    let stderr = BufReader::new(child.stderr.take().expect("piped"));
    std::thread::spawn(move || {
        for line in stderr.lines().map_while(Result::ok) {
            let _ = send.send(line);
        }
    });
    let mut seen = Vec::new();
    let address = loop {
        let line = lines
            .recv_timeout(Duration::from_secs(60))
            .unwrap_or_else(|_| panic!("no address logged:\n{}", seen.join("\n")));
        if let Some(rest) = line.split("serving on http://").nth(1) {
            break rest.split(';').next().unwrap().parse().unwrap();
        }
        seen.push(line);
    };
    (child, lines, address)
}

/// A worker of the run at `coordinator`, its Peer service on `port` (0: any), logging to
/// `out/worker-NAME.log`.
pub fn start_worker(out: &Path, name: &str, coordinator: &SocketAddr, port: u16) -> Child {
    let log = File::create(out.join(format!("worker-{name}.log"))).unwrap();
    Command::new(&binaries().worker)
        .args(["--coordinator", &format!("http://{coordinator}")])
        .args(["--listen", &format!("127.0.0.1:{port}")])
        .env("MONODIST_TOKEN", TOKEN)
        .env("RAYON_NUM_THREADS", "1")
        .stderr(log)
        .spawn()
        .expect("the worker starts")
}

/// The logs of the workers named `names` under `out`.
pub fn worker_logs(out: &Path, names: &[&str]) -> Vec<String> {
    names
        .iter()
        .map(|name| std::fs::read_to_string(out.join(format!("worker-{name}.log"))).unwrap())
        .collect()
}

/// A process of the test, killed if the test ends before it does.
pub struct Running(pub Child);

impl Running {
    /// Its exit status; panics after `limit`.
    pub fn wait(&mut self, limit: Duration) -> std::process::ExitStatus {
        let started = Instant::now();
        loop {
            if let Some(status) = self.0.try_wait().unwrap() {
                return status;
            }
            assert!(
                started.elapsed() < limit,
                "process {} still runs after {limit:?}",
                self.0.id()
            );
            std::thread::sleep(Duration::from_millis(200));
        }
    }
}

impl Drop for Running {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}
