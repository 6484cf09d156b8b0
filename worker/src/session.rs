//! The worker's side of the Coordinator service, every call under a deadline and, once
//! registered, carrying this rank's credential.

use std::future::Future;
use std::time::{Duration, Instant};

use anyhow::{Context, Result, anyhow};
use bytes::Bytes;
use proto::auth::{AttachToken, Token};
use proto::blob::{chunks, collect, describe};
use proto::coordinator_client::CoordinatorClient;
use proto::credential::Credential;
use proto::tls::TlsFiles;
use proto::*;
use tonic::Request;
use tonic::service::interceptor::InterceptedService;
use tonic::transport::Channel;

pub type Client = CoordinatorClient<InterceptedService<Channel, AttachToken>>;

/// How long to keep trying to reach a coordinator that is not up yet.
const CONNECT_PATIENCE: Duration = Duration::from_secs(60);

/// How long each kind of call may take before it fails, naming the coordinator.
#[derive(Clone, Copy, Debug)]
pub struct Deadlines {
    /// Calls the coordinator answers at once: heartbeat, step report, shutdown (--rpc-timeout).
    pub short: Duration,
    /// Calls that wait for the other workers or carry weights: register, ready, epoch end,
    /// blob uploads and downloads (--wait-timeout).
    pub wait: Duration,
}

/// Which deadline a call runs under, and the flag that sets it (for the error).
#[derive(Clone, Copy)]
enum Kind {
    Short,
    Wait,
}

/// A connection to the coordinator; cheap to clone (one HTTP/2 connection underneath).
#[derive(Clone)]
pub struct Session {
    client: Client,
    url: String,
    deadlines: Deadlines,
    /// What registration gave: every later call carries it.
    credential: Option<Credential>,
}

impl Session {
    pub async fn connect(
        url: &str,
        token: &Token,
        tls: Option<&TlsFiles>,
        deadlines: Deadlines,
    ) -> Result<Self> {
        let endpoint = proto::transport::endpoint(url, tls)?;
        let started = Instant::now();
        let patience = CONNECT_PATIENCE.as_secs();
        tracing::info!("connecting to the coordinator at {url}");
        let mut attempts = 0;
        let channel = loop {
            attempts += 1;
            match endpoint.connect().await {
                Ok(channel) => {
                    if attempts > 1 {
                        let waited = started.elapsed().as_secs_f64();
                        tracing::info!("reached the coordinator at {url} after {waited:.1} s");
                    }
                    break channel;
                }
                Err(e) if started.elapsed() < CONNECT_PATIENCE => {
                    // Said once, at once: a wrong address must not look like a silent hang.
                    if attempts == 1 {
                        tracing::warn!(
                            "the coordinator at {url} is not reachable yet ({}); retrying \
                             every 0.5 s for up to {patience} s",
                            format!("{:#}", anyhow!(e))
                        );
                    }
                    tokio::time::sleep(Duration::from_millis(500)).await;
                }
                Err(e) => {
                    return Err(anyhow!(e).context(format!(
                        "cannot reach the coordinator at {url} within {} s",
                        CONNECT_PATIENCE.as_secs()
                    )));
                }
            }
        };
        let client = CoordinatorClient::with_interceptor(channel, token.attach())
            .max_decoding_message_size(MAX_MESSAGE_BYTES)
            .max_encoding_message_size(MAX_MESSAGE_BYTES);
        Ok(Session {
            client,
            url: url.to_string(),
            deadlines,
            credential: None,
        })
    }

    /// Registers; from then on every call of this session (and of its clones made after)
    /// carries the credential the reply holds.
    pub async fn register(&mut self, request: RegisterRequest) -> Result<RegisterReply> {
        let (mut client, limit) = (self.client.clone(), self.limit(Kind::Wait));
        let request = self.request(request, limit);
        let call = async move { unary(client.register(request).await) };
        let reply = self
            .within("Register", Kind::Wait, limit, call)
            .await
            .map_err(|e| match e.downcast_ref::<ConnectionFailed>() {
                // The first call on a connection that opened: what listens there does not
                // speak as a coordinator does.
                Some(_) => e.context(format!(
                    "{} accepted the connection but did not answer as a monodist coordinator \
                     (gRPC over HTTP/2): is --coordinator the coordinator's --listen address?",
                    self.url
                )),
                None => e,
            })?;
        self.credential = Some(Credential::parse(&reply.credential)?);
        Ok(reply)
    }

    pub async fn ready(&mut self, request: ReadyRequest) -> Result<ReadyReply> {
        let (mut client, limit) = (self.client.clone(), self.limit(Kind::Wait));
        let request = self.request(request, limit);
        let call = async move { unary(client.ready(request).await) };
        self.within("Ready", Kind::Wait, limit, call).await
    }

    /// Uploads `data` (a `Vec<u8>`, or `Bytes` that the caller keeps using without a copy).
    pub async fn put_blob(&mut self, id: BlobId, data: impl Into<Bytes>) -> Result<()> {
        let (mut client, limit) = (self.client.clone(), self.limit(Kind::Wait));
        let stream = tokio_stream::iter(chunks(id, data.into()));
        let request = self.request(stream, limit);
        let call = async move { unary(client.put_blob(request).await) };
        self.within("PutBlob", Kind::Wait, limit, call)
            .await
            .with_context(|| format!("uploading {}", describe(&id)))?;
        Ok(())
    }

    pub async fn get_blob(&mut self, id: BlobId) -> Result<Vec<u8>> {
        let (mut client, limit) = (self.client.clone(), self.limit(Kind::Wait));
        // The deadline covers the whole download, not only the answer's start.
        let request = self.request(GetBlobRequest { id: Some(id) }, limit);
        let call = async move {
            let stream = unary(client.get_blob(request).await)?;
            Ok(collect(stream).await?)
        };
        let (got, data) = self
            .within("GetBlob", Kind::Wait, limit, call)
            .await
            .with_context(|| format!("downloading {}", describe(&id)))?;
        if got != id {
            return Err(anyhow!(
                "asked for {}, received {}",
                describe(&id),
                describe(&got)
            ));
        }
        Ok(data)
    }

    /// A heartbeat, waiting at most `limit` (the patience left) or --rpc-timeout.
    pub async fn heartbeat(
        &mut self,
        request: HeartbeatRequest,
        limit: Duration,
    ) -> Result<HeartbeatReply> {
        let mut client = self.client.clone();
        let limit = limit.min(self.limit(Kind::Short));
        let request = self.request(request, limit);
        let call = async move { unary(client.heartbeat(request).await) };
        self.within("Heartbeat", Kind::Short, limit, call).await
    }

    pub async fn report_step(&mut self, report: StepReport) -> Result<()> {
        let (mut client, limit) = (self.client.clone(), self.limit(Kind::Short));
        let request = self.request(report, limit);
        let call = async move { unary(client.report_step(request).await) };
        self.within("ReportStep", Kind::Short, limit, call).await?;
        Ok(())
    }

    pub async fn checkpoint(&mut self, request: CheckpointRequest) -> Result<CheckpointReply> {
        let (mut client, limit) = (self.client.clone(), self.limit(Kind::Wait));
        let request = self.request(request, limit);
        let call = async move { unary(client.checkpoint(request).await) };
        self.within("Checkpoint", Kind::Wait, limit, call).await
    }

    /// Reports a failed ring and waits for the re-formed one (`--max-restarts`).
    pub async fn recover(&mut self, request: RecoverRequest) -> Result<RecoverReply> {
        let (mut client, limit) = (self.client.clone(), self.limit(Kind::Wait));
        let request = self.request(request, limit);
        let call = async move { unary(client.recover(request).await) };
        self.within("Recover", Kind::Wait, limit, call).await
    }

    /// Says how this worker ended, waiting at most `limit` or --rpc-timeout.
    pub async fn shutdown(&mut self, rank: u32, error: String, limit: Duration) -> Result<()> {
        let mut client = self.client.clone();
        let limit = limit.min(self.limit(Kind::Short));
        let request = self.request(ShutdownRequest { rank, error }, limit);
        let call = async move { unary(client.shutdown(request).await) };
        self.within("Shutdown", Kind::Short, limit, call).await?;
        Ok(())
    }

    /// `message` with this rank's credential (once registered) and its deadline in the
    /// `grpc-timeout` header, so that the coordinator too gives up a call the worker gave
    /// up. The header says a second more than the worker's own deadline: tonic enforces it on
    /// both ends, and the error the worker should see is its own, which names the coordinator
    /// and the flag.
    fn request<T>(&self, message: T, limit: Duration) -> Request<T> {
        let mut request = Request::new(message);
        request.set_timeout(limit + Duration::from_secs(1));
        if let Some(credential) = &self.credential {
            credential.attach_to(request.metadata_mut());
        }
        request
    }

    fn limit(&self, kind: Kind) -> Duration {
        match kind {
            Kind::Short => self.deadlines.short,
            Kind::Wait => self.deadlines.wait,
        }
    }

    /// `call` unless `limit` passes first; either error names the coordinator and the call.
    async fn within<T>(
        &self,
        name: &str,
        kind: Kind,
        limit: Duration,
        call: impl Future<Output = Result<T>>,
    ) -> Result<T> {
        let url = &self.url;
        match tokio::time::timeout(limit, call).await {
            Ok(answer) => answer.with_context(|| format!("the coordinator at {url}: {name}")),
            Err(_) => {
                let flag = match kind {
                    Kind::Short => "--rpc-timeout",
                    Kind::Wait => "--wait-timeout",
                };
                Err(anyhow!(
                    "the coordinator at {url} did not answer {name} within {} \
                     (is it stopped or overloaded? {flag})",
                    seconds(limit)
                ))
            }
        }
    }
}

/// `limit` as a person reads it: whole seconds, or milliseconds below one.
pub fn seconds(limit: Duration) -> String {
    match limit.as_secs() {
        0 => format!("{} ms", limit.as_millis()),
        s => format!("{s} s"),
    }
}

/// The reply of a unary call, its status an error that reads well.
fn unary<T>(outcome: Result<tonic::Response<T>, tonic::Status>) -> Result<T> {
    outcome.map(tonic::Response::into_inner).map_err(status)
}

/// A status as an error that reads well: the coordinator's message first; a failure of the
/// connection itself (a status with a cause, which a server's answer never has) is a
/// [`ConnectionFailed`] naming what the connection said.
fn status(s: tonic::Status) -> anyhow::Error {
    let text = format!("{} ({:?})", s.message(), s.code());
    let Some(cause) = std::error::Error::source(&s) else {
        return anyhow!(text);
    };
    let causes: Vec<String> = anyhow::Chain::new(cause).map(|e| e.to_string()).collect();
    ConnectionFailed(format!("{text}: {}", causes.join(": "))).into()
}

/// A call that failed in the connection, before any answer.
#[derive(Debug, thiserror::Error)]
#[error("{0}")]
struct ConnectionFailed(String);

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    /// A coordinator stopped by SIGSTOP, as far as a client can tell: the kernel accepts
    /// its connections and nothing ever answers.
    pub fn silent_coordinator() -> String {
        let listener = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
        let url = format!("http://{}", listener.local_addr().unwrap());
        std::thread::spawn(move || {
            let held: Vec<_> = listener.incoming().collect();
            drop(held);
        });
        url
    }

    pub async fn session_with(url: &str, short: Duration, wait: Duration) -> Session {
        let deadlines = Deadlines { short, wait };
        Session::connect(url, &Token::generate(), None, deadlines)
            .await
            .unwrap()
    }

    #[tokio::test]
    async fn a_call_the_coordinator_never_answers_fails_at_its_deadline_naming_it() {
        let url = silent_coordinator();
        let ms = Duration::from_millis;
        let mut session = session_with(&url, ms(200), ms(400)).await;
        let started = Instant::now();
        let report = session.report_step(StepReport::default()).await;
        let waited = started.elapsed();
        assert_eq!(
            format!("{:#}", report.unwrap_err()),
            format!(
                "the coordinator at {url} did not answer ReportStep within 200 ms \
                 (is it stopped or overloaded? --rpc-timeout)"
            )
        );
        assert!(waited >= ms(200) && waited < ms(2000), "{waited:?}");
        let end = session.checkpoint(CheckpointRequest::default()).await;
        let end = format!("{:#}", end.unwrap_err());
        assert!(end.contains("Checkpoint within 400 ms"), "{end}");
        assert!(end.contains("--wait-timeout"), "{end}");
        // A download's deadline names what it was downloading.
        let blob = session.get_blob(BlobId::default()).await;
        let blob = format!("{:#}", blob.unwrap_err());
        assert!(blob.starts_with("downloading "), "{blob}");
        assert!(
            blob.contains("did not answer GetBlob within 400 ms"),
            "{blob}"
        );
        // The heartbeat waits the shorter of its own limit and --rpc-timeout.
        let beat = session.heartbeat(HeartbeatRequest::default(), ms(50)).await;
        let beat = format!("{:#}", beat.unwrap_err());
        assert!(beat.contains("Heartbeat within 50 ms"), "{beat}");
    }
}
