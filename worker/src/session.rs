//! The worker's side of the Coordinator service.

use std::time::{Duration, Instant};

use anyhow::{Context, Result, anyhow};
use bytes::Bytes;
use proto::auth::{AttachToken, Token};
use proto::blob::{chunks, collect, describe};
use proto::coordinator_client::CoordinatorClient;
use proto::tls::TlsFiles;
use proto::*;
use tonic::service::interceptor::InterceptedService;
use tonic::transport::Channel;

pub type Client = CoordinatorClient<InterceptedService<Channel, AttachToken>>;

/// How long to keep trying to reach a coordinator that is not up yet.
const CONNECT_PATIENCE: Duration = Duration::from_secs(60);

/// A connection to the coordinator; cheap to clone (one HTTP/2 connection underneath).
#[derive(Clone)]
pub struct Session {
    client: Client,
}

impl Session {
    pub async fn connect(url: &str, token: &Token, tls: Option<&TlsFiles>) -> Result<Self> {
        let endpoint = proto::transport::endpoint(url, tls)?;
        let started = Instant::now();
        let channel = loop {
            match endpoint.connect().await {
                Ok(channel) => break channel,
                Err(e) if started.elapsed() < CONNECT_PATIENCE => {
                    tracing::debug!("coordinator {url} not reachable yet: {e}");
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
        Ok(Session { client })
    }

    pub async fn register(&mut self, request: RegisterRequest) -> Result<RegisterReply> {
        let reply = self.client.register(request).await.map_err(status)?;
        Ok(reply.into_inner())
    }

    pub async fn ready(&mut self, request: ReadyRequest) -> Result<ReadyReply> {
        Ok(self
            .client
            .ready(request)
            .await
            .map_err(status)?
            .into_inner())
    }

    pub async fn put_blob(&mut self, id: BlobId, data: Vec<u8>) -> Result<()> {
        let stream = tokio_stream::iter(chunks(id, Bytes::from(data)));
        self.client
            .put_blob(stream)
            .await
            .map_err(status)
            .with_context(|| format!("uploading {}", describe(&id)))?;
        Ok(())
    }

    pub async fn get_blob(&mut self, id: BlobId) -> Result<Vec<u8>> {
        let what = || format!("downloading {}", describe(&id));
        let stream = self
            .client
            .get_blob(GetBlobRequest { id: Some(id) })
            .await
            .map_err(status)
            .with_context(what)?
            .into_inner();
        let (got, data) = collect(stream).await.with_context(what)?;
        if got != id {
            return Err(anyhow!(
                "asked for {}, received {}",
                describe(&id),
                describe(&got)
            ));
        }
        Ok(data)
    }

    pub async fn heartbeat(&mut self, request: HeartbeatRequest) -> Result<HeartbeatReply> {
        Ok(self
            .client
            .heartbeat(request)
            .await
            .map_err(status)?
            .into_inner())
    }

    pub async fn report_step(&mut self, report: StepReport) -> Result<()> {
        self.client.report_step(report).await.map_err(status)?;
        Ok(())
    }

    pub async fn epoch_end(&mut self, request: EpochEndRequest) -> Result<EpochEndReply> {
        Ok(self
            .client
            .epoch_end(request)
            .await
            .map_err(status)?
            .into_inner())
    }

    pub async fn shutdown(&mut self, rank: u32, error: String) -> Result<()> {
        self.client
            .shutdown(ShutdownRequest { rank, error })
            .await
            .map_err(status)?;
        Ok(())
    }
}

/// A status as an error that reads well: the coordinator's message first.
fn status(s: tonic::Status) -> anyhow::Error {
    anyhow!("{} ({:?})", s.message(), s.code())
}
