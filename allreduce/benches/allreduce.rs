//! Ring all-reduce bandwidth against raw loopback TCP, measured in the same run.
//!
//! ```text
//! cargo bench -p allreduce -- [--megabytes 108] [--workers 2,4] [--rounds 3] [--piece-kib 1024]
//!     [--dtype f32|bf16|f16]
//! ```
//!
//! `--dtype` is the ring's wire format; bandwidths count the f32 buffer's bytes whatever it is,
//! so a half-width wire's figure is what it gives a gradient of that size.
//!
//! The ring runs twice: every rank in this process with its own Peer server on 127.0.0.1, and
//! one process per rank (as deployed: this program started N times), so the ring pays the
//! whole gRPC path (encoding, HTTP/2, the token check, loopback TCP). Bus bandwidth is
//! `2 (N - 1) / N * bytes / time`, the bytes each rank moves per second.
//!
//! Two raw TCP baselines: one stream of `bytes` (what one link can do when it has the machine
//! to itself), and N streams in a ring each carrying the `2 (N - 1) / N * bytes` a rank sends
//! in an all-reduce, all at once (the same traffic as the all-reduce, with no protocol and no
//! arithmetic: its bus bandwidth is the ceiling for this machine). On a machine whose cores
//! all ranks share, the second is the fair comparison.

use std::time::{Duration, Instant};

use std::net::SocketAddr;

use allreduce::loopback::{local_ring, start_peer};
use allreduce::{Place, Ring, RingOptions, WireDtype};
use anyhow::{Context, Result};
use clap::Parser;
use proto::auth::Token;
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::{TcpListener, TcpStream};
use tokio::sync::Barrier;

#[derive(Parser)]
#[command(about = "Ring all-reduce bus bandwidth beside raw loopback TCP")]
struct Args {
    /// Buffer size in MB (10^6 bytes) of f32 values.
    #[arg(long, default_value_t = 108)]
    megabytes: usize,
    /// Ring sizes to measure.
    #[arg(long, value_delimiter = ',', default_value = "2,4")]
    workers: Vec<usize>,
    /// Timed repetitions per measurement (after one warm-up); the best is reported.
    #[arg(long, default_value_t = 3)]
    rounds: usize,
    /// Payload of one ring chunk, KiB.
    #[arg(long, default_value_t = 1024)]
    piece_kib: usize,
    /// The ring's wire format: f32, bf16 or f16.
    #[arg(long, default_value = "f32", value_parser = parse_dtype)]
    dtype: WireDtype,

    /// Passed by `cargo bench`; ignored.
    #[arg(long, hide = true)]
    bench: bool,
    /// Internal: run as rank `RANK` of a ring of processes (`RANK,WORLD,PORT,TOKEN`, the ranks
    /// listening on consecutive ports from PORT) and print each round's time.
    #[arg(long, hide = true)]
    child: Option<String>,
}

/// The wire formats by the name `--dtype` gives them.
const DTYPES: [(&str, WireDtype); 3] = [
    ("f32", WireDtype::F32),
    ("bf16", WireDtype::Bf16),
    ("f16", WireDtype::F16),
];

fn dtype_name(dtype: WireDtype) -> &'static str {
    DTYPES
        .iter()
        .find(|(_, d)| *d == dtype)
        .expect("every format is named")
        .0
}

fn parse_dtype(name: &str) -> Result<WireDtype, String> {
    let found = DTYPES.iter().find(|(n, _)| *n == name);
    found
        .map(|(_, d)| *d)
        .ok_or_else(|| format!("`{name}`: expected f32, bf16 or f16"))
}

/// The ring's options from the flags.
fn ring_options(args: &Args) -> RingOptions {
    RingOptions {
        piece_bytes: args.piece_kib * 1024,
        wire_dtype: args.dtype,
        ..RingOptions::default()
    }
}

fn main() -> Result<()> {
    let args = Args::parse();
    // As the worker does.
    allreduce::keep_freed_memory();
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()?;
    match args.child.clone() {
        None => runtime.block_on(run(args)),
        Some(spec) => runtime.block_on(child(&spec, args)),
    }
}

async fn run(args: Args) -> Result<()> {
    let bytes = args.megabytes * 1_000_000;
    let len = bytes / 4;
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
    println!(
        "buffer: {} MB of f32 ({len} values) sent as {:?}, {} timed rounds (best kept), chunks of {} KiB, {cores} cores",
        args.megabytes, args.dtype, args.rounds, args.piece_kib
    );
    let tcp = best(args.rounds, || raw_tcp_ring(1, bytes)).await?;
    let tcp_gbps = bytes as f64 / tcp.as_secs_f64() / 1e9;
    println!();
    println!(
        "| transport | ranks | time | bus bandwidth | vs one raw TCP stream | vs raw TCP, same traffic |"
    );
    println!("| --- | --- | --- | --- | --- | --- |");
    println!(
        "| raw loopback TCP, one stream | 1 | {:.1} ms | {tcp_gbps:.2} GB/s | 100% | |",
        tcp.as_secs_f64() * 1e3
    );
    for &world in &args.workers {
        let share = 2.0 * (world - 1) as f64 / world as f64;
        let per_rank = (share * bytes as f64) as usize;
        let raw = best(args.rounds, || raw_tcp_ring(world, per_rank)).await?;
        let raw_bus = per_rank as f64 / raw.as_secs_f64() / 1e9;
        println!(
            "| raw loopback TCP, {world} streams in a ring | {world} | {:.1} ms | {raw_bus:.2} GB/s | {:.0}% | 100% |",
            raw.as_secs_f64() * 1e3,
            100.0 * raw_bus / tcp_gbps
        );
        let in_process = ring(world, len, args.rounds, &ring_options(&args)).await?;
        let processes = ring_of_processes(world, &args)?;
        for (how, time) in [
            ("one process", in_process),
            ("a process per rank", processes),
        ] {
            let bus = share * bytes as f64 / time.as_secs_f64() / 1e9;
            println!(
                "| gRPC ring all-reduce, {how} | {world} | {:.1} ms | {bus:.2} GB/s | {:.0}% | {:.0}% |",
                time.as_secs_f64() * 1e3,
                100.0 * bus / tcp_gbps,
                100.0 * bus / raw_bus
            );
        }
    }
    Ok(())
}

/// Starts this program once per rank (`--child`) and returns the slowest rank's time of the
/// best round.
fn ring_of_processes(world: usize, args: &Args) -> Result<Duration> {
    // A fresh range per ring size: the last ring's ports may still be in TIME_WAIT.
    let port = 20_000 + (std::process::id() % 2_000) as u16 * 16 + world as u16;
    let token = Token::generate();
    let children: Vec<_> = (0..world)
        .map(|rank| {
            std::process::Command::new(std::env::current_exe()?)
                .arg("--child")
                .arg(format!("{rank},{world},{port},{}", token.secret()))
                .args(["--megabytes", &args.megabytes.to_string()])
                .args(["--rounds", &args.rounds.to_string()])
                .args(["--piece-kib", &args.piece_kib.to_string()])
                .args(["--dtype", dtype_name(args.dtype)])
                .stdout(std::process::Stdio::piped())
                .spawn()
                .context("starting a rank process")
        })
        .collect::<Result<_>>()?;
    let mut slowest = vec![Duration::ZERO; args.rounds + 1];
    for child in children {
        let output = child.wait_with_output()?;
        anyhow::ensure!(output.status.success(), "a rank process failed");
        for (s, line) in slowest
            .iter_mut()
            .zip(String::from_utf8(output.stdout)?.lines())
        {
            *s = (*s).max(Duration::from_nanos(line.trim().parse()?));
        }
    }
    Ok(slowest[1..]
        .iter()
        .copied()
        .min()
        .expect("at least one round"))
}

/// One rank of [`ring_of_processes`]: prints the time of each round (the first a warm-up) in
/// nanoseconds, one per line.
async fn child(spec: &str, args: Args) -> Result<()> {
    let fields: Vec<&str> = spec.split(',').collect();
    anyhow::ensure!(
        fields.len() == 4,
        "--child {spec}: expected RANK,WORLD,PORT,TOKEN"
    );
    let [rank, world, port] = [0, 1, 2].map(|i| fields[i].parse::<usize>());
    let (rank, world, port) = (rank?, world?, port?);
    let token = Token::new(fields[3], "--child")?;
    let address = |rank: usize| SocketAddr::from(([127, 0, 0, 1], (port + rank % world) as u16));
    let (_, mut inbox) = start_peer(address(rank), &token)?;
    // The next rank's process may not be listening yet.
    let deadline = Instant::now() + Duration::from_secs(30);
    while TcpStream::connect(address(rank + 1)).await.is_err() {
        anyhow::ensure!(
            Instant::now() < deadline,
            "rank {} never listened",
            (rank + 1) % world
        );
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    let options = ring_options(&args);
    let place = Place {
        rank,
        world,
        run: "bench".to_string(),
        next_address: address(rank + 1).to_string(),
        prev_address: address(rank + world - 1).to_string(),
    };
    let mut ring = Ring::connect(&place, &mut inbox, &token, None, &options).await?;
    let len = args.megabytes * 1_000_000 / 4;
    let mut data: Vec<f32> = (0..len).map(|i| (i % 1000) as f32).collect();
    for _ in 0..=args.rounds {
        // A one-value all-reduce lines the ranks up, as the barrier does in one process.
        ring.all_reduce_mean(&mut [0.0]).await?;
        let start = Instant::now();
        ring.all_reduce_mean(&mut data).await?;
        println!("{}", start.elapsed().as_nanos());
    }
    ring.close().await;
    Ok(())
}

async fn best<F, Fut>(rounds: usize, mut measure: F) -> Result<Duration>
where
    F: FnMut() -> Fut,
    Fut: Future<Output = Result<Duration>>,
{
    measure().await?;
    let mut best = Duration::MAX;
    for _ in 0..rounds {
        best = best.min(measure().await?);
    }
    Ok(best)
}

/// `world` streams over 127.0.0.1, stream i from writer i to reader i + 1 (one stream for a
/// world of 1), each carrying `bytes`, all at once; the time until every reader has all.
async fn raw_tcp_ring(world: usize, bytes: usize) -> Result<Duration> {
    let mut listeners = Vec::with_capacity(world);
    for _ in 0..world {
        listeners.push(TcpListener::bind("127.0.0.1:0").await?);
    }
    let addresses: Vec<_> = listeners
        .iter()
        .map(|l| l.local_addr())
        .collect::<Result<_, _>>()?;
    let start = Instant::now();
    let readers: Vec<_> = listeners
        .into_iter()
        .map(|listener| {
            tokio::spawn(async move {
                let (mut socket, _) = listener.accept().await?;
                let mut buffer = vec![0u8; 1 << 20];
                let mut received = 0;
                while received < bytes {
                    let n = socket.read(&mut buffer).await?;
                    anyhow::ensure!(n > 0, "the writer closed early");
                    received += n;
                }
                anyhow::Ok(())
            })
        })
        .collect();
    let writers: Vec<_> = (0..world)
        .map(|i| {
            let to = addresses[(i + 1) % world];
            tokio::spawn(async move {
                let mut socket = TcpStream::connect(to).await?;
                socket.set_nodelay(true)?;
                let payload = vec![7u8; 1 << 20];
                let mut sent = 0;
                while sent < bytes {
                    let n = (bytes - sent).min(payload.len());
                    socket.write_all(&payload[..n]).await?;
                    sent += n;
                }
                anyhow::Ok(())
            })
        })
        .collect();
    for task in readers.into_iter().chain(writers) {
        task.await.context("raw TCP task")??;
    }
    Ok(start.elapsed())
}

/// The slowest rank's time for one all-reduce of `len` values, best of `rounds`.
async fn ring(world: usize, len: usize, rounds: usize, options: &RingOptions) -> Result<Duration> {
    let rings = local_ring(world, options).await?;
    let barrier = std::sync::Arc::new(Barrier::new(world));
    let tasks: Vec<_> = rings
        .into_iter()
        .map(|mut ring| {
            let barrier = barrier.clone();
            tokio::spawn(async move {
                let mut data: Vec<f32> = (0..len).map(|i| (i % 1000) as f32).collect();
                let mut times = Vec::with_capacity(rounds + 1);
                for _ in 0..=rounds {
                    barrier.wait().await;
                    let start = Instant::now();
                    ring.all_reduce_mean(&mut data).await?;
                    times.push(start.elapsed());
                }
                anyhow::Ok(times)
            })
        })
        .collect();
    let mut slowest = vec![Duration::ZERO; rounds + 1];
    for task in tasks {
        for (s, t) in slowest.iter_mut().zip(task.await??) {
            *s = (*s).max(t);
        }
    }
    Ok(slowest[1..]
        .iter()
        .copied()
        .min()
        .expect("at least one round"))
}
