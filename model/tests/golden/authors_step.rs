//! One training step of the SRD authors' own trainer (`srd_step_golden*.safetensors`, described
//! by `SRD_STEP.md` in the golden folder) against `--variant authors` on the CPU backend: the
//! networks' outputs, the warped colours, the per-pixel minimum's choices, the multiview masks,
//! every loss term per scale, the gradient of every parameter, and the BatchNorm statistics
//! after the step; then the same step without a teacher (epoch 0, `base.*`).
//!
//! Every check is made and printed before the test fails, so that one run shows every term
//! that is off.

use std::collections::HashMap;

use burn::backend::Autodiff;
use burn::module::{AutodiffModule, Module};
use burn::tensor::backend::Backend;
use burn::tensor::{ElementConversion, Int, Tensor, TensorData};
use config::{DistillMean, LossConfig, TrainConfig, Variant};
use model::distill::distillation_loss;
use model::geometry::{backproject, project, warp};
use model::loss::{LossInputs, photometric_loss, reprojection_loss};
use model::nets::hr_decoder::{self, HrDepthDecoderConfig, load_hr_decoder};
use model::nets::mpvit::{self, load_mpvit};
use model::nets::pose_decoder::PoseDecoder;
use model::nets::resnet::ResnetEncoderConfig;
use model::nets::{DepthNet, Monodepth, PoseNet};
use model::params::{Select, require_grad, unflatten};
use model::train::{BatchTensors, poses, teacher_targets, train_step};
use model::weights::{
    NamedTensors, apply_named, decode_with_metadata, monodepth2_key, named_tensors,
};

use super::{Golden, relative_l2};
use crate::common::{golden_dir, mpvit_config};

/// The autodiff backend over a backend under test.
type A<B> = Autodiff<B>;

/// How close each kind of result must be.
#[derive(Clone, Copy)]
struct Tolerances {
    /// Losses, network outputs, warped colours (relative L2).
    values: f64,
    /// The per-pixel SSIM + L1 maps: SSIM's variances `E[x^2] - E[x]^2` cancel f32 digits
    /// (their means, the losses, are within `values`).
    pixel_losses: f64,
    /// Pixels of a mask or of the minimum's choices that may differ, per scale.
    pixels: usize,
    /// Each network's gradient, its tensors concatenated (relative L2).
    gradients: f64,
    /// The norm of each gradient the record dropped.
    gradient_norms: f64,
}

impl Tolerances {
    /// SRD_STEP.md's for a correct f32 implementation, on the CPU.
    const CPU: Self = Tolerances {
        values: 1e-5,
        pixels: 8,
        pixel_losses: 1e-4,
        gradients: 2e-2,
        gradient_norms: 5e-2,
    };
    /// The GPU backends: the networks' tolerance of the other golden tests for values, and
    /// more near-ties flipped by their other summation orders.
    #[cfg_attr(not(feature = "cuda"), allow(dead_code))]
    const GPU: Self = Tolerances {
        values: 1e-3,
        pixels: 64,
        pixel_losses: 1e-3,
        gradients: 5e-2,
        gradient_norms: 1e-1,
    };
}

/// Both halves of the record, merged, and the main half's metadata.
struct Record {
    tensors: NamedTensors,
    metadata: HashMap<String, String>,
}

impl Record {
    fn read() -> Self {
        let mut tensors = NamedTensors::new();
        let mut metadata = HashMap::new();
        // The main file last: its metadata describes both.
        for file in [
            "srd_step_golden.part2.safetensors",
            "srd_step_golden.safetensors",
        ] {
            let path = golden_dir().join(file);
            let bytes = std::fs::read(&path)
                .unwrap_or_else(|e| panic!("{}: {e} (set MONODIST_GOLDEN)", path.display()));
            let (part, meta) = decode_with_metadata(&bytes).expect("a safetensors file");
            tensors.extend(part);
            metadata.extend(meta);
        }
        Record { tensors, metadata }
    }

    fn json(&self, key: &str) -> serde_json::Value {
        serde_json::from_str(&self.metadata[key]).unwrap_or_else(|e| panic!("metadata {key}: {e}"))
    }

    fn scalar(&self, key: &str) -> f64 {
        self.tensors[key].to_vec::<f32>().unwrap()[0] as f64
    }
}

/// Every comparison of the test, printed as it is made; failures collected for the end.
struct Checks {
    tolerances: Tolerances,
    failures: Vec<String>,
}

impl Checks {
    fn new(tolerances: Tolerances) -> Self {
        Checks {
            tolerances,
            failures: Vec::new(),
        }
    }

    fn record(&mut self, ok: bool, line: String) {
        println!("{} {line}", if ok { "ok  " } else { "FAIL" });
        if !ok {
            self.failures.push(line);
        }
    }

    fn close(&mut self, name: &str, actual: TensorData, expected: &TensorData, tol: f64) {
        let err = relative_l2(&actual, expected);
        self.record(
            err <= tol,
            format!("{name}: relative L2 {err:.2e} (at most {tol:.0e})"),
        );
    }

    fn scalar(&mut self, name: &str, actual: f64, expected: f64) {
        let err = (actual - expected).abs() / expected.abs().max(1e-12);
        self.record(
            err <= self.tolerances.values,
            format!("{name}: {actual:.9} against {expected:.9}, relative {err:.2e}"),
        );
    }

    /// Pixels of two maps (0/1 masks, indices) that differ.
    fn pixels(&mut self, name: &str, actual: TensorData, expected: &TensorData) {
        let (a, e) = (
            actual.to_vec::<f32>().unwrap(),
            expected.to_vec::<f32>().unwrap(),
        );
        assert_eq!(a.len(), e.len(), "{name}: sizes");
        let differing = a
            .iter()
            .zip(&e)
            .filter(|(a, e)| (*a - *e).abs() > 0.5)
            .count();
        self.record(
            differing <= self.tolerances.pixels,
            format!(
                "{name}: {differing} of {} pixels differ (at most {})",
                e.len(),
                self.tolerances.pixels
            ),
        );
    }

    fn assert_none(self) {
        assert!(
            self.failures.is_empty(),
            "{} failed:\n{}",
            self.failures.len(),
            self.failures.join("\n")
        );
    }
}

/// The reduced MPViT + HR decoder of `net` ("student" or "teacher") with its recorded weights.
fn depth_net<B: Backend>(record: &Record, net: &str) -> DepthNet<B> {
    let device = Default::default();
    let config = mpvit_config(&record.json("encoder.config"));
    let mut encoder = config.init::<B>(&device);
    load_mpvit(&mut encoder, &record.tensors, &format!("{net}.encoder.")).expect("encoder");
    let num_ch_enc = config.out_channels().try_into().expect("five maps");
    let mut decoder = HrDepthDecoderConfig::new(num_ch_enc).init::<B>(&device);
    load_hr_decoder(&mut decoder, &record.tensors, &format!("{net}.decoder.")).expect("decoder");
    DepthNet {
        encoder: None,
        mpvit: Some(encoder),
        swin: None,
        decoder: None,
        hr_decoder: Some(decoder),
    }
}

/// This project's path inside `PoseNet` of the authors' pose key `pose.{encoder,decoder}.*`
/// (Monodepth2's `pose_encoder.*` and `pose.*`).
fn pose_path(key: &str) -> Option<String> {
    let monodepth2 = match key.strip_prefix("pose.encoder.") {
        Some(rest) => format!("pose_encoder.{rest}"),
        None => format!("pose.{}", key.strip_prefix("pose.decoder.")?),
    };
    Some(
        monodepth2_key(&monodepth2)?
            .strip_prefix("pose.")?
            .to_string(),
    )
}

/// Their ResNet18 pose encoder on frame pairs and pose decoder, with the recorded weights.
fn pose_net<B: Backend>(record: &Record) -> PoseNet<B> {
    let device = Default::default();
    let encoder = ResnetEncoderConfig::new()
        .with_layers(18)
        .with_num_input_images(2);
    let mut net = PoseNet {
        encoder: encoder.init(&device),
        decoder: PoseDecoder::new(encoder.num_ch_enc()[4], &device),
    };
    let weights = record
        .tensors
        .iter()
        .filter_map(|(key, data)| Some((pose_path(key)?, data.clone())))
        .collect();
    apply_named(&mut net, weights).expect("pose weights");
    net
}

/// The student, trainable.
fn student<B: Backend>(record: &Record) -> Monodepth<A<B>> {
    require_grad(Monodepth {
        depth: depth_net(record, "student"),
        pose: pose_net(record),
    })
}

/// The teacher as their trainer holds it (its pose network is never used).
fn teacher<B: Backend>(record: &Record) -> Monodepth<B> {
    Monodepth {
        depth: depth_net(record, "teacher"),
        pose: pose_net(record),
    }
}

/// The recorded inputs, with one tie-break draw per scale.
fn batch<B: Backend>(g: &Golden<A<B>>) -> BatchTensors<A<B>> {
    let frames = |kind: &str| [-1, 0, 1].map(|f| g.get(&format!("in.{kind}.{f}.0")));
    BatchTensors {
        frames: frames("color"),
        frames_aug: frames("color_aug"),
        target_scaled: (1..4).map(|s| g.get(&format!("in.color.0.{s}"))).collect(),
        k: g.get("in.K.0"),
        inv_k: g.get("in.inv_K.0"),
        identity_noise: Some(Tensor::cat(
            (0..4)
                .map(|s| g.get(&format!("noise.identity.{s}")))
                .collect(),
            0,
        )),
    }
}

fn authors_config(record: &Record) -> TrainConfig {
    let image = record.json("image");
    let mut config = TrainConfig::paper("golden".into(), "golden".into());
    config.method.set_variant(Variant::Authors);
    config.height = image["height"].as_u64().unwrap() as usize;
    config.width = image["width"].as_u64().unwrap() as usize;
    config.batch_size = image["batch"].as_u64().unwrap() as usize;
    config
}

fn data<const D: usize, B: Backend>(t: Tensor<A<B>, D>) -> TensorData {
    t.inner().into_data()
}

/// The student's and teacher's outputs, the poses, the warped colours, the per-pixel minimum's
/// choices, the masks and each scale's loss terms, from the recorded inputs.
fn outputs<B: Backend>(
    checks: &mut Checks,
    g: &Golden<A<B>>,
    record: &Record,
    config: &TrainConfig,
) {
    let student = student::<B>(record);
    let batch = batch(g);
    let out = student.depth.forward(batch.frames_aug[1].clone());
    for (s, disp) in out.disps.iter().enumerate() {
        checks.close(
            &format!("out.disp.{s}"),
            data(disp.clone()),
            &g.tensors[&format!("out.disp.{s}")],
            checks.tolerances.values,
        );
    }
    for (s, delta) in out.offsets.iter().enumerate() {
        checks.close(
            &format!("out.delta.{s}"),
            data(delta.clone()),
            &g.tensors[&format!("out.delta.{s}")],
            checks.tolerances.values,
        );
    }
    // Both predicted poses of each pair, before only the first is used.
    let pairs = Tensor::cat(
        vec![
            Tensor::cat(
                vec![batch.frames_aug[0].clone(), batch.frames_aug[1].clone()],
                1,
            ),
            Tensor::cat(
                vec![batch.frames_aug[1].clone(), batch.frames_aug[2].clone()],
                1,
            ),
        ],
        0,
    );
    let (axisangle, translation) = student.pose.forward(pairs, 2);
    let b = config.batch_size;
    for (i, f) in ["-1", "1"].into_iter().enumerate() {
        for (name, t) in [("axisangle", &axisangle), ("translation", &translation)] {
            let key = format!("out.{name}.{f}");
            checks.close(
                &key,
                data(t.clone().narrow(0, i * b, b)),
                &g.tensors[&key],
                checks.tolerances.values,
            );
        }
    }
    let poses = poses(&student.pose, &batch.frames_aug);
    for (pose, f) in poses.iter().zip(["-1", "1"]) {
        let key = format!("out.cam_T_cam.{f}");
        checks.close(
            &key,
            data(pose.clone()),
            &g.tensors[&key],
            checks.tolerances.values,
        );
    }
    photometric(checks, g, config, &batch, &out.disps, &poses);
    let teacher = Monodepth::<A<B>>::from_inner(teacher::<B>(record)).no_grad();
    teacher_outputs(checks, g, &teacher, &batch);
    let detached = poses.clone().map(|p| p.detach());
    let targets = teacher_targets(&teacher, &batch, detached, config, &mut |_| {});
    for s in 0..4 {
        let (depth, mask) = (&targets.depths[s], &targets.masks[s]);
        checks.close(
            &format!("out.teacher.depth.{s}"),
            data(depth.clone()),
            &g.tensors[&format!("out.teacher.depth.{s}")],
            checks.tolerances.values,
        );
        checks.pixels(
            &format!("out.cross_mask.{s}"),
            data(mask.clone()),
            &g.tensors[&format!("out.cross_mask.{s}")],
        );
    }
    scale_losses(
        checks,
        g,
        record,
        config,
        &batch,
        &out.disps,
        &poses,
        &targets.depths,
    );
}

/// The teacher, in train mode, on the jittered target and on the jittered source +1.
fn teacher_outputs<B: Backend>(
    checks: &mut Checks,
    g: &Golden<A<B>>,
    teacher: &Monodepth<A<B>>,
    batch: &BatchTensors<A<B>>,
) {
    let target = teacher.depth.forward(batch.frames_aug[1].clone());
    for (s, disp) in target.disps.into_iter().enumerate() {
        let key = format!("out.teacher.disp.{s}");
        checks.close(&key, data(disp), &g.tensors[&key], checks.tolerances.values);
    }
    for (s, delta) in target.offsets.into_iter().enumerate() {
        let key = format!("out.teacher.delta.{s}");
        checks.close(
            &key,
            data(delta),
            &g.tensors[&key],
            checks.tolerances.values,
        );
    }
    let source = teacher.depth.forward(batch.frames_aug[2].clone());
    for (s, disp) in source.disps.into_iter().enumerate() {
        let key = format!("out.teacher.src_disp.{s}");
        checks.close(&key, data(disp), &g.tensors[&key], checks.tolerances.values);
    }
}

/// The warped sources, the reprojection maps and the per-pixel minimum's choice among
/// `[identity -1, identity +1, warped -1, warped +1]` at every scale.
fn photometric<B: Backend>(
    checks: &mut Checks,
    g: &Golden<A<B>>,
    config: &TrainConfig,
    batch: &BatchTensors<A<B>>,
    disps: &[Tensor<A<B>, 4>],
    poses: &[Tensor<A<B>, 3>; 2],
) {
    let target = batch.frames[1].clone();
    let [_, _, h, w] = target.dims();
    let sources = [
        ("-1", &batch.frames[0], &poses[0]),
        ("1", &batch.frames[2], &poses[1]),
    ];
    let identity: Vec<_> = sources
        .iter()
        .map(|(f, source, _)| {
            let map = reprojection_loss((*source).clone(), target.clone(), true);
            let key = format!("out.identity_reprojection.{f}");
            checks.close(
                &key,
                data(map.clone()),
                &g.tensors[&key],
                checks.tolerances.pixel_losses,
            );
            map
        })
        .collect();
    for (s, disp) in disps.iter().enumerate() {
        let depth = model::loss::full_resolution_depth(disp.clone(), [h, w], &config.loss);
        let points = backproject(depth, batch.inv_k.clone());
        let mut warped_maps = Vec::new();
        for (f, source, pose) in &sources {
            let grid = project(points.clone(), batch.k.clone(), (*pose).clone(), [h, w]);
            let warped = warp((*source).clone(), grid, true);
            let key = format!("out.color.{f}.{s}");
            checks.close(
                &key,
                data(warped.clone()),
                &g.tensors[&key],
                checks.tolerances.values,
            );
            let map = reprojection_loss(warped, target.clone(), true);
            let key = format!("out.reprojection.{f}.{s}");
            checks.close(
                &key,
                data(map.clone()),
                &g.tensors[&key],
                checks.tolerances.pixel_losses,
            );
            warped_maps.push(map);
        }
        let noise = g.get::<4>(&format!("noise.identity.{s}")) * 1e-5;
        let combined = Tensor::cat(
            vec![
                Tensor::cat(identity.clone(), 1) + noise,
                Tensor::cat(warped_maps, 1),
            ],
            1,
        );
        let choice: Tensor<A<B>, 4, Int> = combined.argmin(1);
        checks.pixels(
            &format!("out.min_index.{s}"),
            choice.float().inner().into_data(),
            &g.tensors[&format!("out.min_index.{s}")],
        );
    }
}

/// Each scale's photometric, smoothness and distillation terms and their sum, as
/// `compute_losses` adds them: each scale's loss alone, with its own tie-break draw. The
/// distillation takes the recorded mask: a pixel whose test is a near-tie may flip (checked
/// above), and one flipped pixel moves a scale's term by ~1e-4; the total takes ours.
#[allow(clippy::too_many_arguments)]
fn scale_losses<B: Backend>(
    checks: &mut Checks,
    g: &Golden<A<B>>,
    record: &Record,
    config: &TrainConfig,
    batch: &BatchTensors<A<B>>,
    disps: &[Tensor<A<B>, 4>],
    poses: &[Tensor<A<B>, 3>; 2],
    teacher_depths: &[Tensor<A<B>, 4>],
) {
    let scalar = |t: Tensor<A<B>, 1>| t.inner().into_scalar().elem::<f64>();
    for s in 0..4 {
        let options = LossConfig {
            scales: vec![s],
            ..config.loss.clone()
        };
        let inputs = LossInputs {
            identity_noise: Some(g.get(&format!("noise.identity.{s}"))),
            ..batch.loss_inputs(poses, config)
        };
        let loss = photometric_loss(disps, &inputs, &options);
        let photometric = scalar(loss.reprojection);
        let smooth = scalar(loss.smoothness);
        let distill = config.method.gamma
            * scalar(distillation_loss(
                &teacher_depths[s..=s],
                &loss.depths,
                &[g.get(&format!("out.cross_mask.{s}"))],
                DistillMean::All,
            ));
        checks.scalar(
            &format!("loss.photometric.{s}"),
            photometric,
            record.scalar(&format!("loss.photometric.{s}")),
        );
        let weight = config.loss.disparity_smoothness / (1 << s) as f64;
        checks.scalar(
            &format!("loss.smooth.{s}"),
            smooth / weight,
            record.scalar(&format!("loss.smooth.{s}")),
        );
        checks.scalar(
            &format!("loss.distill.{s}"),
            distill,
            record.scalar(&format!("loss.distill.{s}")),
        );
        checks.scalar(
            &format!("loss.scale.{s}"),
            photometric + smooth + distill,
            record.scalar(&format!("loss.scale.{s}")),
        );
        checks.scalar(
            &format!("base.loss.scale.{s}"),
            photometric + smooth,
            record.scalar(&format!("base.loss.scale.{s}")),
        );
    }
}

/// The tensors of each network of `networks` under the authors' keys.
fn authors_tensors<B: Backend>(networks: &Monodepth<B>) -> [(&'static str, NamedTensors); 4] {
    let depth = &networks.depth;
    let pose: NamedTensors = named_tensors(&networks.pose);
    let pose_part = |part: &str| -> NamedTensors {
        pose.iter()
            .filter(|(path, _)| path.starts_with(part))
            .map(|(path, data)| (path.clone(), data.clone()))
            .collect()
    };
    [
        (
            "student.encoder",
            mpvit::authors_state_dict(depth.mpvit.as_ref().unwrap()),
        ),
        (
            "student.decoder",
            hr_decoder::authors_state_dict(depth.hr_decoder.as_ref().unwrap()),
        ),
        ("pose.encoder", pose_part("encoder.")),
        ("pose.decoder", pose_part("decoder.")),
    ]
}

/// `ours[key]`, where `key` is the authors' key within `net` (the pose networks' keys mapped
/// to this project's paths).
fn by_authors_key<'a>(ours: &'a NamedTensors, net: &str, key: &str) -> &'a TensorData {
    let path = match net {
        "pose.encoder" | "pose.decoder" => pose_path(&format!("{net}.{key}")).expect("a pose key"),
        _ => key.to_string(),
    };
    ours.get(&path)
        .unwrap_or_else(|| panic!("{net}.{key}: no such tensor here ({path})"))
}

/// Every recorded gradient `{grads}{net}.*`, concatenated per network, and the norm of every
/// dropped one (`gradnorm.{grads}{net}.*`).
fn gradients<B: Backend>(checks: &mut Checks, record: &Record, grads: &str, ours: &Monodepth<B>) {
    for (net, tensors) in authors_tensors(ours) {
        // The base step's pose gradients are the distillation step's, stored once: the mask
        // never reaches the pose network (SRD_STEP.md).
        let grads = if net.starts_with("pose.") {
            "grad."
        } else {
            grads
        };
        let prefix = format!("{grads}{net}.");
        let mut keys: Vec<&String> = record
            .tensors
            .keys()
            .filter(|k| k.starts_with(&prefix))
            .collect();
        keys.sort();
        assert!(!keys.is_empty(), "no {prefix}* gradients");
        let concat = |values: Vec<TensorData>| {
            let flat: Vec<f32> = values
                .iter()
                .flat_map(|d| d.to_vec::<f32>().unwrap())
                .collect();
            let n = flat.len();
            TensorData::new(flat, [n])
        };
        let expected = concat(keys.iter().map(|k| record.tensors[*k].clone()).collect());
        let actual = concat(
            keys.iter()
                .map(|k| by_authors_key(&tensors, net, &k[prefix.len()..]).clone())
                .collect(),
        );
        checks.close(
            &format!("{prefix}* ({} tensors)", keys.len()),
            actual,
            &expected,
            checks.tolerances.gradients,
        );
        let dropped = format!("gradnorm.{prefix}");
        for (key, norms) in record
            .tensors
            .iter()
            .filter(|(k, _)| k.starts_with(&dropped))
        {
            let values = by_authors_key(&tensors, net, &key[dropped.len()..])
                .to_vec::<f32>()
                .unwrap();
            let l2 = values
                .iter()
                .map(|v| (*v as f64).powi(2))
                .sum::<f64>()
                .sqrt();
            let expected = norms.to_vec::<f32>().unwrap()[0] as f64;
            let err = (l2 - expected).abs() / expected;
            checks.record(
                err <= checks.tolerances.gradient_norms,
                format!("{key}: L2 {l2:.4e} against {expected:.4e}, relative {err:.2e}"),
            );
        }
    }
}

/// One step as `Trainer.process_batch` and `backward()` ran it: epoch 1 with the teacher
/// (`grads` = "") or epoch 0 without (`grads` = "base.").
fn step<B: Backend>(
    checks: &mut Checks,
    g: &Golden<A<B>>,
    record: &Record,
    config: &TrainConfig,
    epoch: usize,
) {
    let (student, teacher) = (student::<B>(record), teacher::<B>(record));
    let batch = batch(g);
    let with_teacher = (epoch > 0).then_some(&teacher);
    let (terms, gradient) = train_step(&student, with_teacher, &batch, config, epoch, &mut |_| {});
    let terms = terms.read();
    let prefix = if epoch > 0 { "" } else { "base." };
    checks.scalar(
        &format!("{prefix}loss.total"),
        terms.total as f64,
        record.scalar(&format!("{prefix}loss.total")),
    );
    if epoch > 0 {
        let distill = config.method.gamma * terms.distillation as f64;
        checks.scalar(
            "loss.distill.total",
            distill,
            record.scalar("loss.distill.total"),
        );
    }
    let grads = unflatten(student.valid(), Select::Params, gradient);
    gradients(checks, record, &format!("{prefix}grad."), &grads);
    if epoch > 0 {
        running_statistics(checks, record, &student.valid());
    }
}

/// The student's and the pose encoder's BatchNorm statistics after the step.
fn running_statistics<B: Backend>(checks: &mut Checks, record: &Record, student: &Monodepth<B>) {
    for (net, tensors) in authors_tensors(student) {
        let prefix = format!("bn_after.{net}.");
        for (key, expected) in record
            .tensors
            .iter()
            .filter(|(k, _)| k.starts_with(&prefix))
        {
            let ours = by_authors_key(&tensors, net, &key[prefix.len()..]).clone();
            checks.close(key, ours, expected, checks.tolerances.values);
        }
    }
}

/// The whole record on backend `B` (`name` for the log), within `tolerances`.
fn authors_step<B: Backend>(name: &str, tolerances: Tolerances) {
    let record = Record::read();
    let g = Golden::<A<B>>::on(&record.tensors, name);
    let config = authors_config(&record);
    let mut checks = Checks::new(tolerances);
    outputs(&mut checks, &g, &record, &config);
    step(&mut checks, &g, &record, &config, 1);
    step(&mut checks, &g, &record, &config, 0);
    checks.assert_none();
}

#[test]
#[ignore = "needs MONODIST_GOLDEN"]
fn authors_step_matches_reference() {
    authors_step::<model::backend::Cpu>("cpu", Tolerances::CPU);
}

#[cfg(feature = "cuda")]
#[test]
#[ignore = "needs MONODIST_GOLDEN and a CUDA device"]
fn authors_step_matches_reference_on_cuda() {
    authors_step::<model::backend::Cuda>("cuda", Tolerances::GPU);
}
