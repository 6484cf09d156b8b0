//! The Coordinator service: each handler records what its worker says and waits, through
//! [`Run::wait`], for what it needs from the others.

use std::pin::Pin;
use std::sync::Arc;
use std::time::Instant;

use bytes::Bytes;
use proto::blob::{chunks, collect, describe};
use proto::coordinator_server::Coordinator;
use proto::*;
use tokio_stream::Stream;
use tonic::{Request, Response, Status, Streaming};

use crate::checkpoint::{self, Position};
use crate::metrics::Event;
use crate::state::{EpochTally, Registration, Run};

pub struct CoordinatorService {
    run: Arc<Run>,
}

impl CoordinatorService {
    pub fn new(run: Arc<Run>) -> Self {
        CoordinatorService { run }
    }

    fn check_rank(&self, rank: u32) -> Result<usize, Status> {
        let rank = rank as usize;
        if rank >= self.run.registered() {
            return Err(Status::invalid_argument(format!(
                "rank {rank} is not registered in this run"
            )));
        }
        Ok(rank)
    }
}

type BlobStream = Pin<Box<dyn Stream<Item = Result<BlobChunk, Status>> + Send>>;

#[tonic::async_trait]
impl Coordinator for CoordinatorService {
    async fn register(
        &self,
        request: Request<RegisterRequest>,
    ) -> Result<Response<RegisterReply>, Status> {
        let remote = request.remote_addr();
        let req = request.into_inner();
        if req.protocol_version != PROTOCOL_VERSION {
            return Err(Status::failed_precondition(format!(
                "this worker speaks protocol version {}, the coordinator {PROTOCOL_VERSION}: run the same monodist release everywhere",
                req.protocol_version
            )));
        }
        let world = self.run.world();
        let rank = self.run.update(|inner| {
            if inner.workers.len() == world {
                return Err(Status::resource_exhausted(format!(
                    "the run already has its {world} workers"
                )));
            }
            inner.workers.push(Registration {
                peer_address: req.peer_address.clone(),
                hostname: req.hostname.clone(),
                last_seen: Instant::now(),
            });
            Ok(inner.workers.len() - 1)
        })?;
        tracing::info!(
            "rank {rank}: {} ({} device {}) at {}, from {}",
            req.hostname,
            req.backend,
            req.device,
            req.peer_address,
            remote.map_or("?".to_string(), |a| a.to_string())
        );
        let peers = self
            .run
            .wait(|inner| {
                (inner.workers.len() == world).then(|| {
                    Ok(inner
                        .workers
                        .iter()
                        .map(|w| w.peer_address.clone())
                        .collect::<Vec<_>>())
                })
            })
            .await?;
        let start = &self.run.start;
        Ok(Response::new(RegisterReply {
            rank: rank as u32,
            world_size: world as u32,
            config_json: self.run.config_json.clone(),
            run_id: self.run.run_id.clone(),
            next_peer: peers[(rank + 1) % world].clone(),
            prev_peer: peers[(rank + world - 1) % world].clone(),
            start_epoch: start.epoch as u32,
            global_step: start.global_step,
            upload_initial_weights: rank == 0 && !start.resume,
            resume: start.resume,
        }))
    }

    async fn ready(&self, request: Request<ReadyRequest>) -> Result<Response<ReadyReply>, Status> {
        let req = request.into_inner();
        let rank = self.check_rank(req.rank)?;
        self.run.update(|inner| inner.ready[rank] = Some(req));
        let config = &self.run.config;
        let world = self.run.world();
        let outcome = self
            .run
            .wait(|inner| {
                if inner.ready.iter().any(Option::is_none) {
                    return None;
                }
                let all: Vec<&ReadyRequest> = inner.ready.iter().flatten().collect();
                let first = all[0];
                let differ = |f: fn(&ReadyRequest) -> u64| all.iter().any(|r| f(r) != f(first));
                let listing = |f: fn(&ReadyRequest) -> u64| {
                    let values: Vec<String> = all
                        .iter()
                        .map(|r| format!("rank {}: {}", r.rank, f(r)))
                        .collect();
                    values.join(", ")
                };
                for (what, field) in [
                    ("training samples", (|r| r.num_samples) as fn(&ReadyRequest) -> u64),
                    ("parameters", |r| r.num_parameters),
                    ("BatchNorm statistics", |r| r.num_bn_stats),
                ] {
                    if differ(field) {
                        return Some(Ok(Err(format!(
                            "the workers disagree on the number of {what} ({}): do they read the same data and configuration?",
                            listing(field)
                        ))));
                    }
                }
                let per_rank = first.num_samples as usize / world;
                let batches = per_rank / config.grad_accum / config.batch_size;
                let steps = config.steps_per_epoch.map_or(batches, |cap| cap.min(batches));
                if steps == 0 {
                    return Some(Ok(Err(format!(
                        "the split has {} samples: too few for one step of {world} workers x {} micro-batches x batch {}",
                        first.num_samples, config.grad_accum, config.batch_size
                    ))));
                }
                inner.num_samples = first.num_samples;
                inner.steps_per_epoch = Some(steps as u64);
                Some(Ok(Ok(steps as u64)))
            })
            .await?;
        match outcome {
            Ok(steps) => {
                if rank == 0 {
                    let _ = self.run.events.send(Event::Plan {
                        steps_per_epoch: steps,
                    });
                }
                Ok(Response::new(ReadyReply {
                    steps_per_epoch: steps,
                }))
            }
            Err(reason) => {
                self.run.abort(reason.clone());
                Err(Status::failed_precondition(reason))
            }
        }
    }

    async fn put_blob(
        &self,
        request: Request<Streaming<BlobChunk>>,
    ) -> Result<Response<PutBlobReply>, Status> {
        let (id, data) = collect(request.into_inner())
            .await
            .map_err(|e| Status::invalid_argument(e.to_string()))?;
        let kind = BlobKind::try_from(id.kind).unwrap_or(BlobKind::Unspecified);
        let accepted = match kind {
            BlobKind::InitialWeights => !self.run.start.resume,
            BlobKind::EpochWeights | BlobKind::EpochOptimizer => {
                (id.epoch as usize) < self.run.config.epochs
            }
            BlobKind::InitialOptimizer | BlobKind::Unspecified => false,
        };
        if !accepted {
            return Err(Status::invalid_argument(format!(
                "the coordinator does not take uploads of {} in this run",
                describe(&id)
            )));
        }
        tracing::debug!("received {} ({} bytes)", describe(&id), data.len());
        self.run.update(|inner| {
            inner.blobs.insert((id.kind, id.epoch), Bytes::from(data));
        });
        Ok(Response::new(PutBlobReply {}))
    }

    type GetBlobStream = BlobStream;

    async fn get_blob(
        &self,
        request: Request<GetBlobRequest>,
    ) -> Result<Response<BlobStream>, Status> {
        let id = request.into_inner().id.unwrap_or_default();
        let kind = BlobKind::try_from(id.kind).unwrap_or(BlobKind::Unspecified);
        if kind == BlobKind::Unspecified {
            return Err(Status::invalid_argument("no blob kind given"));
        }
        if kind == BlobKind::InitialOptimizer && !self.run.start.resume {
            return Err(Status::not_found(
                "a fresh run has no initial optimizer state",
            ));
        }
        let data = self
            .run
            .wait(|inner| inner.blobs.get(&(id.kind, id.epoch)).cloned().map(Ok))
            .await?;
        let stream = tokio_stream::iter(chunks(id, data).map(Ok));
        Ok(Response::new(Box::pin(stream)))
    }

    async fn heartbeat(
        &self,
        request: Request<HeartbeatRequest>,
    ) -> Result<Response<HeartbeatReply>, Status> {
        let rank = self.check_rank(request.get_ref().rank)?;
        let abort = self.run.update(|inner| {
            inner.workers[rank].last_seen = Instant::now();
            inner.abort.clone()
        });
        Ok(Response::new(HeartbeatReply {
            stop: abort.is_some(),
            reason: abort.unwrap_or_default(),
        }))
    }

    async fn report_step(
        &self,
        request: Request<StepReport>,
    ) -> Result<Response<StepReply>, Status> {
        let report = request.into_inner();
        self.check_rank(report.rank)?;
        self.run.tally(&report);
        let _ = self.run.events.send(Event::Step(report));
        Ok(Response::new(StepReply {}))
    }

    async fn epoch_end(
        &self,
        request: Request<EpochEndRequest>,
    ) -> Result<Response<EpochEndReply>, Status> {
        let req = request.into_inner();
        let rank = self.check_rank(req.rank)?;
        let world = self.run.world();
        let epoch = req.epoch;
        let complete = self.run.update(|inner| {
            let hashes = inner
                .hashes
                .entry(epoch)
                .or_insert_with(|| vec![None; world]);
            hashes[rank] = Some(req.weights_hash);
            if hashes.iter().any(Option::is_none) {
                return Ok(None);
            }
            let hashes: Vec<u64> = hashes.iter().flatten().copied().collect();
            if hashes.iter().any(|h| *h != hashes[0]) {
                let listing: Vec<String> = hashes
                    .iter()
                    .enumerate()
                    .map(|(r, h)| format!("rank {r}: {h:016x}"))
                    .collect();
                return Err(format!(
                    "the replicas diverged: their weights differ at the end of epoch {} ({})",
                    epoch + 1,
                    listing.join(", ")
                ));
            }
            let take = |kind: BlobKind| inner.blobs.get(&(kind as i32, epoch)).cloned();
            match (take(BlobKind::EpochWeights), take(BlobKind::EpochOptimizer)) {
                (Some(weights), Some(optimizer)) => {
                    let tally = std::mem::take(&mut inner.tally);
                    Ok(Some((
                        hashes[0],
                        weights,
                        optimizer,
                        tally,
                        inner.num_samples,
                    )))
                }
                _ => Err(format!(
                    "epoch {} ended without rank 0's checkpoint upload",
                    epoch + 1
                )),
            }
        });
        match complete {
            Ok(Some((hash, weights, optimizer, tally, num_samples))) => {
                self.spawn_checkpoint(epoch, hash, weights, optimizer, tally, num_samples)
            }
            Ok(None) => {}
            Err(reason) => {
                self.run.abort(reason.clone());
                return Err(Status::aborted(reason));
            }
        }
        self.run
            .wait(|inner| (inner.checkpointed >= Some(epoch)).then_some(Ok(())))
            .await?;
        let last = epoch as usize + 1 >= self.run.config.epochs;
        Ok(Response::new(EpochEndReply {
            load_teacher: !last && self.run.config.distillation_weight(epoch as usize + 1) > 0.0,
            finished: last,
        }))
    }

    async fn shutdown(
        &self,
        request: Request<ShutdownRequest>,
    ) -> Result<Response<ShutdownReply>, Status> {
        let req = request.into_inner();
        let rank = self.check_rank(req.rank)?;
        if req.error.is_empty() {
            tracing::info!("rank {rank} finished");
            self.run.update(|inner| inner.finished[rank] = true);
        } else {
            self.run.abort(format!("rank {rank} failed: {}", req.error));
        }
        Ok(Response::new(ShutdownReply {}))
    }
}

impl CoordinatorService {
    /// Writes the checkpoint off the async threads; then releases the waiting workers.
    fn spawn_checkpoint(
        &self,
        epoch: u32,
        hash: u64,
        weights: Bytes,
        optimizer: Bytes,
        tally: EpochTally,
        num_samples: u64,
    ) {
        let run = Arc::clone(&self.run);
        tokio::task::spawn_blocking(move || {
            let steps = run.read(|inner| inner.steps_per_epoch).unwrap_or(0);
            let done = epoch as u64 + 1 - run.start.epoch as u64;
            let position = Position {
                epoch: epoch as usize,
                global_step: run.start.global_step + done * steps,
                steps_per_epoch: steps,
                seed: run.config.seed,
                workers: run.world(),
                num_samples,
                weights_hash: hash,
                protocol_version: PROTOCOL_VERSION,
            };
            let summary = tally.summary();
            match checkpoint::write(
                &run.out,
                &run.config,
                &position,
                &weights,
                &optimizer,
                &summary,
            ) {
                Ok(dir) => {
                    let _ = run.events.send(Event::Epoch {
                        epoch,
                        hash,
                        checkpoint: dir,
                        summary,
                    });
                    run.update(|inner| {
                        inner.checkpointed = Some(epoch);
                        // The teacher of the next epoch stays; older blobs go.
                        inner.blobs.retain(|(kind, e), _| {
                            *kind == BlobKind::EpochWeights as i32 && *e == epoch
                        });
                    });
                }
                Err(e) => run.abort(format!(
                    "cannot write the checkpoint of epoch {}: {e}",
                    epoch + 1
                )),
            }
        });
    }
}
