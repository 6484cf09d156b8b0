//! The training-step benchmark: warm steps of the real model on random batches.

use std::time::{Duration, Instant};

use burn::tensor::backend::AutodiffBackend;
use config::TrainConfig;
use rand::{Rng, SeedableRng};

use crate::train::{BatchTensors, LossTerms, Replica, TrainError, train_step};
use data::calib::NormalizedIntrinsics;
use data::image_io::PlanarValue;
use data::loader::{Batch, fill_standard_normal};

/// A batch of smooth random frames (sinusoids, so the losses have gradients, in bytes as
/// decoded images are) with KITTI's normalised intrinsics, at `height` x `width`.
pub fn random_batch(seed: u64, n: usize, height: usize, width: usize) -> Batch {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let mut frame = |h: usize, w: usize, phase: f32| -> Vec<u8> {
        let (a, b, c): (f32, f32, f32) = (rng.random(), rng.random(), rng.random());
        (0..3 * h * w)
            .map(|i| {
                let (ch, y, x) = (i / (h * w), (i / w) % h, i % w);
                let (x, y) = (x as f32 / w as f32, y as f32 / h as f32);
                let v =
                    0.5 + 0.4 * ((7.0 * a + 3.0) * x + 5.0 * b * y + phase + ch as f32 + c).sin();
                (v * 255.0).round() as u8
            })
            .collect()
    };
    let mut triplets = |h: usize, w: usize| -> Vec<u8> {
        (0..n)
            .flat_map(|_| {
                (0..3)
                    .flat_map(|f| frame(h, w, 0.3 * f as f32))
                    .collect::<Vec<_>>()
            })
            .collect()
    };
    let images = triplets(height, width);
    let scaled = (1..4).map(|s| triplets(height >> s, width >> s)).collect();
    let k = NormalizedIntrinsics::MONODEPTH2_KITTI;
    let mut identity_noise = vec![0.0; n * 2 * height * width];
    fill_standard_normal(&mut rng, &mut identity_noise);
    // Every other sample jittered, as half of them are in training (the copy stands for
    // the jitter).
    let jittered: Vec<bool> = (0..n).map(|i| i % 2 == 0).collect();
    let sample_len = (images.len() / n.max(1)).max(1);
    let images_aug = (images.chunks(sample_len).zip(&jittered))
        .filter(|(_, j)| **j)
        .flat_map(|(sample, _)| sample.iter().map(|&b| f32::from_byte(b)))
        .collect();
    Batch {
        indices: (0..n).collect(),
        height,
        width,
        images_aug,
        jittered,
        images,
        scaled,
        k: (0..n).flat_map(|_| k.k(width, height)).collect(),
        k_inv: (0..n).flat_map(|_| k.k_inv(width, height)).collect(),
        flipped: vec![false; n],
        identity_noise,
    }
}

/// What one benchmark run measured.
#[derive(Debug, Clone)]
pub struct StepTiming {
    /// From the replica's creation to the end of the first step (kernel compilation and
    /// autotuning on the CubeCL backends).
    pub first_step: Duration,
    /// Mean over the warm steps.
    pub per_step: Duration,
    /// Mean over the warm steps of the host's part: from the step's start until its last
    /// operation is queued, before the sync that waits for the device. Near `per_step`, the
    /// host is what the step waits on (launches, fusion, autodiff bookkeeping), not the GPU.
    pub host_per_step: Duration,
    /// Number of warm steps timed.
    pub steps: usize,
    /// The first step's loss terms, read after the timed steps: runs of the same shape and
    /// seed on one backend start from the same weights and batch, so these compare across
    /// builds, math modes and teacher formats (not across backends: each draws the initial
    /// weights with its own generator).
    pub first_loss: LossTerms,
}

/// The replica a benchmark steps, and the epoch it trains: with distillation it distils from
/// a copy of itself (the paper's epoch >= 2 step).
fn bench_replica<B: AutodiffBackend>(
    config: &TrainConfig,
    device: &B::Device,
) -> Result<(Replica<B>, usize), TrainError> {
    let mut replica = Replica::<B>::new(config, device)?;
    if config.method.distillation {
        replica.load_teacher_bytes(&replica.state_bytes())?;
        Ok((replica, 1))
    } else {
        Ok((replica, 0))
    }
}

/// Run `warmup` + `steps` full training steps (forward, backward, AdamW) and time them.
/// `on_step(index, time)` hears of every step as it ends, warm-up ones included.
pub fn time_steps<B: AutodiffBackend>(
    config: &TrainConfig,
    device: &B::Device,
    warmup: usize,
    steps: usize,
    mut on_step: impl FnMut(usize, Duration),
) -> Result<StepTiming, TrainError> {
    let start = Instant::now();
    let (mut replica, epoch) = bench_replica::<B>(config, device)?;
    let batch = random_batch(config.seed, config.batch_size, config.height, config.width);
    // Each step's time, from its batch on the device to its update done, the next batch
    // uploaded meanwhile as the worker does.
    let mut next = Some(replica.upload(batch.clone()));
    let mut step = |replica: &mut Replica<B>, index: usize| {
        // A loader hands each step a batch of its own; the copy is not the step's.
        let own = batch.clone();
        let began = Instant::now();
        let current = next.take().expect("each step uploads the next batch");
        let (terms, grads) = replica.gradients_of(vec![current], epoch);
        next = Some(replica.upload(own));
        replica.apply(grads, epoch);
        let queued = began.elapsed();
        // Reading a weight back waits for the device queue: the step is complete.
        B::sync(device).expect("device sync");
        let took = began.elapsed();
        on_step(index, took);
        (terms, took, queued)
    };
    // The first step is always run, and counts as warm-up.
    let warmup = warmup.max(1);
    let (first_terms, ..) = step(&mut replica, 0);
    let first_step = start.elapsed();
    for index in 1..warmup {
        step(&mut replica, index);
    }
    let (mut timed, mut queued) = (Duration::ZERO, Duration::ZERO);
    for index in warmup..warmup + steps {
        let (_, took, host) = step(&mut replica, index);
        timed += took;
        queued += host;
    }
    let steps_timed = steps.max(1) as u32;
    Ok(StepTiming {
        first_step,
        per_step: timed / steps_timed,
        host_per_step: queued / steps_timed,
        steps,
        first_loss: first_terms.read(),
    })
}

/// Mean time of each phase of a training step (upload, the student's forward passes, the
/// teacher's, backward, flattening, AdamW), each phase closed by a device sync: where the time
/// goes. (Syncing between phases removes overlap, so the sum exceeds a real step.) The first
/// of the `steps + 1` steps is not counted.
pub fn profile_phases<B: AutodiffBackend>(
    config: &TrainConfig,
    device: &B::Device,
    steps: usize,
) -> Result<Vec<PhaseTime>, TrainError> {
    let (mut replica, epoch) = bench_replica::<B>(config, device)?;
    let batch = random_batch(config.seed, config.batch_size, config.height, config.width);
    // Phases in the order a step first reaches them.
    let mut totals: Vec<PhaseTime> = Vec::new();
    for step in 0..steps + 1 {
        let own = batch.clone();
        let mut last = Instant::now();
        let mut phase_done = |phase: &'static str| {
            let queued = Instant::now();
            B::sync(device).expect("device sync");
            let now = Instant::now();
            let counted = |t: Duration| if step > 0 { t } else { Duration::ZERO };
            let (wall, host) = (counted(now - last), counted(queued - last));
            last = now;
            match totals.iter_mut().find(|time| time.phase == phase) {
                Some(total) => {
                    total.wall += wall;
                    total.host += host;
                }
                None => totals.push(PhaseTime { phase, wall, host }),
            }
        };
        let tensors = BatchTensors::<B>::upload(own, device);
        phase_done("upload");
        let teacher = replica.teacher.as_ref();
        let (_, gradient) = train_step(
            replica.student(),
            teacher,
            &tensors,
            config,
            epoch,
            &mut phase_done,
        );
        replica.apply(gradient, epoch);
        phase_done("AdamW");
    }
    let steps = steps.max(1) as u32;
    Ok(totals
        .into_iter()
        .map(|time| PhaseTime {
            wall: time.wall / steps,
            host: time.host / steps,
            ..time
        })
        .collect())
}

/// One phase's mean time in [`profile_phases`].
#[derive(Debug, Clone, Copy)]
pub struct PhaseTime {
    /// The phase's name, as the step's `phase_done` calls it.
    pub phase: &'static str,
    /// Until the device finished the phase.
    pub wall: Duration,
    /// Until the host had queued the phase's last operation.
    pub host: Duration,
}
