//! The training step on CPU: it learns, micro-batch accumulation equals separate replicas, and
//! state round-trips through its blobs.

use burn::backend::Autodiff;
use config::weights_folder::WeightsFolder;
use config::{Decoder, MaskKind, Precision, TeacherWeights, TrainConfig};
use data::loader::Batch;
use model::backend::Cpu;
use model::train::{Replica, to_host};
use model::weights::{NamedTensors, decode_named, encode_safetensors, monodepth2_key};
use std::collections::BTreeMap;

type B = Autodiff<Cpu>;

const H: usize = 64;
const W: usize = 96;

fn random_batch(seed: u64, n: usize) -> Batch {
    model::bench::random_batch(seed, n, H, W)
}

fn tiny_config() -> TrainConfig {
    let mut config = TrainConfig::paper("unused".into(), "unused".into());
    config.height = H;
    config.width = W;
    config.batch_size = 2;
    config
}

#[test]
fn twenty_adamw_steps_overfit_one_triplet() {
    let mut config = tiny_config();
    config.optimizer.lr = 2e-4;
    let mut replica = Replica::<B>::new(&config, &Default::default()).unwrap();
    let batch = random_batch(1, 2);
    let mut losses = Vec::new();
    for _ in 0..20 {
        let (terms, grads) = replica.gradients(vec![batch.clone()], 0);
        let terms = terms.read();
        replica.apply(grads, 0);
        losses.push(terms.total);
    }
    let (first, last) = (losses[0], *losses.last().unwrap());
    println!("loss {first:.4} -> {last:.4}: {losses:?}");
    assert!(last < 0.5 * first, "loss went from {first} to {last}");
}

/// Two micro-batches accumulated on one replica give the mean loss, gradient and BatchNorm
/// statistics of two replicas with one each, from the same state (and teacher, from epoch 1).
fn accumulation_equals_two_replicas(config: &TrainConfig, epoch: usize) {
    let device = Default::default();
    let a = random_batch(2, 2);
    // Its own samples: a batch's drop-path draws follow its first sample.
    let b = Batch {
        indices: vec![2, 3],
        ..random_batch(3, 2)
    };

    let mut single = Replica::<B>::new(config, &device).unwrap();
    let state = single.state_bytes();
    if epoch > 0 {
        single.load_teacher_bytes(&state).unwrap();
    }
    let (accumulated_terms, accumulated) = single.gradients(vec![a.clone(), b.clone()], epoch);
    let accumulated_terms = accumulated_terms.read();

    let mut grads = Vec::new();
    let mut stats = Vec::new();
    let mut totals = Vec::new();
    for batch in [a, b] {
        let mut replica = Replica::<B>::new(config, &device).unwrap();
        replica.load_state_bytes(&state).unwrap();
        if epoch > 0 {
            replica.load_teacher_bytes(&state).unwrap();
        }
        let (terms, grad) = replica.gradients(vec![batch], epoch);
        grads.push(to_host(grad));
        totals.push(terms.read().total);
        stats.push(replica.running_stats_host());
    }
    let mean_total = (totals[0] + totals[1]) / 2.0;
    assert!(
        (accumulated_terms.total - mean_total).abs() <= 1e-6 * mean_total.abs(),
        "accumulated loss {} against the micro-batches' mean {mean_total}",
        accumulated_terms.total
    );
    if epoch == 0 {
        assert_eq!(
            accumulated_terms.mask_kept, 1.0,
            "no teacher: every pixel kept"
        );
    }
    let mean = |x: &[Vec<f32>]| -> Vec<f32> {
        x[0].iter().zip(&x[1]).map(|(p, q)| (p + q) / 2.0).collect()
    };
    let grad_error = relative_error(&to_host(accumulated), &mean(&grads));
    let stats_error = relative_error(&single.running_stats_host(), &mean(&stats));
    println!("gradient relative error {grad_error:.2e}, BatchNorm statistics {stats_error:.2e}");
    assert!(
        grads.iter().all(|g| g.iter().any(|v| *v != 0.0)),
        "a replica got no gradient"
    );
    assert!(grad_error < 1e-6);
    assert!(stats_error < 1e-6);
}

#[test]
fn accumulating_two_micro_batches_equals_two_replicas() {
    accumulation_equals_two_replicas(&tiny_config(), 0);
}

/// The authors' step with a teacher and drop path on an MPViT: each batch drops the same
/// blocks, in the student and in their train-mode teacher, wherever it runs; and drop path
/// does change the step.
#[test]
fn accumulation_equals_two_replicas_in_the_authors_step_with_drop_path() {
    let mut config = tiny_config();
    config.model.encoder = Some(config::Encoder::MpvitTiny);
    config.model.drop_path = 0.2;
    config.method.set_variant(config::Variant::Authors);
    accumulation_equals_two_replicas(&config, 1);

    let gradient = |config: &TrainConfig, state: &[u8]| {
        let mut replica = Replica::<B>::new(config, &Default::default()).unwrap();
        replica.load_state_bytes(state).unwrap();
        to_host(replica.gradients(vec![random_batch(4, 2)], 0).1)
    };
    let state = Replica::<B>::new(&config, &Default::default())
        .unwrap()
        .state_bytes();
    let dropping = gradient(&config, &state);
    assert_eq!(
        dropping,
        gradient(&config, &state),
        "the same batch drops the same blocks"
    );
    // How far apart they are depends on the random initial weights (a dropped branch of
    // small weights moves the gradient little): only that they differ is certain.
    config.model.drop_path = 0.0;
    assert_ne!(
        dropping,
        gradient(&config, &state),
        "drop path changes nothing"
    );
}

#[test]
fn state_and_optimizer_round_trip_through_bytes() {
    let config = tiny_config();
    let device = Default::default();
    let mut trained = Replica::<B>::new(&config, &device).unwrap();
    let (_, grads) = trained.gradients(vec![random_batch(4, 2)], 0);
    trained.apply(grads, 0);

    let mut copy = Replica::<B>::new(&config, &device).unwrap();
    // A step of its own first: loading must replace everything that step left behind.
    let (_, grads) = copy.gradients(vec![random_batch(6, 2)], 0);
    copy.apply(grads, 0);
    assert_ne!(copy.weights_hash(), trained.weights_hash());
    copy.load_state_bytes(&trained.state_bytes()).unwrap();
    copy.load_optimizer_bytes(&trained.optimizer_bytes())
        .unwrap();
    assert_eq!(copy.weights_hash(), trained.weights_hash());

    // The same next step on both gives the same weights: nothing was lost.
    let batch = random_batch(5, 2);
    for replica in [&mut trained, &mut copy] {
        let (_, g) = replica.gradients(vec![batch.clone()], 0);
        replica.apply(g, 0);
    }
    assert_eq!(copy.weights_hash(), trained.weights_hash());
}

/// The tie-break noise travels with the batch: on a static scene (sources equal to the
/// target) the auto-mask picks the identity terms, so the noise moves the loss; and a batch
/// gives the same loss and gradient whatever ran before, as a resumed run needs.
#[test]
fn tie_break_noise_comes_with_the_batch() {
    let mut replica = Replica::<B>::new(&tiny_config(), &Default::default()).unwrap();
    let mut batch = random_batch(7, 2);
    let frame = 3 * H * W;
    for sample in batch.images.chunks_mut(3 * frame) {
        let (prev, rest) = sample.split_at_mut(frame);
        let (target, next) = rest.split_at_mut(frame);
        prev.copy_from_slice(target);
        next.copy_from_slice(target);
    }
    let state = replica.state_bytes();
    let (noisy, grads) = replica.gradients(vec![batch.clone()], 0);
    let noisy = noisy.read();
    replica.gradients(vec![random_batch(8, 2)], 0);
    replica.load_state_bytes(&state).unwrap();
    let (again, regrads) = replica.gradients(vec![batch.clone()], 0);
    let again = again.read();
    assert_eq!(noisy.total.to_bits(), again.total.to_bits());
    assert_eq!(to_host(grads), to_host(regrads));

    batch.identity_noise.clear();
    replica.load_state_bytes(&state).unwrap();
    let quiet = replica.gradients(vec![batch], 0).0.read();
    println!("with noise {noisy:?}, without {quiet:?}");
    assert!(
        noisy.photometric < quiet.photometric,
        "{noisy:?} vs {quiet:?}"
    );
}

#[test]
fn distillation_uses_the_teacher_from_the_second_epoch() {
    let config = tiny_config();
    let device = Default::default();
    let mut replica = Replica::<B>::new(&config, &device).unwrap();
    let batch = random_batch(6, 2);
    let epoch0 = replica.gradients(vec![batch.clone()], 0).0.read();
    assert_eq!(epoch0.distillation, 0.0);
    // A teacher that differs from the student: a step later.
    let snapshot = replica.state_bytes();
    let (_, g) = replica.gradients(vec![batch.clone()], 0);
    replica.apply(g, 0);
    replica.load_teacher_bytes(&snapshot).unwrap();
    let epoch1 = replica.gradients(vec![batch.clone()], 1).0.read();
    println!("{epoch1:?}");
    assert!(epoch1.distillation > 0.0, "{epoch1:?}");
    assert!(
        epoch1.mask_kept > 0.0 && epoch1.mask_kept <= 1.0,
        "{epoch1:?}"
    );
    let parts = epoch1.photometric + epoch1.smoothness + 0.1 * epoch1.distillation;
    assert!((epoch1.total - parts).abs() < 1e-5, "{epoch1:?}");
}

#[test]
fn a_half_precision_teacher_gives_the_same_targets_within_f16_rounding() {
    let batch = random_batch(6, 2);
    let mut replica = Replica::<B>::new(&tiny_config(), &Default::default()).unwrap();
    let teacher = replica.state_bytes();
    let (_, g) = replica.gradients(vec![batch.clone()], 0);
    replica.apply(g, 0);
    let student = replica.state_bytes();
    // Both replicas load the same student and teacher: initialisation draws from a generator
    // that the tests running beside this one share.
    let terms = |precision| {
        let mut config = tiny_config();
        config.method.teacher_precision = Some(precision);
        let mut replica = Replica::<B>::new(&config, &Default::default()).unwrap();
        replica.load_state_bytes(&student).unwrap();
        replica.load_teacher_bytes(&teacher).unwrap();
        replica.gradients(vec![batch.clone()], 1).0.read()
    };
    let (single, half) = (terms(Precision::F32), terms(Precision::F16));
    println!("f32 {single:?}\nf16 {half:?}");
    assert!(single.distillation > 0.0);
    let relative = (half.distillation - single.distillation).abs() / single.distillation;
    assert!(relative < 1e-2, "distillation differs by {relative}");
    assert!((half.mask_kept - single.mask_kept).abs() < 1e-2);
    assert_eq!(half.photometric, single.photometric);
}

#[test]
fn non_finite_and_wrongly_sized_gradients_are_refused() {
    let replica = Replica::<B>::new(&tiny_config(), &Default::default()).unwrap();
    let n = replica.num_params();
    let err = replica
        .gradient_from_host(&vec![0.0; n - 1])
        .unwrap_err()
        .to_string();
    assert!(
        err.contains(&format!("{}", n - 1)) && err.contains(&n.to_string()),
        "{err}"
    );
    let mut bad = vec![0.0; n];
    bad[17] = f32::NAN;
    let err = replica.gradient_from_host(&bad).unwrap_err().to_string();
    assert!(err.contains("non-finite") && err.contains("17"), "{err}");
}

fn relative_error(a: &[f32], b: &[f32]) -> f64 {
    let diff: f64 = a
        .iter()
        .zip(b)
        .map(|(x, y)| (*x as f64 - *y as f64).powi(2))
        .sum();
    let norm: f64 = b.iter().map(|y| (*y as f64).powi(2)).sum();
    (diff / norm.max(1e-30)).sqrt()
}

#[test]
fn the_phase_profile_follows_the_real_step() {
    let names = |config: &TrainConfig| -> Vec<&'static str> {
        model::bench::profile_phases::<B>(config, &Default::default(), 1)
            .unwrap()
            .into_iter()
            .map(|time| time.phase)
            .collect()
    };
    let student = ["upload", "depth forward", "pose forward"];
    let end = ["backward", "flatten gradients", "AdamW"];
    let paper = tiny_config();
    let teacher = ["teacher depth", "teacher pose", "multiview check"];
    let losses = ["loss forward", "distillation loss"];
    assert_eq!(
        names(&paper),
        [&student[..], &teacher, &losses, &end].concat()
    );
    let mut student_pose = tiny_config();
    student_pose.method.teacher_pose = false;
    assert!(!names(&student_pose).contains(&"teacher pose"));
    // Without a mask from the check, the teacher runs on the target alone.
    for mask in [MaskKind::None, MaskKind::Auto] {
        let mut unchecked = tiny_config();
        unchecked.method.mask = mask;
        let phases = names(&unchecked);
        assert!(
            !phases.contains(&"teacher pose") && !phases.contains(&"multiview check"),
            "{mask:?}: {phases:?}"
        );
    }
    let baseline = TrainConfig {
        method: TrainConfig::baseline("-".into(), "-".into()).method,
        ..tiny_config()
    };
    assert_eq!(
        names(&baseline),
        [&student[..], &["loss forward"], &end].concat()
    );
}

/// Monodepth2's loss options move the loss the way its code does, from the same weights.
#[test]
fn monodepth2_loss_options_change_the_terms_as_monodepth2s() {
    let batch = random_batch(8, 2);
    // Tests run side by side and the backend's seed is global: the weights travel as bytes.
    let weights = Replica::<B>::new(&tiny_config(), &Default::default())
        .unwrap()
        .state_bytes();
    let terms = |edit: &dyn Fn(&mut TrainConfig)| {
        let mut config = tiny_config();
        config.tie_break_noise = false;
        edit(&mut config);
        let mut replica = Replica::<B>::new(&config, &Default::default()).unwrap();
        replica.load_state_bytes(&weights).unwrap();
        replica.gradients(vec![batch.clone()], 0).0.read()
    };
    let default = terms(&|_| {});
    assert!(default.smoothness > 0.0, "{default:?}");
    assert!((default.total - default.photometric - default.smoothness).abs() < 1e-6);
    // The auto-mask's minimum runs over more candidates; the mean is above the minimum.
    let unmasked = terms(&|c| c.loss.automasking = false);
    assert!(unmasked.photometric > default.photometric, "{unmasked:?}");
    let averaged = terms(&|c| c.loss.avg_reprojection = true);
    assert!(averaged.photometric > default.photometric, "{averaged:?}");
    let unsmoothed = terms(&|c| c.loss.disparity_smoothness = 0.0);
    assert_eq!(unsmoothed.smoothness, 0.0);
    assert_eq!(unsmoothed.photometric, default.photometric);
    let l1 = terms(&|c| c.loss.ssim = false);
    assert_ne!(l1.photometric, default.photometric);
    // Scale 0 alone: the other scales drop out, and the smoothness scales with its weight.
    let full_resolution = terms(&|c| c.loss.scales = vec![0]);
    assert_ne!(full_resolution.photometric, default.photometric);
    let doubled = terms(&|c| {
        c.loss.scales = vec![0];
        c.loss.disparity_smoothness *= 2.0;
    });
    let ratio = doubled.smoothness / full_resolution.smoothness;
    assert!((ratio - 2.0).abs() < 1e-5, "{ratio}");
    let range = terms(&|c| c.loss.max_depth = 50.0);
    assert_ne!(range.photometric, default.photometric);
}

/// Why a replica refuses `config`.
fn refusal(config: &TrainConfig) -> String {
    let refused = Replica::<B>::new(config, &Default::default()).err();
    refused.expect("the replica refuses").to_string()
}

#[test]
fn a_replica_refuses_loss_options_that_make_no_loss() {
    let mut config = tiny_config();
    config.loss.scales = vec![1, 4];
    let err = refusal(&config);
    assert!(err.contains("4 is not a decoder scale"), "{err}");
}

/// Validation runs the student in eval mode: the same weights give the same figures, and the
/// disparities are one scale-0 map per sample.
#[test]
fn validation_gives_the_loss_and_one_disparity_map_per_sample() {
    use burn::module::AutodiffModule;
    let mut config = tiny_config();
    config.tie_break_noise = false;
    let mut batch = random_batch(9, 2);
    batch.identity_noise.clear();
    let replica = Replica::<B>::new(&config, &Default::default()).unwrap();
    let networks = replica.student().valid();
    let device = Default::default();
    let first = model::validation::validate(&networks, &batch, &config, &device);
    assert_eq!(first.disparities.len(), 2 * H * W);
    assert!(first.disparities.iter().all(|d| (0.0..=1.0).contains(d)));
    assert!(
        first.photometric > 0.0 && first.smoothness > 0.0,
        "{first:?}"
    );
    assert_eq!(
        first,
        model::validation::validate(&networks, &batch, &config, &device)
    );
}

/// A checkpoint folder as the coordinator writes it (weights and configuration; the rest is
/// the coordinator's), of `replica`.
fn write_checkpoint(dir: &std::path::Path, replica: &Replica<B>) {
    std::fs::write(dir.join("weights.safetensors"), replica.state_bytes()).unwrap();
    let config = serde_json::to_string(&replica.config).unwrap();
    std::fs::write(dir.join("config.json"), config).unwrap();
}

/// A replica one step away from its initial weights (on the batch of `seed`), written to `dir`
/// as a checkpoint.
fn trained_checkpoint(dir: &std::path::Path, seed: u64) -> Replica<B> {
    let mut trained = Replica::<B>::new(&tiny_config(), &Default::default()).unwrap();
    let (_, grads) = trained.gradients(vec![random_batch(seed, 2)], 0);
    trained.apply(grads, 0);
    write_checkpoint(dir, &trained);
    trained
}

/// `--load-weights` from a checkpoint folder: the replica starts from its weights exactly,
/// whatever its own seed would have given.
#[test]
fn a_replica_told_to_load_a_checkpoint_starts_from_its_weights() {
    let device = Default::default();
    let folder = tempfile::tempdir().unwrap();
    let trained = trained_checkpoint(folder.path(), 7);
    // The optimizer state beside it is named, not read.
    std::fs::write(folder.path().join("optimizer.safetensors"), b"unread").unwrap();

    let mut config = tiny_config();
    config.seed = 5;
    let fresh = Replica::<B>::new(&config, &device).unwrap();
    config.load_weights = Some(folder.path().into());
    let fine_tuned = Replica::<B>::new(&config, &device).unwrap();
    assert_ne!(fresh.weights_hash(), trained.weights_hash());
    assert_eq!(fine_tuned.weights_hash(), trained.weights_hash());
    let opened = WeightsFolder::open(folder.path()).unwrap();
    assert_eq!(
        opened.unused_optimizer(),
        Some(folder.path().join("optimizer.safetensors"))
    );
}

/// `--teacher-weights`: the teacher is the folder's networks from the first epoch on, the
/// same as a teacher loaded from their bytes, and a folder changed since it was recorded is
/// refused.
#[test]
fn a_frozen_teacher_teaches_from_the_first_epoch_and_must_not_change() {
    let device = Default::default();
    let folder = tempfile::tempdir().unwrap();
    let trained = trained_checkpoint(folder.path(), 8);
    let mut config = tiny_config();
    config.method.teacher_weights = Some(TeacherWeights::record(folder.path()).unwrap());
    let mut frozen = Replica::<B>::new(&config, &device).unwrap();
    // The same student (burn's seed is global: tests beside this one draw from it too).
    let mut reference = Replica::<B>::new(&tiny_config(), &device).unwrap();
    reference.load_state_bytes(&frozen.state_bytes()).unwrap();
    reference
        .load_teacher_bytes(&trained.state_bytes())
        .unwrap();
    let batch = random_batch(9, 2);
    let taught = frozen.gradients(vec![batch.clone()], 0).0.read();
    assert!(taught.distillation > 0.0, "{taught:?}");
    // The same student and teacher as the reference's second epoch: the same terms.
    let expected = reference.gradients(vec![batch], 1).0.read();
    assert_eq!(taught, expected);

    std::fs::write(
        folder.path().join("weights.safetensors"),
        trained.optimizer_bytes(),
    )
    .unwrap();
    let refused = Replica::<B>::new(&config, &device)
        .err()
        .expect("a refusal");
    assert!(
        refused.to_string().contains("changed since the run began"),
        "{refused}"
    );
}

/// A checkpoint of other networks is refused, naming both architectures.
#[test]
fn a_checkpoint_of_another_architecture_is_refused_naming_both() {
    let device = Default::default();
    let folder = tempfile::tempdir().unwrap();
    write_checkpoint(
        folder.path(),
        &Replica::<B>::new(&tiny_config(), &device).unwrap(),
    );
    let mut config = tiny_config();
    config.model.decoder = Decoder::Monodepth2;
    config.load_weights = Some(folder.path().into());
    let Err(err) = Replica::<B>::new(&config, &device) else {
        panic!("a checkpoint of the HR decoder loaded into Monodepth2's");
    };
    assert_eq!(
        err.to_string(),
        format!(
            "{} holds a resnet18 encoder, hr decoder with offset refinement, ResNet18 pose \
             network; this run trains a resnet18 encoder, monodepth2 decoder with offset \
             refinement, ResNet18 pose network",
            folder.path().display()
        )
    );
}

/// This project's parameter name in Monodepth2's (the file prefix, then its state dict key):
/// the inverse of `monodepth2_key`.
fn monodepth2_name(ours: &str) -> String {
    let resnet = |rest: &str| {
        rest.replace("downsample.conv.", "downsample.0.")
            .replace("downsample.bn.", "downsample.1.")
    };
    let numbered = |rest: &str, offset: usize| {
        let (index, tail) = rest.split_once('.').unwrap();
        format!("{}.{tail}", index.parse::<usize>().unwrap() + offset)
    };
    if let Some(rest) = ours.strip_prefix("depth.encoder.") {
        format!("encoder.encoder.{}", resnet(rest))
    } else if let Some(rest) = ours.strip_prefix("pose.encoder.") {
        format!("pose_encoder.encoder.{}", resnet(rest))
    } else if let Some(rest) = ours.strip_prefix("depth.decoder.upconvs.") {
        format!("depth.decoder.{}", numbered(rest, 0))
    } else if let Some(rest) = ours.strip_prefix("depth.decoder.dispconvs.") {
        format!("depth.decoder.{}", numbered(rest, 10))
    } else {
        let rest = ours.strip_prefix("pose.decoder.").unwrap();
        let (layer, tail) = rest.split_once('.').unwrap();
        let index = ["squeeze", "pose0", "pose1", "pose2"]
            .iter()
            .position(|name| *name == layer)
            .unwrap();
        format!("pose.net.{index}.{tail}")
    }
}

/// A Monodepth2 model folder (its four files under Monodepth2's keys, here as safetensors)
/// gives every network; a run of other networks refuses it.
#[test]
fn a_monodepth2_folder_gives_every_network() {
    let device = Default::default();
    let mut config = TrainConfig::baseline("unused".into(), "unused".into());
    (config.height, config.width) = (H, W);
    let source = Replica::<B>::new(&config, &device).unwrap();
    let mut parts: BTreeMap<String, NamedTensors> = BTreeMap::new();
    for (ours, data) in decode_named(&source.state_bytes()).unwrap() {
        let name = monodepth2_name(&ours);
        assert_eq!(monodepth2_key(&name).as_deref(), Some(ours.as_str()));
        let (part, key) = name.split_once('.').unwrap();
        parts
            .entry(part.into())
            .or_default()
            .insert(key.into(), data);
    }
    let folder = tempfile::tempdir().unwrap();
    for (part, tensors) in &parts {
        let bytes = encode_safetensors(tensors, None).unwrap();
        std::fs::write(folder.path().join(format!("{part}.safetensors")), bytes).unwrap();
    }
    assert_eq!(parts.len(), 4);
    std::fs::write(folder.path().join("adam.pth"), b"unread").unwrap();

    config.seed = 9;
    config.load_weights = Some(folder.path().into());
    let loaded = Replica::<B>::new(&config, &device).unwrap();
    assert_eq!(loaded.weights_hash(), source.weights_hash());
    let opened = WeightsFolder::open(folder.path()).unwrap();
    assert_eq!(
        opened.unused_optimizer(),
        Some(folder.path().join("adam.pth"))
    );

    let paper = tiny_config().model;
    let err = opened.check_fits(&paper).unwrap_err().to_string();
    assert!(err.contains("holds a Monodepth2 model"), "{err}");
    assert!(
        err.contains("this run trains a resnet18 encoder, hr decoder"),
        "{err}"
    );
    std::fs::remove_file(folder.path().join("pose.safetensors")).unwrap();
    let err = WeightsFolder::open(folder.path()).unwrap_err().to_string();
    assert!(err.ends_with("(missing pose.pth)"), "{err}");
}

/// One step of every Table II configuration, the HR decoder in each as in the paper's blocks,
/// in the second epoch so that the distilling rows distil: no row can rot unnoticed.
#[test]
fn every_table_two_configuration_takes_a_step() {
    let rows = [
        ("Baseline", false, false, MaskKind::Hard),
        ("Baseline+DA", false, true, MaskKind::Hard),
        ("Baseline+SRD", true, false, MaskKind::None),
        ("Baseline+SRD+DA", true, true, MaskKind::None),
        ("full (hard mask)", true, true, MaskKind::Hard),
        ("auto mask", true, true, MaskKind::Auto),
        ("soft mask", true, true, MaskKind::Soft),
        ("self-discovered mask", true, true, MaskKind::SelfDiscovered),
    ];
    for (name, distillation, refine, mask) in rows {
        let mut config = tiny_config();
        config.model.decoder = Decoder::Hr;
        config.model.offset_refinement = refine;
        config.method.distillation = distillation;
        config.method.mask = mask;
        let mut replica = Replica::<B>::new(&config, &Default::default()).unwrap();
        replica.load_teacher_bytes(&replica.state_bytes()).unwrap();
        let (terms, grads) = replica.gradients(vec![random_batch(4, 2)], 1);
        let terms = terms.read();
        let finite = to_host(grads).iter().all(|g| g.is_finite());
        assert!(terms.total.is_finite() && finite, "{name}: {terms:?}");
        // The teacher normalises with its running statistics, the student with the batch's.
        assert_eq!(terms.distillation > 0.0, distillation, "{name}: {terms:?}");
        assert!((0.0..=1.0).contains(&terms.mask_kept), "{name}: {terms:?}");
    }
    let mut config = tiny_config();
    (config.method.mask, config.loss.automasking) = (MaskKind::Auto, false);
    let err = refusal(&config);
    assert!(err.contains("--disable-automasking"), "{err}");
    let mut config = tiny_config();
    (config.method.mask, config.method.distillation) = (MaskKind::SelfDiscovered, false);
    let err = refusal(&config);
    assert!(err.contains("--distillation on"), "{err}");
}

/// The self-discovered mask weights the photometric errors by numbers in [0, 1], from the
/// teacher's check: from the same weights and batch, the loss shrinks against no mask, and
/// the distillation, which it leaves unmasked, stays as it was.
#[test]
fn the_self_discovered_mask_weights_the_photometric_loss() {
    let state = Replica::<B>::new(&tiny_config(), &Default::default())
        .unwrap()
        .state_bytes();
    let terms = |mask| {
        let mut config = tiny_config();
        config.method.mask = mask;
        let mut replica = Replica::<B>::new(&config, &Default::default()).unwrap();
        replica.load_state_bytes(&state).unwrap();
        replica.load_teacher_bytes(&state).unwrap();
        replica.gradients(vec![random_batch(5, 2)], 1).0.read()
    };
    let (plain, weighted) = (terms(MaskKind::None), terms(MaskKind::SelfDiscovered));
    assert!(
        weighted.photometric < plain.photometric,
        "{weighted:?} against {plain:?}"
    );
    assert_eq!(weighted.distillation, plain.distillation);
    assert_eq!(weighted.mask_kept, 1.0);
}
