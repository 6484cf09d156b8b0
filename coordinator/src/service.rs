//! The Coordinator service: each handler checks who calls, records what its worker says and
//! waits, through [`Run::wait`], for what it needs from the others. The rules live in
//! [`crate::state`].

use std::pin::Pin;
use std::sync::Arc;
use std::time::Instant;

use bytes::Bytes;
use proto::blob::{IncomingBlob, chunks, describe};
use proto::coordinator_server::Coordinator;
use proto::*;
use tokio_stream::Stream;
use tonic::{Code, Request, Response, Status, Streaming};

use crate::checkpoint::{self, Contents, Recorded};
use crate::mark::Point;
use crate::recorder::Event;
use crate::recovery::Reformed;
use crate::run::Run;
use crate::state::{Agreed, BlobKey, Fingerprint, StateError};

pub struct CoordinatorService {
    run: Arc<Run>,
}

impl CoordinatorService {
    pub fn new(run: Arc<Run>) -> Self {
        CoordinatorService { run }
    }

    /// The rank `request` speaks for, once its credential shows that it may.
    fn caller<T>(&self, request: &Request<T>, rank: u32) -> Result<usize, Status> {
        Ok(self
            .run
            .read(|state| state.caller(request.metadata(), rank))?)
    }

    /// The rank whose credential `request`, which names no rank, carries.
    fn holder<T>(&self, request: &Request<T>) -> Result<usize, Status> {
        Ok(self.run.read(|state| state.holder(request.metadata()))?)
    }

    /// Stops the run for a reason every worker must hear, and answers the caller with it.
    fn stop_with(&self, error: StateError) -> Status {
        self.run.stop(error.to_string());
        error.into()
    }
}

impl CoordinatorService {
    /// The registration of a worker in place of a lost rank, once the ring re-forms: it
    /// starts where the survivors go on, from the donor's state.
    async fn replacement(
        &self,
        rank: usize,
        generation: u32,
        credential: &str,
    ) -> Result<RegisterReply, Status> {
        let reformed = self
            .run
            .wait(|state| state.reformed_after(generation - 1).map(Ok))
            .await?;
        let (next_peer, prev_peer) = self.neighbours(rank)?;
        let Point {
            epoch,
            step,
            global_step,
        } = reformed.point;
        tracing::info!(
            "rank {rank} joins ring generation {generation}, from step {step} of epoch {}",
            epoch + 1
        );
        Ok(RegisterReply {
            rank: rank as u32,
            world_size: self.run.world() as u32,
            config_json: self.run.config_json.clone(),
            run_id: self.run.ring_id(generation),
            next_peer,
            prev_peer,
            start_epoch: epoch as u32,
            start_step: step,
            global_step,
            upload_initial_weights: false,
            resume: true,
            credential: credential.to_string(),
            generation,
        })
    }

    /// The ring addresses of `rank`'s successor and predecessor.
    fn neighbours(&self, rank: usize) -> Result<(String, String), Status> {
        let peers = self
            .run
            .read(|state| state.peers())
            .ok_or_else(|| Status::unavailable("not every rank is registered"))?;
        Ok(neighbours_in(&peers, rank))
    }

    /// A survivor's answer once its ring re-formed: its neighbours, where the run goes on,
    /// and whether it donates or loads the state.
    fn recovered(&self, rank: usize, reformed: &Reformed) -> Result<RecoverReply, Status> {
        let (next_peer, prev_peer) = self.neighbours(rank)?;
        let Point {
            epoch,
            step,
            global_step,
        } = reformed.point;
        Ok(RecoverReply {
            generation: reformed.generation,
            run_id: self.run.ring_id(reformed.generation),
            next_peer,
            prev_peer,
            epoch: epoch as u32,
            step,
            global_step,
            donate: rank == reformed.donor,
            load_state: reformed.behind[rank],
        })
    }
}

impl From<StateError> for Status {
    fn from(error: StateError) -> Status {
        let code = match &error {
            StateError::Stopped(_) | StateError::Diverged { .. } | StateError::MissingUpload(_) => {
                Code::Aborted
            }
            StateError::Full(_) | StateError::TooLarge { .. } => Code::ResourceExhausted,
            StateError::UnknownRank(_)
            | StateError::NoBlobKind
            | StateError::UploadRefused { .. }
            | StateError::WrongEpoch { .. }
            | StateError::WrongStep { .. }
            | StateError::MalformedDigest(_)
            | StateError::NotRecovering(_) => Code::InvalidArgument,
            StateError::NoCredential(_) => Code::Unauthenticated,
            StateError::WrongCredential(_) | StateError::NotUploader { .. } => {
                Code::PermissionDenied
            }
            StateError::NotServed(_) => Code::NotFound,
            StateError::Disagree { .. } | StateError::TooFewSamples { .. } => {
                Code::FailedPrecondition
            }
        };
        Status::new(code, error.to_string())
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
        let register = |state: &mut crate::state::RunState| {
            let registered = state.register(&req.peer_address, &req.hostname)?;
            state.note_pid(registered.0, req.pid);
            Ok::<_, StateError>(registered)
        };
        let (rank, credential) = match self.run.update(register) {
            // A replacement started before the coordinator counts the rank it replaces as
            // lost (its silence takes --heartbeat-timeout) waits for that.
            Err(StateError::Full(_)) if self.run.config.max_restarts > 0 => {
                let registered = self
                    .run
                    .wait(|state| state.has_lost_rank().then(|| register(state)))
                    .await?;
                self.run.update(|_| ());
                registered
            }
            registered => registered?,
        };
        tracing::info!(
            "rank {rank}: {} ({} device {}) at {}, from {}",
            req.hostname,
            req.backend,
            req.device,
            req.peer_address,
            remote.map_or("?".to_string(), |a| a.to_string())
        );
        let generation = self
            .run
            .read(|state| state.registration(rank).map_or(0, |r| r.generation));
        if generation > 0 {
            let reply = self
                .replacement(rank, generation, credential.secret())
                .await?;
            return Ok(Response::new(reply));
        }
        let peers = self.run.wait(|state| state.peers().map(Ok)).await?;
        let (next_peer, prev_peer) = neighbours_in(&peers, rank);
        let start = &self.run.start;
        Ok(Response::new(RegisterReply {
            rank: rank as u32,
            world_size: self.run.world() as u32,
            config_json: self.run.config_json.clone(),
            run_id: self.run.run_id.clone(),
            next_peer,
            prev_peer,
            start_epoch: start.at.epoch as u32,
            start_step: start.at.step,
            global_step: start.at.global_step,
            upload_initial_weights: rank == 0 && !start.resume,
            resume: start.resume,
            credential: credential.secret().to_string(),
            generation: 0,
        }))
    }

    async fn ready(&self, request: Request<ReadyRequest>) -> Result<Response<ReadyReply>, Status> {
        let rank = self.caller(&request, request.get_ref().rank)?;
        let req = request.into_inner();
        self.run.update(|state| state.mark_ready(rank, req));
        // Waiting only for every worker; a plan that fails stops the run for all.
        let plan = self
            .run
            .wait(|state| state.plan(&self.run.config).map(Ok))
            .await?;
        let steps_per_epoch = plan.map_err(|e| self.stop_with(e))?;
        if rank == 0 {
            let _ = self.run.events.send(Event::Plan { steps_per_epoch });
        }
        Ok(Response::new(ReadyReply { steps_per_epoch }))
    }

    async fn put_blob(
        &self,
        request: Request<Streaming<BlobChunk>>,
    ) -> Result<Response<PutBlobReply>, Status> {
        let rank = self.holder(&request)?;
        let invalid = |e: proto::blob::BlobError| Status::invalid_argument(e.to_string());
        let incoming = IncomingBlob::open(request.into_inner())
            .await
            .map_err(invalid)?;
        let (id, len) = (incoming.id(), incoming.total_len());
        let key = BlobKey::from_wire(&id)?;
        // Refused before the rest of it arrives: wrong sender, blob or size.
        self.run.read(|state| state.admit_upload(rank, key, len))?;
        let data = incoming.read().await.map_err(invalid)?;
        tracing::debug!("received {} ({} bytes)", describe(&id), data.len());
        self.run
            .update(|state| state.put_blob(rank, key, Bytes::from(data)))?;
        Ok(Response::new(PutBlobReply {}))
    }

    type GetBlobStream = BlobStream;

    async fn get_blob(
        &self,
        request: Request<GetBlobRequest>,
    ) -> Result<Response<BlobStream>, Status> {
        // Only the run's workers download its weights.
        self.holder(&request)?;
        let id = request.into_inner().id.unwrap_or_default();
        let key = BlobKey::from_wire(&id)?;
        let data = self.run.wait(|state| state.download(key)).await?;
        let stream = tokio_stream::iter(chunks(id, data).map(Ok));
        Ok(Response::new(Box::pin(stream)))
    }

    async fn heartbeat(
        &self,
        request: Request<HeartbeatRequest>,
    ) -> Result<Response<HeartbeatReply>, Status> {
        let rank = self.caller(&request, request.get_ref().rank)?;
        let req = request.into_inner();
        let progress = Progress::of(&req);
        let stopped = self
            .run
            .update(|state| state.heartbeat(rank, progress, Instant::now()));
        Ok(Response::new(HeartbeatReply {
            stop: stopped.is_some(),
            reason: stopped.unwrap_or_default(),
        }))
    }

    async fn report_step(
        &self,
        request: Request<StepReport>,
    ) -> Result<Response<StepReply>, Status> {
        self.caller(&request, request.get_ref().rank)?;
        let report = request.into_inner();
        self.run.update(|state| state.tally(&report));
        let _ = self.run.events.send(Event::Step(report));
        Ok(Response::new(StepReply {}))
    }

    async fn checkpoint(
        &self,
        request: Request<CheckpointRequest>,
    ) -> Result<Response<CheckpointReply>, Status> {
        let rank = self.caller(&request, request.get_ref().rank)?;
        let mut req = request.into_inner();
        // A call that is not where the run is, is refused; the run goes on.
        self.run.read(|state| state.check_checkpoint(rank, &req))?;
        let epoch = req.epoch;
        let pictures = std::mem::take(&mut req.pictures);
        let fingerprint = Fingerprint {
            step: req.step,
            hash: req.weights_hash,
            sha256: req.weights_sha256,
        };
        let agreed = self
            .run
            .update(|state| {
                // Every rank reports the same figures, summed over the ring.
                if rank == 0 {
                    state.validated(&req.validation, pictures);
                }
                state.agree_checkpoint(rank, epoch, fingerprint)
            })
            .map_err(|e| self.stop_with(e))?;
        let mark = self.run.read(|state| state.mark_of(epoch, req.step));
        if let Some(agreed) = agreed {
            spawn_checkpoint(Arc::clone(&self.run), agreed);
        }
        self.run
            .wait(|state| state.is_checkpointed(mark).then_some(Ok(())))
            .await?;
        // Inside an epoch the run goes on with the same teacher.
        let next_epoch = (mark.step == 0).then_some(mark.epoch);
        let last = next_epoch.is_some_and(|e| e >= self.run.config.epochs);
        let config = &self.run.config;
        Ok(Response::new(CheckpointReply {
            load_teacher: next_epoch.is_some_and(|e| !last && config.teacher_from_last_epoch(e)),
            finished: last,
        }))
    }

    async fn recover(
        &self,
        request: Request<RecoverRequest>,
    ) -> Result<Response<RecoverReply>, Status> {
        let rank = self.caller(&request, request.get_ref().rank)?;
        let req = request.into_inner();
        if self.run.config.max_restarts == 0 {
            return Err(StateError::NotRecovering(rank).into());
        }
        let point = Point {
            epoch: req.epoch as usize,
            step: req.step,
            global_step: req.global_step,
        };
        tracing::warn!(
            "rank {rank}: its ring (generation {}) failed after step {} of the run",
            req.generation,
            req.global_step
        );
        self.run
            .update(|state| state.survive(rank, req.generation, point));
        let reformed = self
            .run
            .wait(|state| state.reformed_after(req.generation).map(Ok))
            .await?;
        if rank == reformed.donor {
            let _ = self.run.events.send(Event::Restart(records::RestartLine {
                generation: reformed.generation,
                restarts: self.run.read(|state| state.recovery.restarts()),
                global_step: reformed.point.global_step,
                donor: rank,
            }));
        }
        Ok(Response::new(self.recovered(rank, &reformed)?))
    }

    async fn shutdown(
        &self,
        request: Request<ShutdownRequest>,
    ) -> Result<Response<ShutdownReply>, Status> {
        let rank = self.caller(&request, request.get_ref().rank)?;
        let req = request.into_inner();
        if req.error.is_empty() {
            tracing::info!("rank {rank} finished");
            self.run.update(|state| state.finish(rank));
        } else {
            self.run.stop(format!("rank {rank} failed: {}", req.error));
        }
        Ok(Response::new(ShutdownReply {}))
    }
}

/// The addresses of `rank`'s successor and predecessor among `peers`, in rank order.
fn neighbours_in(peers: &[String], rank: usize) -> (String, String) {
    let world = peers.len();
    (
        peers[(rank + 1) % world].clone(),
        peers[(rank + world - 1) % world].clone(),
    )
}

/// Writes the checkpoint of an agreement off the async threads, then releases the workers
/// waiting for it.
fn spawn_checkpoint(run: Arc<Run>, mut agreed: Agreed) {
    tokio::task::spawn_blocking(move || {
        let recorded = recorded_at(&run, &agreed);
        // Only the checkpoints inside an epoch taught by the one before need its teacher.
        let teacher = agreed
            .teacher
            .as_deref()
            .filter(|_| run.config.teacher_from_last_epoch(agreed.epoch as usize));
        let contents = Contents {
            weights: &agreed.weights,
            agreed_sha256: &agreed.weights_sha256,
            optimizer: &agreed.optimizer,
            teacher,
            metrics: &agreed.summary,
        };
        let written = checkpoint::write(&run.out, &run.config, &recorded, &contents);
        match written {
            Ok(dir) => {
                let _ = run.events.send(Event::Checkpoint {
                    mark: agreed.mark,
                    global_step: recorded.global_step,
                    hash: agreed.weights_hash,
                    checkpoint: dir,
                    summary: std::mem::take(&mut agreed.summary),
                    pictures: std::mem::take(&mut agreed.pictures),
                });
                if let Some(count) = run.keep_last {
                    checkpoint::prune(&run.out, agreed.mark, count);
                }
                run.update(|state| state.checkpoint_written(&agreed));
            }
            Err(e) => run.stop(format!(
                "cannot write the checkpoint after step {} of epoch {}: {e}",
                agreed.step,
                agreed.epoch + 1
            )),
        }
    });
}

/// Where the run stands at `agreed`, as its checkpoint records it.
fn recorded_at(run: &Run, agreed: &Agreed) -> Recorded {
    let steps = run.read(|state| state.steps_per_epoch()).unwrap_or(0);
    let start = &run.start;
    // Steps this start took: whole epochs from its first, then into the epoch of `agreed`.
    let done =
        (u64::from(agreed.epoch) - start.at.epoch as u64) * steps + agreed.step - start.at.step;
    Recorded {
        epoch: agreed.epoch as usize,
        step: (agreed.mark.step > 0).then_some(agreed.step),
        global_step: start.at.global_step + done,
        steps_per_epoch: steps,
        seed: run.config.seed,
        workers: run.world(),
        num_samples: agreed.num_samples,
        weights_hash: agreed.weights_hash,
        protocol_version: PROTOCOL_VERSION,
    }
}

#[cfg(test)]
mod tests;
