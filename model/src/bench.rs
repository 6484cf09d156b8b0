//! The training-step benchmark: warm steps of the real model on random batches.

use std::time::{Duration, Instant};

use burn::tensor::backend::AutodiffBackend;
use rand::{Rng, SeedableRng};

use crate::config::TrainConfig;
use crate::data::calib::NormalizedIntrinsics;
use crate::data::loader::{Batch, fill_standard_normal};
use crate::train::Replica;

/// A batch of smooth random frames (sinusoids, so the losses have gradients) with KITTI's
/// normalised intrinsics, at `height` x `width`.
pub fn random_batch(seed: u64, n: usize, height: usize, width: usize) -> Batch {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let mut frame = |h: usize, w: usize, phase: f32| -> Vec<f32> {
        let (a, b, c): (f32, f32, f32) = (rng.random(), rng.random(), rng.random());
        (0..3 * h * w)
            .map(|i| {
                let (ch, y, x) = (i / (h * w), (i / w) % h, i % w);
                let (x, y) = (x as f32 / w as f32, y as f32 / h as f32);
                0.5 + 0.4 * ((7.0 * a + 3.0) * x + 5.0 * b * y + phase + ch as f32 + c).sin()
            })
            .collect()
    };
    let mut triplets = |h: usize, w: usize| -> Vec<f32> {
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
    Batch {
        indices: (0..n).collect(),
        height,
        width,
        images_aug: images.clone(),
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
    pub steps: usize,
}

/// Run `warmup` + `steps` full training steps (forward, backward, AdamW) and time them. With
/// `teacher`, the replica distils from a copy of itself (the paper's epoch ≥ 2 step).
/// `on_step(index, time)` hears of every step as it ends, warm-up ones included.
pub fn time_steps<B: AutodiffBackend>(
    config: &TrainConfig,
    device: &B::Device,
    warmup: usize,
    steps: usize,
    mut on_step: impl FnMut(usize, Duration),
) -> Result<StepTiming, crate::train::TrainError> {
    let start = Instant::now();
    let mut replica = Replica::<B>::new(config, device)?;
    let epoch = if config.method.distillation {
        replica.load_teacher_bytes(&replica.state_bytes())?;
        1
    } else {
        0
    };
    let batch = random_batch(config.seed, config.batch_size, config.height, config.width);
    let mut step = |replica: &mut Replica<B>, index: usize| {
        let began = Instant::now();
        let (_, grads) = replica.gradients(std::slice::from_ref(&batch), epoch);
        replica.apply(grads, epoch);
        // Reading a weight back waits for the device queue: the step is complete.
        B::sync(device).expect("device sync");
        on_step(index, began.elapsed());
    };
    // The first step is always run, and counts as warm-up.
    let warmup = warmup.max(1);
    step(&mut replica, 0);
    let first_step = start.elapsed();
    for index in 1..warmup {
        step(&mut replica, index);
    }
    let warm = Instant::now();
    for index in warmup..warmup + steps {
        step(&mut replica, index);
    }
    Ok(StepTiming {
        first_step,
        per_step: warm.elapsed() / steps.max(1) as u32,
        steps,
    })
}

/// Mean time of each phase of a baseline step, each phase closed by a device sync: where the
/// time goes. (Syncing between phases removes overlap, so the sum exceeds a real step.)
pub fn profile_phases<B: AutodiffBackend>(
    config: &TrainConfig,
    device: &B::Device,
    steps: usize,
) -> Result<Vec<(&'static str, Duration)>, crate::train::TrainError> {
    use crate::loss::photometric_loss;
    use crate::params::flat_gradients;
    use crate::train::{BatchTensors, poses};

    let mut replica = Replica::<B>::new(config, device)?;
    let batch = random_batch(config.seed, config.batch_size, config.height, config.width);
    let names = [
        "upload",
        "depth forward",
        "pose forward",
        "loss forward",
        "backward",
        "flatten gradients",
        "AdamW",
    ];
    let mut totals = vec![Duration::ZERO; names.len()];
    for step in 0..steps + 1 {
        let mut marks = vec![Instant::now()];
        let mark = |marks: &mut Vec<Instant>| {
            B::sync(device).expect("device sync");
            marks.push(Instant::now());
        };
        let tensors = BatchTensors::<B>::from_batch(&batch, device);
        mark(&mut marks);
        let disps = replica
            .student()
            .depth
            .forward(tensors.frames_aug[1].clone())
            .disps;
        mark(&mut marks);
        let student_poses = poses(&replica.student().pose, &tensors.frames_aug);
        mark(&mut marks);
        let inputs = tensors.loss_inputs(&student_poses);
        let loss = photometric_loss(&disps, &inputs).total;
        mark(&mut marks);
        let grads = loss.backward();
        mark(&mut marks);
        let flat = flat_gradients(replica.student(), &grads);
        mark(&mut marks);
        replica.apply(flat, 0);
        mark(&mut marks);
        if step > 0 {
            for (total, pair) in totals.iter_mut().zip(marks.windows(2)) {
                *total += pair[1] - pair[0];
            }
        }
    }
    Ok(names
        .into_iter()
        .zip(totals.into_iter().map(|t| t / steps.max(1) as u32))
        .collect())
}
