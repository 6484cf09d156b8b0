//! The service on a loopback port, called as a worker would and as a worker must not: calls
//! for a rank without its credential, uploads from the wrong rank or of the wrong size, and
//! seeded random out-of-range fields. Each is refused with a status naming the problem, and
//! the run goes on.

use std::future::Future;
use std::sync::Arc;
use std::time::Duration;

use config::TrainConfig;
use proto::auth::{AttachToken, Token};
use proto::coordinator_client::CoordinatorClient;
use proto::coordinator_server::CoordinatorServer;
use proto::credential::Credential;
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use tokio_stream::StreamExt;
use tonic::service::interceptor::InterceptedService;
use tonic::transport::Channel;
use tonic::transport::server::TcpIncoming;

use super::*;
use crate::run::Start;
use crate::state::BLOB_SLACK_BYTES;

type Client = CoordinatorClient<InterceptedService<Channel, AttachToken>>;

/// What the workers of these tests report at Ready.
const PARAMETERS: u64 = 1000;
const STATISTICS: u64 = 40;

/// A coordinator of a fresh run of two workers and two epochs, serving on loopback, both
/// workers registered and ready.
struct Loopback {
    run: Arc<Run>,
    client: Client,
    credentials: [Credential; 2],
    _out: tempfile::TempDir,
}

impl Loopback {
    async fn start() -> Loopback {
        let mut config = TrainConfig::baseline("d".into(), "s".into());
        (config.workers, config.epochs, config.batch_size) = (2, 2, 1);
        let out = tempfile::tempdir().unwrap();
        let (events, _) = tokio::sync::mpsc::unbounded_channel();
        let run = Arc::new(Run::new(
            config,
            Start::fresh(),
            out.path().into(),
            events,
            None,
        ));
        let token = Token::generate();
        let incoming = TcpIncoming::bind("127.0.0.1:0".parse().unwrap()).unwrap();
        let address = incoming.local_addr().unwrap().to_string();
        let service = InterceptedService::new(
            CoordinatorServer::new(CoordinatorService::new(Arc::clone(&run))),
            token.check(),
        );
        let router = proto::transport::server(None).unwrap().add_service(service);
        tokio::spawn(router.serve_with_incoming(incoming));
        let channel = proto::transport::endpoint(&address, None)
            .unwrap()
            .connect()
            .await
            .unwrap();
        let client = CoordinatorClient::with_interceptor(channel, token.attach());
        let credentials = register_and_ready(&client).await;
        Loopback {
            run,
            client,
            credentials,
            _out: out,
        }
    }

    fn client(&self) -> Client {
        self.client.clone()
    }

    /// `rank`'s credential.
    fn of(&self, rank: usize) -> Option<&Credential> {
        Some(&self.credentials[rank])
    }

    /// The run has not stopped, as rank 1's heartbeat hears it.
    async fn goes_on(&self) {
        let request = HeartbeatRequest {
            rank: 1,
            ..HeartbeatRequest::default()
        };
        let reply = self.client().heartbeat(carrying(self.of(1), request)).await;
        let reply = reply.unwrap().into_inner();
        assert!(!reply.stop, "the run stopped: {}", reply.reason);
        assert_eq!(
            self.run.read(|state| state.stopped().map(str::to_string)),
            None
        );
    }
}

/// Two workers register and say they are ready; their credentials, by rank.
async fn register_and_ready(client: &Client) -> [Credential; 2] {
    let register = |host: &str| {
        let mut client = client.clone();
        let request = RegisterRequest {
            protocol_version: PROTOCOL_VERSION,
            peer_address: format!("{host}:1"),
            hostname: host.to_string(),
            ..RegisterRequest::default()
        };
        async move { client.register(request).await.unwrap().into_inner() }
    };
    let (a, b) = tokio::join!(register("a"), register("b"));
    let mut replies = [a, b];
    replies.sort_by_key(|r| r.rank);
    let credentials = replies.map(|r| Credential::parse(&r.credential).unwrap());
    let ready = |rank: u32| {
        let mut client = client.clone();
        let request = ReadyRequest {
            rank,
            num_samples: 100,
            num_parameters: PARAMETERS,
            num_bn_stats: STATISTICS,
        };
        let request = carrying(Some(&credentials[rank as usize]), request);
        async move { client.ready(request).await.unwrap() }
    };
    tokio::join!(ready(0), ready(1));
    credentials
}

/// `message` with `credential` in its metadata, if given.
fn carrying<T>(credential: Option<&Credential>, message: T) -> Request<T> {
    let mut request = Request::new(message);
    if let Some(credential) = credential {
        credential.attach_to(request.metadata_mut());
    }
    request
}

/// The status a call is refused with; it must be answered within seconds.
async fn refusal<T: std::fmt::Debug>(call: impl Future<Output = Result<T, Status>>) -> Status {
    let answer = tokio::time::timeout(Duration::from_secs(10), call).await;
    answer.expect("answered in time").unwrap_err()
}

fn upload(kind: BlobKind, epoch: u32, data: &'static [u8]) -> Vec<BlobChunk> {
    chunks(
        BlobId {
            kind: kind as i32,
            epoch,
            step: 0,
        },
        Bytes::from_static(data),
    )
    .collect()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_call_without_its_ranks_credential_is_refused_and_the_run_goes_on() {
    let run = Loopback::start().await;
    let mut client = run.client();
    let beat = || HeartbeatRequest {
        rank: 1,
        ..HeartbeatRequest::default()
    };
    let wrong = refusal(client.heartbeat(carrying(run.of(0), beat()))).await;
    assert_eq!(wrong.code(), Code::PermissionDenied);
    assert_eq!(wrong.message(), "wrong credential for rank 1");
    let stranger = Credential::generate();
    let missing = refusal(client.report_step(carrying(None, StepReport::default()))).await;
    assert_eq!(missing.code(), Code::Unauthenticated);
    assert!(
        missing.message().starts_with("no credential for rank 0"),
        "{missing}"
    );
    // Every call that speaks for a rank, or fetches the run's weights, is gated the same.
    let shutdown = ShutdownRequest {
        rank: 0,
        error: "a stranger stops the run".into(),
    };
    let end = CheckpointRequest::default();
    let get = GetBlobRequest::default();
    let refused = [
        refusal(client.shutdown(carrying(run.of(1), shutdown))).await,
        refusal(client.checkpoint(carrying(Some(&stranger), end))).await,
        refusal(client.ready(carrying(run.of(1), ReadyRequest::default()))).await,
        refusal(client.get_blob(carrying(Some(&stranger), get))).await,
        refusal(client.put_blob(carrying(None, tokio_stream::iter(Vec::new())))).await,
    ];
    for status in refused {
        assert!(
            matches!(
                status.code(),
                Code::PermissionDenied | Code::Unauthenticated
            ),
            "{status}"
        );
    }
    run.goes_on().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn only_rank_0_uploads_and_no_more_than_the_model_needs() {
    let run = Loopback::start().await;
    let mut client = run.client();
    let weights = || upload(BlobKind::InitialWeights, 0, b"weights");
    let stream = |chunks: Vec<BlobChunk>| tokio_stream::iter(chunks);
    let from_1 = refusal(client.put_blob(carrying(run.of(1), stream(weights())))).await;
    assert_eq!(from_1.code(), Code::PermissionDenied);
    assert_eq!(
        from_1.message(),
        "rank 1 may not upload initial_weights (epoch 0): only rank 0 uploads"
    );
    // One byte more than the model's weights take is refused at the first chunk, while the
    // uploader still holds the stream open: nothing is buffered first.
    let cap = 4 * (PARAMETERS + STATISTICS) + BLOB_SLACK_BYTES;
    let mut first = weights().remove(0);
    first.total_len = cap + 1;
    let open_ended = stream(vec![first]).chain(tokio_stream::pending());
    let large = refusal(client.put_blob(carrying(run.of(0), open_ended))).await;
    assert_eq!(large.code(), Code::ResourceExhausted);
    assert!(
        large.message().contains(&format!("needs at most {cap}")),
        "{large}"
    );
    // Chunks out of order are refused; the upload in order is taken, once.
    let mut swapped = chunks(
        BlobId {
            kind: BlobKind::InitialWeights as i32,
            epoch: 0,
            step: 0,
        },
        Bytes::from(vec![1u8; 2 * proto::BLOB_CHUNK_BYTES]),
    )
    .collect::<Vec<_>>();
    swapped.swap(0, 1);
    let disordered = refusal(client.put_blob(carrying(run.of(0), stream(swapped)))).await;
    assert_eq!(disordered.code(), Code::InvalidArgument);
    client
        .put_blob(carrying(run.of(0), stream(weights())))
        .await
        .unwrap();
    let twice = refusal(client.put_blob(carrying(run.of(0), stream(weights())))).await;
    assert!(
        twice.message().ends_with("it is uploaded already"),
        "{twice}"
    );
    let later = upload(BlobKind::CheckpointWeights, 1, b"w");
    let early = refusal(client.put_blob(carrying(run.of(0), stream(later)))).await;
    assert!(
        early.message().ends_with("the run is in epoch 1"),
        "{early}"
    );
    run.goes_on().await;
}

/// Well-formed calls from registered ranks with seeded random fields out of range: ranks
/// beyond the run, epochs other than the one in progress, malformed digests, unknown blob
/// kinds, blobs never served, announced lengths beyond any model. Every one is refused at
/// once, and none stops the run.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn random_out_of_range_fields_are_refused_and_the_run_goes_on() {
    let run = Loopback::start().await;
    let mut client = run.client();
    let mut rng = StdRng::seed_from_u64(32);
    for _ in 0..200 {
        let rank = rng.random_range(0..2);
        let credential = run.of(rank);
        let status = match rng.random_range(0..5) {
            0 => {
                let rank = rng.random_range(2..=u32::MAX);
                let request = HeartbeatRequest {
                    rank,
                    epoch: rng.random(),
                    step: rng.random(),
                    phase: rng.random(),
                };
                refusal(client.heartbeat(carrying(credential, request))).await
            }
            1 => {
                let request = CheckpointRequest {
                    rank: rank as u32,
                    epoch: rng.random_range(1..=u32::MAX),
                    weights_hash: rng.random(),
                    weights_sha256: format!("{:064x}", rng.random::<u128>()),
                    ..Default::default()
                };
                refusal(client.checkpoint(carrying(credential, request))).await
            }
            2 => {
                let digest: String = (0..rng.random_range(0..100))
                    .map(|_| rng.random_range(b' '..=b'~') as char)
                    .filter(|c| !c.is_ascii_hexdigit())
                    .collect();
                let request = CheckpointRequest {
                    rank: rank as u32,
                    epoch: 0,
                    weights_hash: rng.random(),
                    weights_sha256: digest,
                    ..Default::default()
                };
                refusal(client.checkpoint(carrying(credential, request))).await
            }
            3 => {
                let (kind, epoch) = match rng.random_range(0..3) {
                    0 => (rng.random_range(9..=i32::MAX), rng.random()),
                    1 => (BlobKind::CheckpointOptimizer as i32, rng.random()),
                    _ => (
                        BlobKind::CheckpointWeights as i32,
                        rng.random_range(2..=u32::MAX),
                    ),
                };
                let request = GetBlobRequest {
                    id: Some(BlobId {
                        kind,
                        epoch,
                        step: rng.random(),
                    }),
                };
                refusal(client.get_blob(carrying(credential, request))).await
            }
            _ => {
                let mut chunk = upload(BlobKind::CheckpointWeights, 0, b"w").remove(0);
                chunk.total_len = rng.random_range(proto::blob::MAX_BLOB_BYTES..=u64::MAX);
                let stream = tokio_stream::iter(vec![chunk]);
                refusal(client.put_blob(carrying(run.of(0), stream))).await
            }
        };
        assert_ne!(status.code(), Code::Ok);
        assert!(!status.message().is_empty(), "{status:?}");
    }
    run.goes_on().await;
}
