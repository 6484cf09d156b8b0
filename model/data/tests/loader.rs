//! The training loader: determinism, documented shapes, flips and sharding.

mod common;

use common::*;
use data::loader::{DatasetOptions, LoaderConfig, SampleOrder, shard};

#[test]
fn loader_is_deterministic_and_shapes_are_as_documented() {
    let data = open(&split("train"), dataset(), DatasetOptions::default());
    let config = loader_config();
    let first = collect_epoch(&data, &config, 0);
    let second = collect_epoch(&data, &config, 0);
    assert_eq!(first.len(), data.len() / 2);
    for (a, b) in first.iter().zip(&second) {
        assert_eq!(a.indices, b.indices);
        assert_eq!(a.flipped, b.flipped);
        assert_eq!(a.images, b.images);
        assert_eq!(a.images_aug, b.images_aug);
        assert_eq!(a.identity_noise, b.identity_noise);
    }
    let batch = &first[0];
    assert_eq!(batch.identity_noise.len(), 2 * 2 * 32 * 96);
    let noise = &batch.identity_noise;
    let mean = noise.iter().sum::<f32>() / noise.len() as f32;
    let var = noise.iter().map(|v| (v - mean).powi(2)).sum::<f32>() / noise.len() as f32;
    assert!(
        mean.abs() < 0.05 && (var - 1.0).abs() < 0.05,
        "noise mean {mean}, variance {var}"
    );
    assert_eq!(batch.images_shape(), [2, 3, 3, 32, 96]);
    assert_eq!(batch.images.len(), 2 * 3 * 3 * 32 * 96);
    assert_eq!(batch.scaled.len(), 3);
    assert_eq!(batch.scaled[2].len(), 2 * 3 * 3 * 4 * 12);
    assert_eq!(batch.k.len(), 32);
    assert_eq!(batch.k[0], (0.58f64 * 96.0) as f32);
    let jittered = batch.jittered.iter().filter(|&&j| j).count();
    assert_eq!(batch.images_aug.len(), jittered * 3 * 3 * 32 * 96);
    assert!(batch.images_aug.iter().all(|v| (0.0..=1.0).contains(v)));
    let other_epoch = collect_epoch(&data, &config, 1);
    let order = |batches: &[data::loader::Batch]| {
        batches
            .iter()
            .flat_map(|b| b.indices.clone())
            .collect::<Vec<_>>()
    };
    assert_ne!(order(&first), order(&other_epoch), "epochs reshuffle");
    // Augmentation draws both outcomes over a few epochs, and a jittered sample's input is
    // not its loss target.
    let all: Vec<_> = (0..4)
        .flat_map(|e| collect_epoch(&data, &config, e))
        .collect();
    let some = |of: fn(&data::loader::Batch) -> &Vec<bool>, value: bool| {
        all.iter().any(|b| of(b).contains(&value))
    };
    assert!(some(|b| &b.flipped, true) && some(|b| &b.flipped, false));
    assert!(some(|b| &b.jittered, true) && some(|b| &b.jittered, false));
    let sample = 3 * 3 * 32 * 96;
    let batch = all
        .iter()
        .find(|b| b.jittered[0])
        .expect("a jittered first sample");
    let target: Vec<f32> = batch.images[..sample]
        .iter()
        .map(|&v| f32::from(v) / 255.0)
        .collect();
    assert_ne!(batch.images_aug[..sample], target[..]);
    // Un-augmented, the network input is the loss target: no jittered rows travel.
    let plain = LoaderConfig {
        augment: false,
        ..config
    };
    assert!(collect_epoch(&data, &plain, 0).iter().all(|b| {
        b.images_aug.is_empty() && !b.jittered.contains(&true) && !b.flipped.contains(&true)
    }));
}

#[test]
fn flip_mirrors_the_images() {
    let data = open(&split("train"), dataset(), DatasetOptions::default());
    let config = LoaderConfig {
        augment: false,
        ..loader_config()
    };
    let plain = data.load_sample(0, &config, 0).unwrap();
    // Find an epoch whose draw flips sample 0 without jitter.
    let augmented = LoaderConfig {
        augment: true,
        ..config.clone()
    };
    let flipped = (0..64)
        .map(|epoch| data.load_sample(0, &augmented, epoch).unwrap())
        .find(|s| s.flipped[0])
        .expect("a flip in 64 draws");
    let (h, w) = (config.height, config.width);
    for plane in 0..9 {
        for y in 0..h {
            for x in 0..w {
                let a = plain.images[plane * h * w + y * w + x];
                let b = flipped.images[plane * h * w + y * w + (w - 1 - x)];
                assert!(a.abs_diff(b) <= 1, "plane {plane} ({x}, {y}): {a} vs {b}");
            }
        }
    }
    assert_eq!(plain.k, flipped.k, "a flip keeps K, as in Monodepth2");
}

#[test]
fn shards_cover_every_triplet_once() {
    let data = open(&split("train"), dataset(), DatasetOptions::default());
    let world = 2;
    let config = LoaderConfig {
        batch_size: 1,
        ..loader_config()
    };
    let mut seen: Vec<usize> = Vec::new();
    for rank in 0..world {
        let rank_config = LoaderConfig {
            rank,
            world_size: world,
            ..config.clone()
        };
        let indices: Vec<usize> = collect_epoch(&data, &rank_config, 3)
            .iter()
            .flat_map(|b| b.indices.clone())
            .collect();
        assert_eq!(indices, shard(data.len(), config.seed, 3, rank, world));
        assert_eq!(indices.len(), data.len() / world);
        seen.extend(indices);
    }
    let mut unique = seen.clone();
    unique.sort_unstable();
    unique.dedup();
    assert_eq!(unique.len(), seen.len(), "no triplet on two ranks");
    assert_eq!(seen.len(), data.len() / world * world);
    // A larger world still covers a permutation once per epoch.
    for world in [3, 4] {
        let mut all: Vec<usize> = (0..world)
            .flat_map(|r| shard(1000, 9, 0, r, world))
            .collect();
        all.sort_unstable();
        all.dedup();
        assert_eq!(all.len(), 1000 / world * world);
    }
}

/// Evaluation visits every sample once, in split order, over uneven shards with a short last
/// batch, the same in every epoch.
#[test]
fn in_order_shards_visit_every_sample_once_in_split_order() {
    let data = open(&split("train"), dataset(), DatasetOptions::default());
    // Shards of uneven size.
    let world = (3..).find(|w| !data.len().is_multiple_of(*w)).unwrap();
    let config = LoaderConfig {
        batch_size: 2,
        augment: false,
        order: SampleOrder::InOrder,
        ..loader_config()
    };
    let mut seen = Vec::new();
    for rank in 0..world {
        let rank_config = LoaderConfig {
            rank,
            world_size: world,
            ..config.clone()
        };
        let batches = collect_epoch(&data, &rank_config, 1);
        let indices: Vec<usize> = batches.iter().flat_map(|b| b.indices.clone()).collect();
        let expected: Vec<usize> = (rank..data.len()).step_by(world).collect();
        assert_eq!(indices, expected, "rank {rank}");
        assert_eq!(batches.len(), expected.len().div_ceil(2));
        let other_epoch = collect_epoch(&data, &rank_config, 4);
        assert_eq!(other_epoch[0].images, batches[0].images);
        seen.extend(indices);
    }
    seen.sort_unstable();
    assert_eq!(seen, (0..data.len()).collect::<Vec<_>>());
}

#[test]
fn a_loader_started_inside_an_epoch_yields_the_rest_of_it_exactly() {
    let data = open(&split("train"), dataset(), DatasetOptions::default());
    let config = LoaderConfig {
        batch_size: 1,
        ..loader_config()
    };
    let whole = collect_epoch(&data, &config, 2);
    assert!(whole.len() >= 3, "a few batches to skip");
    let first_batch = 2;
    let rest = collect_epoch(
        &data,
        &LoaderConfig {
            first_batch,
            ..config.clone()
        },
        2,
    );
    assert_eq!(rest.len(), whole.len() - first_batch);
    for (a, b) in whole[first_batch..].iter().zip(&rest) {
        assert_eq!(a.indices, b.indices);
        assert_eq!(a.images_aug, b.images_aug);
        assert_eq!(a.flipped, b.flipped);
        assert_eq!(a.identity_noise, b.identity_noise);
    }
    let beyond = LoaderConfig {
        first_batch: whole.len() + 1,
        ..config
    };
    let refused = data::loader::EpochLoader::new(data, beyond, 2);
    let message = refused.err().expect("past the epoch's end").to_string();
    assert!(message.contains("cannot start at batch"), "{message}");
}
