//! Hostile bytes at a run's two kinds of port, seeded and bounded: the coordinator's gRPC
//! port and a worker's ring (Peer) port get random bytes, malformed HTTP/2 frames and
//! well-formed gRPC calls with garbage bodies and out-of-range fields. Every probe is answered
//! or its connection closed within seconds, no process panics, and the run then trains to its
//! end with the same processes.

use std::net::{SocketAddr, TcpListener};
use std::time::{Duration, Instant};

use bytes::{BufMut, Bytes, BytesMut};
use integration::remote::{Running, TOKEN, start_coordinator, start_worker, worker_logs};
use integration::*;
use prost::Message;
use proto::{BlobChunk, BlobId, CheckpointRequest, GetBlobRequest, HeartbeatRequest};
use proto::{RegisterRequest, StepReport};
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::TcpStream;

/// How long one probe may take before it counts as a hang.
const PROBE_LIMIT: Duration = Duration::from_secs(5);
/// Probes of random bytes and of malformed HTTP/2 frames at each port.
const RAW_PROBES: usize = 40;
/// How long the run may take once both workers are up: minutes on two shared cores.
const RUN_BOUND: Duration = Duration::from_secs(900);

const COORDINATOR_METHODS: [&str; 8] = [
    "Register",
    "Ready",
    "PutBlob",
    "GetBlob",
    "Heartbeat",
    "ReportStep",
    "Checkpoint",
    "Shutdown",
];

#[test]
fn garbage_at_the_coordinator_and_ring_ports_is_refused_and_the_run_completes() {
    let _one_at_a_time = serial();
    let out = scratch();
    let (coordinator, lines, address) = start_coordinator(out.path(), &["--epochs", "1"]);
    let mut coordinator = Running(coordinator);
    // Rank 0 waits in Register for rank 1 meanwhile, its Peer service up.
    let ring_port = free_port();
    let mut first = Running(start_worker(out.path(), "0", &address, ring_port));
    let ring = SocketAddr::from(([127, 0, 0, 1], ring_port));
    wait_until_listening(ring);

    let runtime = tokio::runtime::Runtime::new().unwrap();
    let mut rng = StdRng::seed_from_u64(32);
    let mut hung = Vec::new();
    for (target, calls) in [(address, coordinator_calls(&mut rng)), (ring, ring_calls())] {
        hung.extend(runtime.block_on(probe(target, &mut rng, calls)));
    }
    assert!(hung.is_empty(), "probes without an answer: {hung:#?}");

    // The same coordinator and rank 0, and a rank 1 started now, train the run to its end.
    let mut second = Running(start_worker(out.path(), "1", &address, 0));
    let status = coordinator.wait(RUN_BOUND);
    let log = lines.try_iter().collect::<Vec<_>>().join("\n");
    assert!(status.success(), "the coordinator failed:\n{log}");
    for worker in [&mut first, &mut second] {
        assert!(worker.wait(Duration::from_secs(60)).success());
    }
    assert!(
        checkpoint(out.path(), 0)
            .join("weights.safetensors")
            .is_file()
    );
    for text in [log]
        .into_iter()
        .chain(worker_logs(out.path(), &["0", "1"]))
    {
        assert!(!text.contains("panicked"), "{text}");
    }
}

/// One call of a probe: the method's path, its metadata and its message bodies.
struct Call {
    path: String,
    metadata: Vec<(&'static str, String)>,
    messages: Vec<Vec<u8>>,
}

/// Calls at the coordinator with the token but no credential, each with out-of-range
/// fields, garbage bodies, or a message longer than the limit.
fn coordinator_calls(rng: &mut StdRng) -> Vec<Call> {
    let path = |method: &str| format!("/monodist.v1.Coordinator/{method}");
    let token = || vec![("authorization", format!("Bearer {TOKEN}"))];
    let mut calls = Vec::new();
    for _ in 0..60 {
        let method = COORDINATOR_METHODS[rng.random_range(0..COORDINATOR_METHODS.len())];
        let messages = match rng.random_range(0..3) {
            0 => vec![garbage(rng, 2000)],
            1 => out_of_range(method, rng),
            _ => (0..rng.random_range(1..4))
                .map(|_| garbage(rng, 200))
                .collect(),
        };
        calls.push(Call {
            path: path(method),
            metadata: token(),
            messages: messages
                .into_iter()
                .map(|m| register_refused(method, m))
                .collect(),
        });
    }
    // No token, a wrong one, and no such method.
    for (metadata, method) in [
        (vec![], "Heartbeat"),
        (
            vec![("authorization", "Bearer wrong".to_string())],
            "Checkpoint",
        ),
        (token(), "NoSuchMethod"),
    ] {
        let messages = vec![HeartbeatRequest::default().encode_to_vec()];
        calls.push(Call {
            path: path(method),
            metadata,
            messages,
        });
    }
    calls
}

/// A Register call never registers: whatever the garbage decodes to, a protocol version no
/// coordinator speaks comes last, and the last value of a field is the one decoded.
fn register_refused(method: &str, mut message: Vec<u8>) -> Vec<u8> {
    if method == "Register" {
        RegisterRequest {
            protocol_version: u32::MAX,
            ..RegisterRequest::default()
        }
        .encode(&mut message)
        .unwrap();
    }
    message
}

/// Well-formed messages of `method` with fields no worker sends: ranks and epochs far out,
/// unknown blob kinds, huge announced lengths, chunks out of order, a megabyte address.
fn out_of_range(method: &str, rng: &mut StdRng) -> Vec<Vec<u8>> {
    let blob = |rng: &mut StdRng| BlobId {
        kind: rng.random(),
        epoch: rng.random(),
        step: rng.random(),
    };
    match method {
        "Register" => vec![
            RegisterRequest {
                protocol_version: rng.random(),
                peer_address: "x".repeat(1 << 20),
                ..RegisterRequest::default()
            }
            .encode_to_vec(),
        ],
        "PutBlob" => (0..3)
            .map(|i| {
                BlobChunk {
                    id: Some(blob(rng)),
                    total_len: rng.random(),
                    offset: 3 - i,
                    data: Bytes::from(vec![7; 100]),
                }
                .encode_to_vec()
            })
            .collect(),
        "GetBlob" => vec![
            GetBlobRequest {
                id: Some(blob(rng)),
            }
            .encode_to_vec(),
        ],
        "Checkpoint" => vec![
            CheckpointRequest {
                rank: rng.random(),
                epoch: u32::MAX,
                weights_hash: rng.random(),
                weights_sha256: "z".repeat(rng.random_range(0..1000)),
                ..Default::default()
            }
            .encode_to_vec(),
        ],
        "ReportStep" => vec![
            StepReport {
                rank: rng.random(),
                epoch: rng.random(),
                step: u64::MAX,
                losses: [("x".repeat(10_000), f64::NAN)].into(),
                step_seconds: -1.0,
                ..StepReport::default()
            }
            .encode_to_vec(),
        ],
        _ => vec![
            HeartbeatRequest {
                rank: rng.random(),
                phase: rng.random(),
                epoch: rng.random(),
                step: rng.random(),
            }
            .encode_to_vec(),
        ],
    }
}

/// Calls at a worker's ring port before its ring is connected: without the token, with a
/// wrong one, naming no rank or run, on methods it does not have. (A stream that names a
/// rank and run waits for the ring's inbox to rule on it; the allreduce crate's tests send
/// garbage through one.)
fn ring_calls() -> Vec<Call> {
    let token = ("authorization", format!("Bearer {TOKEN}"));
    let ring = "/monodist.v1.Peer/Ring".to_string();
    let garbage = vec![vec![0xff; 64], vec![]];
    [
        (ring.clone(), vec![]),
        (ring.clone(), vec![("authorization", "Bearer wrong".into())]),
        (ring.clone(), vec![token.clone()]),
        (
            ring,
            vec![token.clone(), ("x-monodist-rank", "not a rank".into())],
        ),
        ("/monodist.v1.Peer/Other".to_string(), vec![token.clone()]),
        (
            "/monodist.v1.Coordinator/Heartbeat".to_string(),
            vec![token],
        ),
    ]
    .into_iter()
    .map(|(path, metadata)| Call {
        path,
        metadata,
        messages: garbage.clone(),
    })
    .collect()
}

/// Sends every call to `target` over HTTP/2, then [`RAW_PROBES`] of random bytes and of
/// malformed HTTP/2 frames; returns a description of each probe not answered in time.
async fn probe(target: SocketAddr, rng: &mut StdRng, calls: Vec<Call>) -> Vec<String> {
    let mut hung = Vec::new();
    let mut refusals = std::collections::BTreeMap::<String, usize>::new();
    for call in calls {
        let path = call.path.clone();
        match tokio::time::timeout(PROBE_LIMIT, grpc_call(target, call)).await {
            Ok(Ok(Some(status))) if status != "0" => *refusals.entry(status).or_default() += 1,
            Ok(outcome) => hung.push(format!("{target}{path}: {outcome:?}, not a refusal")),
            Err(_) => hung.push(format!("{target}{path}: no answer")),
        }
    }
    for i in 0..RAW_PROBES {
        let bytes = if i % 2 == 0 {
            garbage(rng, 4096)
        } else {
            malformed_http2(rng)
        };
        let closed = tokio::time::timeout(PROBE_LIMIT, send_and_close(target, &bytes)).await;
        if closed.is_err() {
            hung.push(format!(
                "{target}: {} bytes, connection not closed",
                bytes.len()
            ));
        }
    }
    eprintln!("{target}: calls refused, by grpc-status: {refusals:?}");
    hung
}

/// The call's `grpc-status`, from the answer's headers or trailers.
async fn grpc_call(target: SocketAddr, call: Call) -> Result<Option<String>, h2::Error> {
    let tcp = TcpStream::connect(target).await.expect("the port is open");
    let (client, connection) = h2::client::handshake(tcp).await?;
    tokio::spawn(connection);
    let mut request = http::Request::post(format!("http://{target}{}", call.path))
        .header("content-type", "application/grpc")
        .header("te", "trailers");
    for (name, value) in call.metadata {
        request = request.header(name, value);
    }
    let mut client = client.ready().await?;
    let (response, mut body) = client.send_request(request.body(()).unwrap(), false)?;
    let framed: Vec<u8> = call.messages.iter().flat_map(|m| prefixed(m)).collect();
    // A server that refuses on the headers alone may end the stream before the body is
    // sent (h2 then calls the stream inactive): its answer is what counts.
    let _ = body.send_data(Bytes::from(framed), true);
    let response = response.await?;
    let status = |headers: &http::HeaderMap| {
        let value = headers.get("grpc-status")?;
        Some(value.to_str().unwrap_or("?").to_string())
    };
    if let Some(status) = status(response.headers()) {
        return Ok(Some(status));
    }
    let mut answer = response.into_body();
    while let Some(data) = answer.data().await {
        let _ = answer.flow_control().release_capacity(data?.len());
    }
    Ok(answer.trailers().await?.as_ref().and_then(status))
}

/// gRPC's framing of one message: no compression, its big-endian length, its bytes.
fn prefixed(message: &[u8]) -> Vec<u8> {
    let mut frame = BytesMut::new();
    frame.put_u8(0);
    frame.put_u32(message.len() as u32);
    frame.put_slice(message);
    frame.to_vec()
}

/// Writes `bytes`, ends the sending side, and reads until the peer closes too.
async fn send_and_close(target: SocketAddr, bytes: &[u8]) {
    let mut tcp = TcpStream::connect(target).await.expect("the port is open");
    // The server may close before reading everything: a failed write is an answer too.
    if tcp.write_all(bytes).await.is_ok() {
        let _ = tcp.shutdown().await;
    }
    let mut sink = vec![0; 1 << 16];
    while matches!(tcp.read(&mut sink).await, Ok(1..)) {}
}

fn garbage(rng: &mut StdRng, max: usize) -> Vec<u8> {
    (0..rng.random_range(0..max))
        .map(|_| rng.random())
        .collect()
}

/// HTTP/2's preface and SETTINGS, then frames of random type, flags, stream and length
/// (huge lengths and payloads shorter than announced among them).
fn malformed_http2(rng: &mut StdRng) -> Vec<u8> {
    let mut bytes = b"PRI * HTTP/2.0\r\n\r\nSM\r\n\r\n".to_vec();
    bytes.extend([0, 0, 0, 4, 0, 0, 0, 0, 0]);
    for _ in 0..rng.random_range(1..8) {
        let payload = garbage(rng, 300);
        let len = match rng.random_range(0..3) {
            0 => payload.len() as u32,
            1 => 0xff_ffff,
            _ => rng.random_range(0..0x1_0000),
        };
        bytes.extend(&len.to_be_bytes()[1..]);
        bytes.push(rng.random_range(0..12));
        bytes.push(rng.random());
        bytes.extend(rng.random::<u32>().to_be_bytes());
        bytes.extend(payload);
    }
    bytes
}

/// A loopback port nothing listens on now.
fn free_port() -> u16 {
    let listener = TcpListener::bind("127.0.0.1:0").unwrap();
    listener.local_addr().unwrap().port()
}

fn wait_until_listening(address: SocketAddr) {
    let started = Instant::now();
    while std::net::TcpStream::connect(address).is_err() {
        assert!(
            started.elapsed() < Duration::from_secs(120),
            "nothing listens on {address}"
        );
        std::thread::sleep(Duration::from_millis(100));
    }
}
