//! The coordinator under many ranks, on loopback:
//!
//!     cargo bench -p integration --bench coordinator_load -- [--ranks 256] [--steps 5]
//!
//! Starts the real coordinator binary for a run of `--ranks` workers (no local workers, a
//! one-epoch run) and plays every worker from this one process, speaking the real protocol
//! with tiny blobs: each registers, says it is ready, heartbeats every second, reports
//! `--steps` steps, checkpoints the epoch's end (rank 0 uploads its weights and optimizer
//! state first) and says it finished. No ring forms: the workers' peer addresses are never dialled by the
//! coordinator. Prints the registration of all ranks (first Register sent to last reply),
//! the step reports' latency (p50, p99, max), the checkpoint agreement (first Checkpoint sent
//! to last reply) and the coordinator's CPU time and peak resident memory (`/proc`).

use std::sync::Arc;
use std::time::{Duration, Instant};

use bytes::Bytes;
use integration::{binaries, dataset, scratch};
use proto::auth::Token;
use proto::coordinator_client::CoordinatorClient;
use proto::credential::Credential;
use proto::{
    BlobId, BlobKind, CheckpointRequest, HeartbeatRequest, Phase, ReadyRequest, RegisterRequest,
    ShutdownRequest, StepReport,
};
use sha2::Digest;
use tokio::sync::Barrier;
use tonic::transport::Channel;

const TOKEN: &str = "load-token";
/// The state rank 0 uploads at the checkpoint, and every rank's digest of it.
const WEIGHTS: &[u8] = b"tiny weights";

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let flag = |name: &str, default: usize| {
        args.iter()
            .position(|a| a == name)
            .and_then(|i| args.get(i + 1))
            .map_or(default, |v| v.parse().expect("a count"))
    };
    let (ranks, steps) = (flag("--ranks", 256), flag("--steps", 5));
    let out = scratch();
    let mut coordinator = std::process::Command::new(&binaries().coordinator)
        .arg("--data")
        .arg(dataset())
        .args([
            "--split", "synth", "--height", "64", "--width", "64", "--epochs", "1",
        ])
        .args(["--workers", &ranks.to_string(), "--batch-size", "1"])
        .args(["--steps", &steps.to_string(), "--no-validation"])
        .args(["--listen", "127.0.0.1:0", "--register-timeout", "120"])
        .arg("--out")
        .arg(out.path())
        .env("MONODIST_TOKEN", TOKEN)
        .stderr(std::process::Stdio::piped())
        .spawn()
        .expect("the coordinator starts");
    let (address, log) = served_address(&mut coordinator);
    let sampler = Usage::sample(coordinator.id());
    let runtime = tokio::runtime::Runtime::new().unwrap();
    let report = runtime.block_on(play(ranks, steps, &address));
    let status = coordinator.wait().expect("the coordinator ends");
    let usage = sampler.join().expect("the sampler");
    let log = log.join().expect("the log").join("\n");
    assert!(
        status.success(),
        "the coordinator failed ({status}):\n{log}"
    );
    report.print(ranks, steps);
    usage.print();
}

/// The address the coordinator logs that it serves on, and the rest of its log once it ends.
fn served_address(
    coordinator: &mut std::process::Child,
) -> (String, std::thread::JoinHandle<Vec<String>>) {
    use std::io::BufRead;
    let stderr = coordinator.stderr.take().expect("piped");
    let mut lines = std::io::BufReader::new(stderr).lines();
    let address = loop {
        let line = lines.next().expect("an address logged").unwrap();
        if let Some(rest) = line.split("serving on http://").nth(1) {
            break rest.split(';').next().unwrap().to_string();
        }
    };
    // Keep draining the log, or the coordinator blocks on a full pipe.
    let rest = std::thread::spawn(move || lines.map_while(Result::ok).collect());
    (address, rest)
}

/// What the simulated workers measured.
struct Report {
    registration: Duration,
    step_latencies: Vec<Duration>,
    checkpoint: Duration,
}

impl Report {
    fn print(&self, ranks: usize, steps: usize) {
        let mut sorted = self.step_latencies.clone();
        sorted.sort();
        let at = |q: f64| sorted[((sorted.len() - 1) as f64 * q).round() as usize];
        let ms = |d: Duration| d.as_secs_f64() * 1e3;
        println!(
            "| ranks | steps | registration of all (ms) | step report p50 / p99 / max (ms) | checkpoint agreement (ms) |"
        );
        println!("|---|---|---|---|---|");
        println!(
            "| {ranks} | {steps} | {:.1} | {:.2} / {:.2} / {:.2} | {:.1} |",
            ms(self.registration),
            ms(at(0.5)),
            ms(at(0.99)),
            ms(at(1.0)),
            ms(self.checkpoint)
        );
    }
}

/// Every rank's part of the run, concurrently; the phases are timed from the first call sent
/// to the last reply.
async fn play(ranks: usize, steps: usize, address: &str) -> Report {
    let token = Token::new(TOKEN, "the bench").unwrap();
    let barrier = Arc::new(Barrier::new(ranks));
    let started = Instant::now();
    let workers: Vec<_> = (0..ranks)
        .map(|i| {
            let (url, token, barrier) =
                (format!("http://{address}"), token.clone(), barrier.clone());
            tokio::spawn(async move { worker(i, steps, &url, &token, &barrier).await })
        })
        .collect();
    let mut timings = Vec::new();
    for worker in workers {
        timings.push(worker.await.expect("a simulated worker"));
    }
    let last = |pick: fn(&Timing) -> Instant| timings.iter().map(pick).max().unwrap();
    let first = |pick: fn(&Timing) -> Instant| timings.iter().map(pick).min().unwrap();
    Report {
        registration: last(|t| t.registered) - started,
        step_latencies: timings.iter().flat_map(|t| t.steps.clone()).collect(),
        checkpoint: last(|t| t.checkpointed) - first(|t| t.checkpoint_sent),
    }
}

/// One simulated worker's times.
struct Timing {
    registered: Instant,
    steps: Vec<Duration>,
    checkpoint_sent: Instant,
    checkpointed: Instant,
}

/// A request carrying the rank's credential.
fn with<T>(credential: &Credential, message: T) -> tonic::Request<T> {
    let mut request = tonic::Request::new(message);
    credential.attach_to(request.metadata_mut());
    request
}

async fn worker(i: usize, steps: usize, url: &str, token: &Token, barrier: &Barrier) -> Timing {
    let channel = Channel::from_shared(url.to_string())
        .unwrap()
        .connect()
        .await
        .unwrap();
    let mut client = CoordinatorClient::with_interceptor(channel, token.attach());
    let reply = client
        .register(RegisterRequest {
            protocol_version: proto::PROTOCOL_VERSION,
            peer_address: format!("127.0.0.1:{}", 20000 + i),
            hostname: "load".into(),
            backend: "cpu".into(),
            device: 0,
            pid: std::process::id(),
        })
        .await
        .expect("registered")
        .into_inner();
    let registered = Instant::now();
    let (rank, credential) = (reply.rank, Credential::parse(&reply.credential).unwrap());
    let ready = client
        .ready(with(
            &credential,
            ReadyRequest {
                rank,
                num_samples: 1 << 20,
                num_parameters: 4,
                num_bn_stats: 0,
            },
        ))
        .await
        .expect("ready")
        .into_inner();
    if reply.upload_initial_weights {
        upload(
            &mut client,
            &credential,
            BlobKind::InitialWeights,
            0,
            WEIGHTS,
        )
        .await;
    }
    barrier.wait().await;
    let beating = tokio::spawn(heartbeats(client.clone(), credential.clone(), rank));
    let mut latencies = Vec::new();
    for step in 0..steps as u64 {
        let report = StepReport {
            rank,
            epoch: 0,
            step,
            steps_per_epoch: ready.steps_per_epoch,
            global_step: step,
            losses: [("total".to_string(), 0.1)].into(),
            learning_rate: 1e-4,
            images: 1,
            ..StepReport::default()
        };
        let sent = Instant::now();
        client
            .report_step(with(&credential, report))
            .await
            .expect("step reported");
        latencies.push(sent.elapsed());
    }
    if rank == 0 {
        let step = ready.steps_per_epoch;
        upload(
            &mut client,
            &credential,
            BlobKind::CheckpointWeights,
            step,
            WEIGHTS,
        )
        .await;
        upload(
            &mut client,
            &credential,
            BlobKind::CheckpointOptimizer,
            step,
            b"tiny moments",
        )
        .await;
    }
    barrier.wait().await;
    let checkpoint_sent = Instant::now();
    let request = CheckpointRequest {
        rank,
        epoch: 0,
        weights_hash: 1,
        weights_sha256: format!("{:x}", sha2::Sha256::digest(WEIGHTS)),
        step: ready.steps_per_epoch,
        ..CheckpointRequest::default()
    };
    let end = client
        .checkpoint(with(&credential, request))
        .await
        .expect("checkpointed");
    let checkpointed = Instant::now();
    assert!(
        end.into_inner().finished,
        "a one-epoch run ends at its checkpoint"
    );
    beating.abort();
    let done = ShutdownRequest {
        rank,
        error: String::new(),
    };
    client
        .shutdown(with(&credential, done))
        .await
        .expect("shut down");
    Timing {
        registered,
        steps: latencies,
        checkpoint_sent,
        checkpointed,
    }
}

async fn upload(
    client: &mut CoordinatorClient<
        tonic::service::interceptor::InterceptedService<Channel, proto::auth::AttachToken>,
    >,
    credential: &Credential,
    kind: BlobKind,
    step: u64,
    data: &'static [u8],
) {
    let id = BlobId {
        kind: kind as i32,
        epoch: 0,
        step,
    };
    let chunks = tokio_stream::iter(proto::blob::chunks(id, Bytes::from_static(data)));
    client
        .put_blob(with(credential, chunks))
        .await
        .expect("uploaded");
}

/// A heartbeat a second, as a worker's, until aborted.
async fn heartbeats(
    mut client: CoordinatorClient<
        tonic::service::interceptor::InterceptedService<Channel, proto::auth::AttachToken>,
    >,
    credential: Credential,
    rank: u32,
) {
    loop {
        let beat = HeartbeatRequest {
            rank,
            phase: Phase::Training as i32,
            ..HeartbeatRequest::default()
        };
        let _ = client.heartbeat(with(&credential, beat)).await;
        tokio::time::sleep(Duration::from_secs(1)).await;
    }
}

/// The coordinator's CPU time and peak resident memory, as last read before it exited.
#[derive(Default)]
struct Usage {
    cpu_seconds: f64,
    peak_mib: f64,
}

impl Usage {
    /// Reads `/proc/PID` every 20 ms until the process is gone (or a zombie, which has no
    /// memory figures left).
    fn sample(pid: u32) -> std::thread::JoinHandle<Usage> {
        std::thread::spawn(move || {
            let mut last = Usage::default();
            while let Some(now) = Usage::read(pid) {
                last = now;
                std::thread::sleep(Duration::from_millis(20));
            }
            last
        })
    }

    fn read(pid: u32) -> Option<Usage> {
        let status = std::fs::read_to_string(format!("/proc/{pid}/status")).ok()?;
        let peak_kib: f64 = status
            .lines()
            .find_map(|l| l.strip_prefix("VmHWM:"))?
            .trim()
            .trim_end_matches("kB")
            .trim()
            .parse()
            .ok()?;
        let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).ok()?;
        // utime and stime, in clock ticks (100 a second), are fields 14 and 15: 12 and 13
        // after the parenthesised name.
        let after_name: Vec<f64> = stat
            .rsplit(')')
            .next()?
            .split_whitespace()
            .map(|f| f.parse().unwrap_or(0.0))
            .collect();
        Some(Usage {
            cpu_seconds: (after_name.get(11)? + after_name.get(12)?) / 100.0,
            peak_mib: peak_kib / 1024.0,
        })
    }

    fn print(&self) {
        println!(
            "coordinator: {:.2} s of CPU, peak resident {:.1} MiB",
            self.cpu_seconds, self.peak_mib
        );
    }
}
