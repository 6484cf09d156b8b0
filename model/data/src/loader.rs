//! The training loader: triplets of a split, decoded in parallel (rayon), resized to H x W
//! and to the scale pyramid, augmented, batched, and prefetched by a background thread into a
//! bounded channel.
//!
//! Determinism: each epoch's order is a permutation drawn from (seed, epoch); a triplet's
//! augmentation is drawn from (seed, epoch, triplet index) alone, so a sample looks the same
//! whatever the rank, world size or batch it lands in.

use std::collections::HashMap;
use std::path::Path;
use std::sync::Arc;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::mpsc::{Receiver, SyncSender, sync_channel};
use std::thread::JoinHandle;

use image::RgbImage;
use rand::Rng;
use rand::seq::SliceRandom;
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;
use rayon::prelude::*;

use super::augment::Augmentation;
use super::calib::{CameraCalib, IntrinsicsSource, NormalizedIntrinsics};
use super::image_io::{read_rgb, resize_rgb, write_planar};
use super::kitti::{KittiRaw, Triplet, read_split, resolve_triplets};
use super::{DataError, RngStream, stream_rng};

/// How a split becomes a dataset.
#[derive(Clone, Copy, Debug, Default)]
pub struct DatasetOptions {
    /// Drop split lines whose frames are missing (counted) instead of failing.
    pub skip_missing: bool,
    /// Drop triplets whose calibration is malformed (counted) instead of failing; the loader's
    /// own `skip_bad` handles bad images.
    pub skip_bad: bool,
    /// Where each triplet's intrinsics come from.
    pub intrinsics: IntrinsicsSource,
}

/// The triplets of one split, with their intrinsics resolved.
#[derive(Debug)]
pub struct TripletDataset {
    /// The usable triplets, in split order.
    pub triplets: Vec<Triplet>,
    intrinsics: Vec<NormalizedIntrinsics>,
    /// Lines dropped because a frame is missing.
    pub skipped_missing: usize,
    /// Triplets dropped because their calibration file is malformed.
    pub skipped_bad_calib: usize,
}

impl TripletDataset {
    /// Reads the split `split` under the KITTI raw `root`, resolves its triplets and their
    /// intrinsics.
    pub fn open(root: &Path, split: &Path, options: DatasetOptions) -> Result<Self, DataError> {
        let raw = KittiRaw::new(root);
        let entries = read_split(split)?;
        let resolved = resolve_triplets(&raw, split, &entries, options.skip_missing)?;
        let mut calibrations: HashMap<(String, u8), Option<NormalizedIntrinsics>> = HashMap::new();
        let mut triplets = Vec::with_capacity(resolved.triplets.len());
        let mut intrinsics = Vec::with_capacity(resolved.triplets.len());
        let mut skipped_bad_calib = 0;
        for triplet in resolved.triplets {
            let k = match options.intrinsics {
                IntrinsicsSource::Monodepth2 => Some(NormalizedIntrinsics::MONODEPTH2_KITTI),
                IntrinsicsSource::Calibration => {
                    let camera = triplet.entry.side.camera();
                    let key = (triplet.entry.date().to_string(), camera);
                    match calibrations.get(&key) {
                        Some(k) => *k,
                        None => {
                            let read = CameraCalib::read(&raw.calib_dir(&triplet.entry), camera);
                            let k = match read {
                                Ok(calib) => Some(NormalizedIntrinsics::from_calib(&calib)),
                                Err(_) if options.skip_bad => None,
                                Err(e) => return Err(e),
                            };
                            calibrations.insert(key, k);
                            k
                        }
                    }
                }
            };
            match k {
                Some(k) => {
                    triplets.push(triplet);
                    intrinsics.push(k);
                }
                None => skipped_bad_calib += 1,
            }
        }
        Ok(TripletDataset {
            triplets,
            intrinsics,
            skipped_missing: resolved.skipped_missing,
            skipped_bad_calib,
        })
    }

    /// Number of usable triplets.
    pub fn len(&self) -> usize {
        self.triplets.len()
    }

    /// Whether no triplet is usable.
    pub fn is_empty(&self) -> bool {
        self.triplets.is_empty()
    }

    /// Triplet `index` decoded, checked, resized and augmented: a batch of one.
    pub fn load_sample(
        &self,
        index: usize,
        config: &LoaderConfig,
        epoch: u64,
    ) -> Result<Batch, DataError> {
        let mut batch = Batch::with_samples(1, config);
        let slot = batch.slots().pop().expect("a batch of one has one slot");
        let augmentation = self.load_into(index, config, epoch, slot)?;
        batch.set_sample(0, index, augmentation);
        batch.keep_jittered_only();
        Ok(batch)
    }

    /// Loads triplet `index` into its place in a batch; returns how it was augmented.
    fn load_into(
        &self,
        index: usize,
        config: &LoaderConfig,
        epoch: u64,
        slot: SampleSlot<'_>,
    ) -> Result<Augmentation, DataError> {
        let triplet = &self.triplets[index];
        let augmentation = if config.augment {
            Augmentation::sample(&mut sample_rng(config.seed, epoch, index))
        } else {
            Augmentation::NONE
        };
        let decoded: Vec<RgbImage> = triplet
            .frames
            .par_iter()
            .map(|path| read_rgb(path))
            .collect::<Result<_, _>>()?;
        let reference = decoded[1].dimensions();
        for (img, path) in decoded.iter().zip(&triplet.frames) {
            if img.dimensions() != reference {
                return Err(DataError::ImageSize {
                    path: path.clone(),
                    found: img.dimensions(),
                    reference: triplet.frames[1].clone(),
                    expected: reference,
                });
            }
        }
        let SampleSlot {
            images,
            images_aug,
            scaled,
            k,
            k_inv,
            identity_noise,
        } = slot;
        fill_standard_normal(
            &mut stream_rng(RngStream::TieBreakNoise, config.seed, epoch, index as u64),
            identity_noise,
        );
        let (h, w) = (config.height, config.width);
        k.copy_from_slice(&self.intrinsics[index].k(w, h));
        k_inv.copy_from_slice(&self.intrinsics[index].k_inv(w, h));
        // Split every array of the sample into its three frames.
        let mut frame_scaled: Vec<Vec<&mut [u8]>> = (0..3).map(|_| Vec::new()).collect();
        for level in scaled {
            let frame_len = level.len() / 3;
            for (frame, chunk) in frame_scaled.iter_mut().zip(level.chunks_mut(frame_len)) {
                frame.push(chunk);
            }
        }
        let frame_len = 3 * h * w;
        decoded
            .into_par_iter()
            .zip(images.par_chunks_mut(frame_len))
            .zip(images_aug.par_chunks_mut(frame_len))
            .zip(frame_scaled)
            .for_each(|(((img, full), augmented), scaled)| {
                write_frame(&img, config, augmentation, full, augmented, scaled)
            });
        Ok(augmentation)
    }
}

/// One frame at every scale into planar `[3, h, w]` values: `full` (flipped if drawn) and
/// scales 1.. (`scaled[0]` is half size) as bytes, `augmented` (also jittered) as floats.
fn write_frame(
    img: &RgbImage,
    config: &LoaderConfig,
    augmentation: Augmentation,
    full: &mut [u8],
    augmented: &mut [f32],
    scaled: Vec<&mut [u8]>,
) {
    let mut level = resize_rgb(img, config.width as u32, config.height as u32);
    if augmentation.flip {
        image::imageops::flip_horizontal_in_place(&mut level);
    }
    write_planar(&level, full);
    write_planar(&level, augmented);
    if let Some(jitter) = augmentation.jitter {
        jitter.apply(augmented);
    }
    // Each scale is resized from the one above it, as Monodepth2's `preprocess` does.
    for (s, out) in (1..config.num_scales).zip(scaled) {
        level = resize_rgb(
            &level,
            (config.width >> s) as u32,
            (config.height >> s) as u32,
        );
        write_planar(&level, out);
    }
}

/// One sample's rows of every array of a batch.
struct SampleSlot<'a> {
    images: &'a mut [u8],
    images_aug: &'a mut [f32],
    scaled: Vec<&'a mut [u8]>,
    k: &'a mut [f32],
    k_inv: &'a mut [f32],
    identity_noise: &'a mut [f32],
}

/// Loader settings; [`Default`] is Monodepth2's 640x192 training setup.
#[derive(Clone, Debug)]
pub struct LoaderConfig {
    /// Input height at scale 0, in pixels.
    pub height: usize,
    /// Input width at scale 0, in pixels.
    pub width: usize,
    /// Samples per batch, for this rank.
    pub batch_size: usize,
    /// Scales 0..num_scales, scale s being `H >> s` x `W >> s`.
    pub num_scales: usize,
    /// Draw flips and colour jitter (training); off for evaluation.
    pub augment: bool,
    /// Seed of the epoch order and of every random draw of a sample.
    pub seed: u64,
    /// This rank, in `0..world_size`: which shard of each epoch it loads.
    pub rank: usize,
    /// Number of ranks the epoch is sharded over.
    pub world_size: usize,
    /// Batches decoded ahead of the consumer.
    pub prefetch: usize,
    /// Drop (and count) samples with unreadable or inconsistent images instead of failing.
    pub skip_bad: bool,
    /// Draws of the auto-mask's tie-break noise with each sample (training): 0 for none, one
    /// that serves every scale, or one per scale.
    pub tie_break_draws: usize,
    /// Which samples this rank visits, in what order.
    pub order: SampleOrder,
    /// Batches of the epoch already trained on, which loading skips (a run resumed from a
    /// checkpoint inside an epoch). Every sample's draws come from its index alone, so the
    /// batches after them are those a full epoch yields there.
    pub first_batch: usize,
}

/// Which samples a rank visits in an epoch, and how they are batched.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum SampleOrder {
    /// Training: every rank shuffles the split with the same (seed, epoch) permutation and
    /// takes an equal shard of full batches, the tail dropped ([`shard`]).
    #[default]
    Shuffled,
    /// Evaluation: the split in order, rank r of w taking samples r, r + w, r + 2w, ...:
    /// every sample exactly once over all ranks, the last batch short if need be.
    InOrder,
}

impl Default for LoaderConfig {
    fn default() -> Self {
        LoaderConfig {
            height: 192,
            width: 640,
            batch_size: 12,
            num_scales: 4,
            augment: true,
            seed: 0,
            rank: 0,
            world_size: 1,
            prefetch: 4,
            skip_bad: false,
            tie_break_draws: 1,
            order: SampleOrder::Shuffled,
            first_batch: 0,
        }
    }
}

impl LoaderConfig {
    /// Checks that the sizes, counts and rank are usable.
    pub fn validate(&self) -> Result<(), DataError> {
        let bad = |m: String| Err(DataError::Config(m));
        if self.num_scales == 0 {
            return bad("num_scales must be at least 1".into());
        }
        let coarsest = self.num_scales - 1;
        if self.height >> coarsest == 0 || self.width >> coarsest == 0 {
            return bad(format!(
                "{}x{} is too small for {} scales",
                self.width, self.height, self.num_scales
            ));
        }
        if self.batch_size == 0 || self.prefetch == 0 {
            return bad("batch_size and prefetch must be at least 1".into());
        }
        if self.world_size == 0 || self.rank >= self.world_size {
            return bad(format!(
                "rank {} is not below world size {}",
                self.rank, self.world_size
            ));
        }
        Ok(())
    }

    /// Image sizes (h, w) of scales 0..num_scales.
    pub fn scale_sizes(&self) -> Vec<(usize, usize)> {
        (0..self.num_scales)
            .map(|s| (self.height >> s, self.width >> s))
            .collect()
    }
}

fn sample_rng(seed: u64, epoch: u64, index: usize) -> ChaCha8Rng {
    stream_rng(RngStream::Augmentation, seed, epoch, index as u64)
}

/// Standard normal draws into `out` (ziggurat: a few nanoseconds a value, which matters at
/// 2 x H x W values a sample).
pub fn fill_standard_normal(rng: &mut impl Rng, out: &mut [f32]) {
    for value in out {
        *value = rng.sample(StandardNormal);
    }
}

/// The samples rank `rank` of `world` visits in `epoch`, in order: every rank shuffles all
/// `num_samples` with the same (seed, epoch) permutation, and takes every `world`-th entry
/// from position `rank` (as PyTorch's `DistributedSampler`), the tail that does not divide
/// evenly dropped so every rank gets `num_samples / world` samples.
pub fn shard(num_samples: usize, seed: u64, epoch: u64, rank: usize, world: usize) -> Vec<usize> {
    assert!(
        rank < world,
        "rank {rank} must be below the world size {world}"
    );
    let mut order: Vec<usize> = (0..num_samples).collect();
    order.shuffle(&mut stream_rng(RngStream::EpochOrder, seed, epoch, 0));
    order
        .into_iter()
        .skip(rank)
        .step_by(world)
        .take(num_samples / world)
        .collect()
}

/// A batch of B samples; frames in the order -1, 0, +1, all arrays row-major.
#[derive(Clone, Debug)]
pub struct Batch {
    /// Index of each sample in the dataset's triplets.
    pub indices: Vec<usize>,
    /// Height at scale 0, in pixels.
    pub height: usize,
    /// Width at scale 0, in pixels.
    pub width: usize,
    /// `[B, 3 frames, 3, H, W]` un-jittered (flipped where drawn), as the decoded bytes: a
    /// quarter of the floats' size to upload, and `v / 255` exactly on the device.
    pub images: Vec<u8>,
    /// `[J, 3 frames, 3, H, W]`: the J samples `jittered` marks, jittered, in order. The
    /// networks' input is these for those samples and `images` for the others (half of them
    /// on average, which so need not travel twice).
    pub images_aug: Vec<f32>,
    /// Whether each sample drew a colour jitter (and so has its rows in `images_aug`).
    pub jittered: Vec<bool>,
    /// `scaled[s - 1]`: `[B, 3 frames, 3, H >> s, W >> s]` un-jittered bytes, for s =
    /// 1..num_scales.
    pub scaled: Vec<Vec<u8>>,
    /// `[B, 4, 4]` intrinsics at H x W.
    pub k: Vec<f32>,
    /// `[B, 4, 4]` inverses of `k`.
    pub k_inv: Vec<f32>,
    /// Whether each sample was flipped.
    pub flipped: Vec<bool>,
    /// `[B, 2 sources, H, W]` standard normal draws for the auto-mask's tie-break noise, drawn
    /// from (seed, epoch, sample) like the augmentation, so that every rank, an accumulating
    /// worker and a resumed run use the same noise; empty when the noise is off.
    pub identity_noise: Vec<f32>,
}

impl Batch {
    /// Number of samples, B.
    pub fn len(&self) -> usize {
        self.indices.len()
    }

    /// Whether the batch has no sample (every one dropped as bad).
    pub fn is_empty(&self) -> bool {
        self.indices.is_empty()
    }

    /// Shape of `images` and `images_aug`.
    pub fn images_shape(&self) -> [usize; 5] {
        [self.len(), 3, 3, self.height, self.width]
    }

    /// A zeroed batch of `n` samples.
    fn with_samples(n: usize, config: &LoaderConfig) -> Self {
        let mut batch = Batch {
            indices: Vec::new(),
            height: config.height,
            width: config.width,
            images: Vec::new(),
            images_aug: Vec::new(),
            scaled: vec![Vec::new(); config.num_scales - 1],
            k: Vec::new(),
            k_inv: Vec::new(),
            flipped: Vec::new(),
            jittered: Vec::new(),
            identity_noise: Vec::new(),
        };
        batch.set_samples(n, config);
        batch
    }

    /// Sizes every array for `n` samples, keeping the allocations (for recycled batches).
    fn set_samples(&mut self, n: usize, config: &LoaderConfig) {
        let frames = 3 * 3;
        self.indices.resize(n, 0);
        self.flipped.resize(n, false);
        self.jittered.resize(n, false);
        self.images
            .resize(n * frames * config.height * config.width, 0);
        self.images_aug.resize(self.images.len(), 0.0);
        for (level, (h, w)) in self.scaled.iter_mut().zip(&config.scale_sizes()[1..]) {
            level.resize(n * frames * h * w, 0);
        }
        self.k.resize(n * 16, 0.0);
        self.k_inv.resize(n * 16, 0.0);
        let noise_len = n * config.tie_break_draws * 2 * config.height * config.width;
        self.identity_noise.resize(noise_len, 0.0);
    }

    /// Whether this (recycled) batch has the arrays `config` produces.
    fn fits(&self, config: &LoaderConfig) -> bool {
        self.height == config.height
            && self.width == config.width
            && self.scaled.len() + 1 == config.num_scales
    }

    /// Every sample's rows of every array, in order.
    fn slots(&mut self) -> Vec<SampleSlot<'_>> {
        fn per_sample<T>(v: &mut [T], n: usize) -> std::slice::ChunksMut<'_, T> {
            let len = v.len() / n;
            v.chunks_mut(len)
        }
        let n = self.len();
        let images = per_sample(&mut self.images, n);
        let images_aug = per_sample(&mut self.images_aug, n);
        let k = per_sample(&mut self.k, n);
        let k_inv = per_sample(&mut self.k_inv, n);
        let identity_noise: Vec<&mut [f32]> = if self.identity_noise.is_empty() {
            (0..n).map(|_| Default::default()).collect()
        } else {
            per_sample(&mut self.identity_noise, n).collect()
        };
        let mut scaled: Vec<Vec<&mut [u8]>> = (0..n).map(|_| Vec::new()).collect();
        for level in self.scaled.iter_mut() {
            for (sample, chunk) in scaled.iter_mut().zip(per_sample(level, n)) {
                sample.push(chunk);
            }
        }
        images
            .into_iter()
            .zip(images_aug)
            .zip(scaled)
            .zip(k.into_iter().zip(k_inv))
            .zip(identity_noise)
            .map(
                |((((images, images_aug), scaled), (k, k_inv)), identity_noise)| SampleSlot {
                    images,
                    images_aug,
                    scaled,
                    k,
                    k_inv,
                    identity_noise,
                },
            )
            .collect()
    }

    /// Keeps only the samples whose `keep` is true, in order.
    fn retain_samples(&mut self, keep: &[bool]) {
        let n = self.len();
        let kept: Vec<usize> = (0..n).filter(|&i| keep[i]).collect();
        compact_rows(&mut self.indices, n, &kept);
        compact_rows(&mut self.flipped, n, &kept);
        compact_rows(&mut self.jittered, n, &kept);
        compact_rows(&mut self.images, n, &kept);
        compact_rows(&mut self.images_aug, n, &kept);
        for level in self.scaled.iter_mut() {
            compact_rows(level, n, &kept);
        }
        compact_rows(&mut self.k, n, &kept);
        compact_rows(&mut self.k_inv, n, &kept);
        compact_rows(&mut self.identity_noise, n, &kept);
    }

    /// Records what sample `position` is and how it was augmented.
    fn set_sample(&mut self, position: usize, index: usize, augmentation: Augmentation) {
        self.indices[position] = index;
        self.flipped[position] = augmentation.flip;
        self.jittered[position] = augmentation.jitter.is_some();
    }

    /// Drops the jittered rows of the samples that drew no jitter (they equal `images`).
    fn keep_jittered_only(&mut self) {
        let n = self.len();
        let jittered: Vec<usize> = (0..n).filter(|&i| self.jittered[i]).collect();
        if n > 0 {
            compact_rows(&mut self.images_aug, n, &jittered);
        }
    }
}

/// Keeps the rows `kept` (in order) of `v`, which holds `n` rows of equal length.
fn compact_rows<T: Copy>(v: &mut Vec<T>, n: usize, kept: &[usize]) {
    let len = v.len() / n;
    for (dst, &src) in kept.iter().enumerate() {
        v.copy_within(src * len..(src + 1) * len, dst * len);
    }
    v.truncate(kept.len() * len);
}

/// One epoch of batches for one rank, decoded ahead by a background thread.
///
/// Without `skip_bad` the first bad sample ends the epoch with its error. With it, bad samples
/// are dropped from their batch (which is then smaller; every rank still yields the same number
/// of batches) and counted in [`EpochLoader::skipped_bad`].
pub struct EpochLoader {
    receiver: Option<Receiver<Result<Batch, DataError>>>,
    recycled: SyncSender<Batch>,
    worker: Option<JoinHandle<()>>,
    skipped_bad: Arc<AtomicUsize>,
    num_batches: usize,
}

impl EpochLoader {
    /// Starts decoding this rank's shard of `dataset` for `epoch`; fails if `config` is invalid or
    /// the thread cannot start.
    pub fn new(
        dataset: Arc<TripletDataset>,
        config: LoaderConfig,
        epoch: u64,
    ) -> Result<Self, DataError> {
        config.validate()?;
        let (rank, world) = (config.rank, config.world_size);
        let order: Vec<usize> = match config.order {
            SampleOrder::Shuffled => shard(dataset.len(), config.seed, epoch, rank, world),
            SampleOrder::InOrder => (rank..dataset.len()).step_by(world).collect(),
        };
        let num_batches = match config.order {
            SampleOrder::Shuffled => order.len() / config.batch_size,
            SampleOrder::InOrder => order.len().div_ceil(config.batch_size),
        };
        if config.first_batch > num_batches {
            return Err(DataError::Config(format!(
                "cannot start at batch {} of an epoch of {num_batches}",
                config.first_batch + 1
            )));
        }
        let first_batch = config.first_batch;
        let (sender, receiver) = sync_channel(config.prefetch);
        // Every batch in flight can come back: the queue, the one being filled, the consumer's.
        let (recycled, recycled_rx) = sync_channel::<Batch>(config.prefetch + 2);
        let skipped_bad = Arc::new(AtomicUsize::new(0));
        let skipped = Arc::clone(&skipped_bad);
        let worker = std::thread::Builder::new()
            .name("monodist-loader".into())
            .spawn(move || {
                let batches = order.chunks(config.batch_size).take(num_batches);
                for indices in batches.skip(first_batch) {
                    let buffers = recycled_rx.try_recv().ok().filter(|b| b.fits(&config));
                    let message = load_batch(&dataset, indices, &config, epoch, buffers, &skipped);
                    let stop = message.is_err();
                    // A closed channel means the consumer is gone: stop decoding.
                    if sender.send(message).is_err() || stop {
                        return;
                    }
                }
            })
            .map_err(|e| DataError::Config(format!("cannot start the loader thread: {e}")))?;
        Ok(EpochLoader {
            receiver: Some(receiver),
            recycled,
            worker: Some(worker),
            skipped_bad,
            num_batches: num_batches - first_batch,
        })
    }

    /// Batches this loader yields, those before `first_batch` not counted (fewer if it ends
    /// on an error).
    pub fn num_batches(&self) -> usize {
        self.num_batches
    }

    /// Samples dropped so far for bad images (with `skip_bad`).
    pub fn skipped_bad(&self) -> usize {
        self.skipped_bad.load(Ordering::Relaxed)
    }

    /// Hands a consumed batch back so its buffers are refilled instead of freshly allocated:
    /// optional, but it saves the page faults of ~10 MB a triplet at 1024 x 320.
    pub fn recycle(&self, batch: Batch) {
        // A full queue means enough buffers are in circulation; this one is simply freed.
        let _ = self.recycled.try_send(batch);
    }
}

/// Loads the samples `indices` in parallel into `buffers` (or a new batch). With `skip_bad`,
/// failed samples are dropped and counted; otherwise the first failure is the result.
fn load_batch(
    dataset: &TripletDataset,
    indices: &[usize],
    config: &LoaderConfig,
    epoch: u64,
    buffers: Option<Batch>,
    skipped: &AtomicUsize,
) -> Result<Batch, DataError> {
    let mut batch = match buffers {
        Some(mut batch) => {
            batch.set_samples(indices.len(), config);
            batch
        }
        None => Batch::with_samples(indices.len(), config),
    };
    let results: Vec<Result<Augmentation, DataError>> = batch
        .slots()
        .into_par_iter()
        .zip(indices.par_iter())
        .map(|(slot, &i)| dataset.load_into(i, config, epoch, slot))
        .collect();
    let mut keep = Vec::with_capacity(results.len());
    for (position, result) in results.into_iter().enumerate() {
        match result {
            Ok(augmentation) => {
                batch.set_sample(position, indices[position], augmentation);
                keep.push(true);
            }
            Err(_) if config.skip_bad => {
                skipped.fetch_add(1, Ordering::Relaxed);
                keep.push(false);
            }
            Err(e) => return Err(e),
        }
    }
    if keep.contains(&false) {
        batch.retain_samples(&keep);
    }
    batch.keep_jittered_only();
    Ok(batch)
}

impl Iterator for EpochLoader {
    type Item = Result<Batch, DataError>;

    fn next(&mut self) -> Option<Self::Item> {
        self.receiver.as_ref()?.recv().ok()
    }
}

impl Drop for EpochLoader {
    fn drop(&mut self) {
        // Closing the channel first lets a worker blocked on a full channel exit.
        self.receiver.take();
        if let Some(worker) = self.worker.take() {
            let _ = worker.join();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shards_partition_a_permutation() {
        for (n, world) in [(10, 1), (10, 3), (17, 4), (3, 4)] {
            let shards: Vec<Vec<usize>> = (0..world).map(|r| shard(n, 7, 2, r, world)).collect();
            let mut all: Vec<usize> = shards.concat();
            assert!(shards.iter().all(|s| s.len() == n / world));
            all.sort_unstable();
            all.dedup();
            assert_eq!(all.len(), (n / world) * world, "no sample twice");
            assert!(all.iter().all(|&i| i < n));
        }
        assert_eq!(shard(50, 1, 0, 0, 1), shard(50, 1, 0, 0, 1));
        assert_ne!(
            shard(50, 1, 0, 0, 1),
            shard(50, 1, 1, 0, 1),
            "epochs reshuffle"
        );
        assert_ne!(
            shard(50, 1, 0, 0, 1),
            shard(50, 2, 0, 0, 1),
            "seeds reshuffle"
        );
    }

    #[test]
    fn config_validation() {
        assert!(LoaderConfig::default().validate().is_ok());
        let tiny = LoaderConfig {
            height: 4,
            ..LoaderConfig::default()
        };
        assert!(
            tiny.validate()
                .unwrap_err()
                .to_string()
                .contains("too small")
        );
        let rank = LoaderConfig {
            rank: 2,
            world_size: 2,
            ..LoaderConfig::default()
        };
        assert!(rank.validate().is_err());
        assert_eq!(
            LoaderConfig::default().scale_sizes(),
            vec![(192, 640), (96, 320), (48, 160), (24, 80)]
        );
    }
}
