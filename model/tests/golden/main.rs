//! Parity with tensors computed by the reference PyTorch Monodepth2 code.
//!
//! The folder comes from `MONODIST_GOLDEN` (default `../shared/golden`, relative to the
//! workspace). Every shape is read from the files, so any golden set with the same names passes.
//! Each check runs on every backend compiled in (CPU always; CUDA/wgpu with their features).

mod authors_step;
#[path = "../common/mod.rs"]
mod common;

use burn::tensor::backend::Backend;
use burn::tensor::{ElementConversion, Tensor, TensorData};
use common::{golden_dir, mpvit_golden_config, swin_golden_config};
use config::train_config::{MAX_DEPTH, MIN_DEPTH};
use config::{LossConfig, MonodepthConfig};
use model::folder_weights::load_monodepth2;
use model::geometry::{
    backproject, disp_to_depth, inverse_intrinsics, project, transformation_from_parameters, warp,
};
use model::loss::{LossInputs, mean_normalised, photometric_loss, reprojection_loss, smooth_loss};
use model::nets::Monodepth;
use model::ssim::ssim_loss;
use model::weights::{NamedTensors, read_safetensors};

/// Layer functions: relative L2 error.
const LAYER_TOLERANCE: f64 = 1e-4;
/// Whole networks through ~20 layers.
const NETWORK_TOLERANCE: f64 = 1e-3;

fn golden(file: &str) -> NamedTensors {
    let path = golden_dir().join(file);
    read_safetensors(&path).unwrap_or_else(|e| panic!("{e} (set MONODIST_GOLDEN)"))
}

/// All shards `md2_resnet18_weights.*.safetensors`, merged.
fn golden_weights() -> NamedTensors {
    let mut shards: Vec<_> = std::fs::read_dir(golden_dir())
        .expect("golden folder")
        .map(|e| e.unwrap().path())
        .filter(|p| {
            let name = p.file_name().unwrap().to_string_lossy();
            name.starts_with("md2_resnet18_weights.") && name.ends_with(".safetensors")
        })
        .collect();
    shards.sort();
    assert!(
        !shards.is_empty(),
        "no md2_resnet18_weights.*.safetensors in {:?}",
        golden_dir()
    );
    shards
        .iter()
        .flat_map(|p| read_safetensors(p).unwrap())
        .collect()
}

struct Golden<'a, B: Backend> {
    tensors: &'a NamedTensors,
    device: B::Device,
    backend: String,
}

impl<'a, B: Backend> Golden<'a, B> {
    /// The golden tensors on `backend`'s default device.
    fn on(tensors: &'a NamedTensors, backend: &str) -> Self {
        Golden {
            tensors,
            device: Default::default(),
            backend: backend.into(),
        }
    }

    fn get<const D: usize>(&self, name: &str) -> Tensor<B, D> {
        let data = self
            .tensors
            .get(name)
            .unwrap_or_else(|| panic!("golden tensor `{name}` missing"));
        Tensor::from_data(data.clone(), &self.device)
    }

    /// Relative L2 error of `actual` against the golden tensor `name`, asserted below `tol`.
    fn check<const D: usize>(&self, name: &str, actual: Tensor<B, D>, tol: f64) {
        let expected = self.tensors.get(name).unwrap();
        let err = relative_l2(&actual.into_data(), expected);
        println!("[{}] {name}: relative L2 error {err:.3e}", self.backend);
        assert!(
            err < tol,
            "[{}] {name}: relative L2 error {err:.3e} >= {tol:e}",
            self.backend
        );
    }
}

impl<B: Backend> Golden<'_, B> {
    /// The tolerance against the SRD authors' modules: their f32 against ours is within 4e-6
    /// on the CPU, so it must reach 1e-5; GPU backends get the network tolerance.
    fn authors_tolerance(&self) -> f64 {
        if self.backend == "cpu" {
            1e-5
        } else {
            NETWORK_TOLERANCE
        }
    }

    /// Every golden `<group>.bn_after_train.<key>` against `state[key]`: the running
    /// statistics after one train-mode forward pass.
    fn check_running_stats(&self, group: &str, state: &NamedTensors) {
        let prefix = format!("{group}.bn_after_train.");
        let updated: Vec<&String> = self
            .tensors
            .keys()
            .filter(|k| k.starts_with(&prefix))
            .collect();
        assert!(!updated.is_empty(), "no {prefix}* tensors");
        for name in updated {
            let ours = state[&name[prefix.len()..]].clone();
            self.check::<1>(
                name,
                Tensor::from_data(ours, &self.device),
                self.authors_tolerance(),
            );
        }
    }
}

fn relative_l2(actual: &TensorData, expected: &TensorData) -> f64 {
    assert_eq!(actual.shape, expected.shape, "shape");
    let a = actual.to_vec::<f32>().unwrap();
    let e = expected.to_vec::<f32>().unwrap();
    let diff: f64 = a
        .iter()
        .zip(&e)
        .map(|(a, e)| (*a as f64 - *e as f64).powi(2))
        .sum();
    let norm: f64 = e.iter().map(|e| (*e as f64).powi(2)).sum();
    (diff / norm.max(1e-30)).sqrt()
}

/// Run `check(&golden, args...)` on every compiled backend.
macro_rules! for_each_backend {
    ($tensors:expr, $check:ident $(, $arg:expr)*) => {{
        #[cfg(feature = "cpu")]
        $check(&Golden::<model::backend::Cpu>::on($tensors, "cpu") $(, $arg)*);
        #[cfg(feature = "cuda")]
        $check(&Golden::<model::backend::Cuda>::on($tensors, "cuda") $(, $arg)*);
        #[cfg(feature = "wgpu")]
        $check(&Golden::<model::backend::Wgpu>::on($tensors, "wgpu") $(, $arg)*);
    }};
}

fn inv_k<B: Backend>(g: &Golden<B>, name: &str) -> Tensor<B, 3> {
    let k = &g.tensors[name];
    let [b, _, _] = [k.shape[0], k.shape[1], k.shape[2]];
    let values = k.to_vec::<f32>().unwrap();
    let inv: Vec<f32> = values
        .chunks_exact(16)
        .flat_map(|m| inverse_intrinsics(m.try_into().unwrap()))
        .collect();
    Tensor::from_data(TensorData::new(inv, [b, 4, 4]), &g.device)
}

fn geometry<B: Backend>(g: &Golden<B>) {
    let (aa, t) = (g.get::<3>("pose.axisangle"), g.get::<3>("pose.translation"));
    g.check(
        "pose.T",
        transformation_from_parameters(aa.clone(), t.clone(), false),
        LAYER_TOLERANCE,
    );
    g.check(
        "pose.T_inv",
        transformation_from_parameters(aa, t, true),
        LAYER_TOLERANCE,
    );

    let (scaled, depth) = disp_to_depth(g.get::<4>("disp"), MIN_DEPTH, MAX_DEPTH);
    g.check("disp_to_depth.scaled", scaled, LAYER_TOLERANCE);
    g.check("disp_to_depth.depth", depth, LAYER_TOLERANCE);

    let points = backproject(g.get::<4>("disp_to_depth.depth"), inv_k(g, "K"));
    g.check("backproject.points", points, LAYER_TOLERANCE);
    let [_, _, h, w] = g.get::<4>("disp").dims();
    let pix = project(
        g.get::<3>("backproject.points"),
        g.get::<3>("K"),
        g.get::<3>("pose.T"),
        [h, w],
    );
    g.check("project.pix", pix, LAYER_TOLERANCE);
    g.check(
        "warp.border",
        warp(g.get::<4>("img.-1"), g.get::<4>("project.pix"), false),
        LAYER_TOLERANCE,
    );
}

fn losses<B: Backend>(g: &Golden<B>) {
    let (source, target) = (g.get::<4>("img.-1"), g.get::<4>("img.0"));
    g.check(
        "ssim.map",
        ssim_loss(source.clone(), target.clone()),
        LAYER_TOLERANCE,
    );
    g.check(
        "reproj.map",
        reprojection_loss(source, target.clone(), true),
        LAYER_TOLERANCE,
    );
    let smooth = smooth_loss(mean_normalised(g.get::<4>("disp")), target.clone());
    g.check("smooth.loss", smooth, LAYER_TOLERANCE);

    let mut target_scales = vec![target];
    target_scales.extend((1..).map_while(|s| {
        g.tensors
            .contains_key(&format!("loss.color.{s}"))
            .then(|| g.get::<4>(&format!("loss.color.{s}")))
    }));
    let disps: Vec<_> = (0..target_scales.len())
        .map(|s| g.get::<4>(&format!("loss.disp.{s}")))
        .collect();
    let inputs = LossInputs {
        target: target_scales,
        sources: vec![g.get("img.-1"), g.get("img.1")],
        poses: vec![g.get("pose.T_inv"), g.get("pose.T")],
        k: g.get("K"),
        inv_k: inv_k(g, "K"),
        identity_noise: None,
        warp_align_corners: false,
        want_auto_masks: false,
        pixel_weights: None,
    };
    g.check(
        "loss.total",
        photometric_loss(&disps, &inputs, &LossConfig::default()).total,
        LAYER_TOLERANCE,
    );
}

fn networks<B: Backend>(g: &Golden<B>, weights: &NamedTensors) {
    let mut net = Monodepth::<B>::init(&MonodepthConfig::default(), &g.device);
    load_monodepth2(&mut net, weights.clone()).expect("golden weights load");

    let features = net
        .depth
        .encoder
        .as_ref()
        .unwrap()
        .forward(g.get("net.input"), 1);
    for (i, f) in features.iter().enumerate() {
        g.check(&format!("net.features.{i}"), f.clone(), NETWORK_TOLERANCE);
    }
    let out = net.depth.decoder.as_ref().unwrap().forward(features);
    for (s, d) in out.disps.into_iter().enumerate() {
        g.check(&format!("net.disp.{s}"), d, NETWORK_TOLERANCE);
    }
    let (axisangle, translation) = net.pose.forward(g.get("net.pose_input"), 1);
    g.check("net.pose.axisangle", axisangle, NETWORK_TOLERANCE);
    g.check("net.pose.translation", translation, NETWORK_TOLERANCE);
}

#[test]
#[ignore = "needs MONODIST_GOLDEN"]
fn geometry_matches_reference() {
    let tensors = golden("md2_golden.safetensors");
    for_each_backend!(&tensors, geometry);
}

#[test]
#[ignore = "needs MONODIST_GOLDEN"]
fn losses_match_reference() {
    let tensors = golden("md2_golden.safetensors");
    for_each_backend!(&tensors, losses);
}

#[test]
#[ignore = "needs MONODIST_GOLDEN"]
fn networks_match_reference() {
    let tensors = golden("md2_golden.safetensors");
    let weights = golden_weights();
    for_each_backend!(&tensors, networks, &weights);
}

fn multiview_check<B: Backend>(g: &Golden<B>) {
    use config::{DepthSampling, MethodConfig};
    use model::mvc::{check_views, distillation_mask};
    // Both views in one batch (view, image), as training checks them.
    let sides = ["-1", "1"];
    let stacked = |name: &str| {
        Tensor::cat(
            sides
                .iter()
                .map(|s| g.get::<4>(&format!("{name}.{s}")))
                .collect(),
            0,
        )
    };
    let both_views = |t: Tensor<B, 3>| Tensor::cat(vec![t; 2], 0);
    let target = g.get::<4>("mvc.depth.0");
    let checks = check_views(
        Tensor::cat(vec![target.clone(); 2], 0),
        stacked("mvc.depth"),
        Tensor::cat(
            sides
                .iter()
                .map(|s| g.get::<3>(&format!("mvc.T.{s}")))
                .collect(),
            0,
        ),
        both_views(g.get("mvc.K")),
        both_views(inv_k(g, "mvc.K")),
        DepthSampling::Bilinear,
    );
    let b = target.dims()[0];
    for (i, s) in sides.iter().enumerate() {
        let of_view = |t: &Tensor<B, 4>| t.clone().narrow(0, i * b, b);
        // Errors are compared where both implementations call the pixel valid.
        let valid_golden = g.get::<4>(&format!("mvc.valid.{s}"));
        let both = of_view(&checks.valid) * valid_golden.clone();
        let differing = mismatch_fraction(of_view(&checks.valid), valid_golden);
        println!(
            "[{}] mvc.valid.{s}: {:.4}% of pixels differ",
            g.backend,
            100.0 * differing
        );
        assert!(
            differing <= 1e-3,
            "[{}] mvc.valid.{s}: {differing} of pixels differ",
            g.backend
        );
        for (name, ours) in [("e_reproj", &checks.e_reproj), ("e_geo", &checks.e_geo)] {
            let key = format!("mvc.{name}.{s}");
            let expected = g.get::<4>(&key) * both.clone();
            let err = relative_l2(
                &(of_view(ours) * both.clone()).into_data(),
                &expected.into_data(),
            );
            println!(
                "[{}] {key}: relative L2 error {err:.3e} on valid pixels",
                g.backend
            );
            assert!(err < LAYER_TOLERANCE, "[{}] {key}: {err:.3e}", g.backend);
        }
    }
    // The paper's hard mask at its thresholds, 4x the means.
    let mask = distillation_mask(&checks, sides.len(), &MethodConfig::default());
    let differing = mismatch_fraction(mask, g.get("mvc.mask"));
    println!(
        "[{}] mvc.mask: {:.4}% of pixels differ",
        g.backend,
        100.0 * differing
    );
    assert!(
        differing <= 1e-3,
        "[{}] mvc.mask: {differing} of pixels differ",
        g.backend
    );
}

/// Fraction of pixels where two 0/1 maps disagree.
fn mismatch_fraction<B: Backend>(a: Tensor<B, 4>, b: Tensor<B, 4>) -> f64 {
    let n = a.shape().num_elements() as f64;
    let differing: f32 = (a - b)
        .abs()
        .greater_elem(0.5)
        .float()
        .sum()
        .into_scalar()
        .elem();
    differing as f64 / n
}

#[test]
#[ignore = "needs MONODIST_GOLDEN"]
fn multiview_check_matches_reference() {
    let tensors = golden("mvc_golden.safetensors");
    for_each_backend!(&tensors, multiview_check);
}

/// Where a GPU backend departs from the CPU: intermediate tensors of the loss and of the
/// multiview check, computed on both, compared by relative L2 error (printed, not asserted).
#[cfg(feature = "cuda")]
#[test]
#[ignore = "needs MONODIST_GOLDEN and a CUDA device"]
fn cuda_intermediates_against_cpu() {
    use burn::tensor::ops::{GridSampleOptions, GridSamplePaddingMode, InterpolateMode};
    use model::loss::{full_resolution_depth, per_pixel_error};
    use model::resize::resize_bilinear;
    let tensors = golden("md2_golden.safetensors");
    let mvc = golden("mvc_golden.safetensors");
    let cpu = Golden::<model::backend::Cpu>::on(&tensors, "cpu");
    let gpu = Golden::<model::backend::Cuda>::on(&tensors, "cuda");
    let compare = |name: &str, a: TensorData, b: TensorData| {
        println!(
            "[cuda vs cpu] {name}: relative L2 error {:.3e}",
            relative_l2(&b, &a)
        );
    };
    let [_, _, h, w] = cpu.get::<4>("img.0").dims();
    for s in 1..4 {
        let key = format!("loss.disp.{s}");
        compare(
            &format!("resize {key}"),
            resize_bilinear(cpu.get::<4>(&key), [h, w], false).into_data(),
            resize_bilinear(gpu.get::<4>(&key), [h, w], false).into_data(),
        );
        compare(
            &format!("depth {key}"),
            full_resolution_depth(cpu.get::<4>(&key), [h, w], &LossConfig::default()).into_data(),
            full_resolution_depth(gpu.get::<4>(&key), [h, w], &LossConfig::default()).into_data(),
        );
    }
    let m_cpu = per_pixel_error(
        cpu.get::<4>("reproj.map") * 0.9,
        Some(cpu.get::<4>("reproj.map")),
        None,
        false,
    );
    let m_gpu = per_pixel_error(
        gpu.get::<4>("reproj.map") * 0.9,
        Some(gpu.get::<4>("reproj.map")),
        None,
        false,
    );
    compare("per_pixel_error", m_cpu.into_data(), m_gpu.into_data());
    let mean_cpu: Tensor<model::backend::Cpu, 1> = cpu.get::<4>("reproj.map").mean();
    let mean_gpu: Tensor<model::backend::Cuda, 1> = gpu.get::<4>("reproj.map").mean();
    compare("mean", mean_cpu.into_data(), mean_gpu.into_data());
    // The multiview check's sampling: align_corners=true, border.
    let options = GridSampleOptions::new(InterpolateMode::Bilinear)
        .with_padding_mode(GridSamplePaddingMode::Border)
        .with_align_corners(true);
    let mc = Golden::<model::backend::Cpu>::on(&mvc, "cpu");
    let mg = Golden::<model::backend::Cuda>::on(&mvc, "cuda");
    let grid_c = cpu.get::<4>("project.pix");
    let grid_g = gpu.get::<4>("project.pix");
    let depth_c = mc.get::<4>("mvc.depth.1");
    let depth_g = mg.get::<4>("mvc.depth.1");
    compare(
        "grid_sample align_corners=true",
        depth_c
            .clone()
            .grid_sample_2d(grid_c.clone(), options.clone())
            .into_data(),
        depth_g
            .clone()
            .grid_sample_2d(grid_g.clone(), options)
            .into_data(),
    );
    let view = |g: &Golden<model::backend::Cpu>| {
        model::mvc::check_views(
            g.get("mvc.depth.0"),
            g.get("mvc.depth.1"),
            g.get("mvc.T.1"),
            g.get("mvc.K"),
            inv_k(g, "mvc.K"),
            config::DepthSampling::Bilinear,
        )
    };
    let view_g = model::mvc::check_views(
        mg.get("mvc.depth.0"),
        mg.get("mvc.depth.1"),
        mg.get("mvc.T.1"),
        mg.get("mvc.K"),
        inv_k(&mg, "mvc.K"),
        config::DepthSampling::Bilinear,
    );
    let view_c = view(&mc);
    compare(
        "mvc valid",
        view_c.valid.into_data(),
        view_g.valid.into_data(),
    );
    compare(
        "mvc e_reproj",
        view_c.e_reproj.into_data(),
        view_g.e_reproj.into_data(),
    );
    compare(
        "mvc e_geo",
        view_c.e_geo.into_data(),
        view_g.e_geo.into_data(),
    );
}

/// The SRD authors' HR-Depth decoder (`srd_nets_golden.safetensors`, group hr18): f32 against
/// the authors' f32 is within 4e-6 there, so the CPU must reach 1e-5; GPU backends get the
/// network tolerance.
fn hr_decoder<B: Backend>(g: &Golden<B>) {
    use burn::backend::Autodiff;
    use burn::module::AutodiffModule;
    use model::nets::hr_decoder::{
        HrDepthDecoderConfig, HrOutputs, authors_state_dict, load_hr_decoder,
    };
    let tol = g.authors_tolerance();
    let features = || std::array::from_fn::<_, 5, _>(|i| g.get::<4>(&format!("hr18.in.{i}")));
    let num_ch_enc = std::array::from_fn(|i| g.tensors[&format!("hr18.in.{i}")].shape[1]);
    let config = HrDepthDecoderConfig::new(num_ch_enc);
    let check = |mode: &str, out: HrOutputs<B>| {
        for (s, disp) in out.disps.into_iter().enumerate() {
            g.check(&format!("hr18.out.{mode}.disp.{s}"), disp, tol);
        }
        for (s, delta) in out.deltas.into_iter().enumerate() {
            g.check(&format!("hr18.out.{mode}.delta.{s}"), delta, tol);
        }
    };

    // Without autodiff: BatchNorm uses the stored running statistics.
    let mut eval = config.init::<B>(&g.device);
    load_hr_decoder(&mut eval, g.tensors, "hr18.param.").expect("hr18 weights load");
    check("eval", eval.forward(features()));

    // Under autodiff: batch statistics, and one update of the running ones.
    let mut train = config.init::<Autodiff<B>>(&g.device);
    load_hr_decoder(&mut train, g.tensors, "hr18.param.").expect("hr18 weights load");
    let out = train.forward(features().map(Tensor::from_inner));
    check(
        "train",
        HrOutputs {
            disps: out.disps.map(|t| t.inner()),
            deltas: out.deltas.into_iter().map(|t| t.inner()).collect(),
        },
    );
    // `valid()` syncs the running statistics the forward pass updated.
    let state = authors_state_dict(&train.valid());
    g.check_running_stats("hr18", &state);
}

#[test]
#[ignore = "needs MONODIST_GOLDEN"]
fn hr_decoder_matches_reference() {
    let tensors = golden("srd_nets_golden.safetensors");
    for_each_backend!(&tensors, hr_decoder);
}

/// The SRD authors' MPViT encoder (`srd_nets_golden.safetensors`, group mpvit) in its reduced
/// configuration (metadata `mpvit.config`): every output in eval and train mode, and the
/// running statistics after the train-mode pass. The CPU must reach 1e-5, as for hr18.
fn mpvit<B: Backend>(g: &Golden<B>, config: &model::nets::mpvit::MpvitConfig) {
    use burn::backend::Autodiff;
    use burn::module::AutodiffModule;
    use model::nets::mpvit::{authors_state_dict, load_mpvit};
    let tol = g.authors_tolerance();
    let check = |mode: &str, outputs: Vec<Tensor<B, 4>>| {
        assert_eq!(outputs.len(), 5, "five feature maps");
        for (i, out) in outputs.into_iter().enumerate() {
            g.check(&format!("mpvit.out.{mode}.{i}"), out, tol);
        }
    };

    // Without autodiff: BatchNorm uses the stored running statistics.
    let mut eval = config.init::<B>(&g.device);
    load_mpvit(&mut eval, g.tensors, "mpvit.param.").expect("mpvit weights load");
    check("eval", eval.forward(g.get("mpvit.in")).to_vec());

    // Under autodiff: batch statistics, and one update of the running ones.
    let mut train = config.init::<Autodiff<B>>(&g.device);
    load_mpvit(&mut train, g.tensors, "mpvit.param.").expect("mpvit weights load");
    let out = train.forward(Tensor::from_inner(g.get("mpvit.in")));
    check("train", out.into_iter().map(|t| t.inner()).collect());
    let state = authors_state_dict(&train.valid());
    g.check_running_stats("mpvit", &state);
}

#[test]
#[ignore = "needs MONODIST_GOLDEN"]
fn mpvit_matches_reference() {
    let tensors = golden("srd_nets_golden.safetensors");
    let config = mpvit_golden_config();
    for_each_backend!(&tensors, mpvit, &config);
}

/// The SRD authors' Swin Transformer encoder (`srd_nets_golden.safetensors`, group swin) in
/// its reduced configuration (metadata `swin.config`): the relative position index against the
/// authors' buffer, every output in eval mode, output 0 (the only one through a BN) in train
/// mode, and that BN's running statistics after it. The CPU must reach 1e-5, as for hr18.
fn swin<B: Backend>(g: &Golden<B>, config: &model::nets::swin::SwinConfig) {
    use burn::backend::Autodiff;
    use burn::module::AutodiffModule;
    use model::nets::swin::{authors_state_dict, load_swin};
    use model::nets::swin_layers::relative_position_index;
    let tol = g.authors_tolerance();
    let expected = g.tensors["swin.aux.relative_position_index"]
        .to_vec::<f32>()
        .unwrap();
    let ours: Vec<f32> = relative_position_index(config.window_size)
        .into_iter()
        .map(|i| i as f32)
        .collect();
    assert_eq!(ours, expected, "relative_position_index");

    // Without autodiff: BatchNorm uses the stored running statistics.
    let mut eval = config.init::<B>(&g.device);
    load_swin(&mut eval, g.tensors, "swin.param.").expect("swin weights load");
    for (i, out) in eval.forward(g.get("swin.in")).into_iter().enumerate() {
        g.check(&format!("swin.out.eval.{i}"), out, tol);
    }

    // Under autodiff: batch statistics, and one update of the running ones.
    let mut train = config.init::<Autodiff<B>>(&g.device);
    load_swin(&mut train, g.tensors, "swin.param.").expect("swin weights load");
    let [first, ..] = train.forward(Tensor::from_inner(g.get("swin.in")));
    g.check("swin.out.train.0", first.inner(), tol);
    let state = authors_state_dict(&train.valid());
    g.check_running_stats("swin", &state);
}

#[test]
#[ignore = "needs MONODIST_GOLDEN"]
fn swin_matches_reference() {
    let tensors = golden("srd_nets_golden.safetensors");
    let config = swin_golden_config();
    for_each_backend!(&tensors, swin, &config);
}

/// The SRD authors' `mpvitnet` depth network (group mpvitnet): the reduced MPViT encoder
/// (`mpvit.param.*`) followed by the HR depth decoder on its five maps, eval mode. The decoder
/// stores only its fusion convs `convs.f1..f4` (`mpvitnet.decoder.param.*`); every other key
/// takes its value from `hr18.param.<key>` (`SRD_NETS.md`).
fn mpvit_with_hr_decoder<B: Backend>(g: &Golden<B>, config: &model::nets::mpvit::MpvitConfig) {
    use model::nets::hr_decoder::{HrDepthDecoderConfig, load_hr_decoder};
    use model::nets::mpvit::load_mpvit;
    let tol = g.authors_tolerance();
    let mut encoder = config.init::<B>(&g.device);
    load_mpvit(&mut encoder, g.tensors, "mpvit.param.").expect("mpvit weights load");

    // hr18's keys first, then the decoder's own fusion convs over them.
    let mut weights = NamedTensors::new();
    for (shared, prefix) in [(true, "hr18.param."), (false, "mpvitnet.decoder.param.")] {
        for (key, data) in g.tensors.iter() {
            if let Some(key) = key.strip_prefix(prefix) {
                let is_fusion = key.starts_with("convs.f");
                if !(shared && is_fusion) {
                    weights.insert(key.to_string(), data.clone());
                }
            }
        }
    }
    let num_ch_enc = config.out_channels().try_into().expect("five encoder maps");
    let mut decoder = HrDepthDecoderConfig::new(num_ch_enc).init::<B>(&g.device);
    load_hr_decoder(&mut decoder, &weights, "").expect("mpvitnet decoder weights load");

    let out = decoder.forward(encoder.forward(g.get("mpvit.in")));
    for (s, disp) in out.disps.into_iter().enumerate() {
        g.check(&format!("mpvitnet.out.eval.disp.{s}"), disp, tol);
    }
}

#[test]
#[ignore = "needs MONODIST_GOLDEN"]
fn mpvit_with_hr_decoder_matches_reference() {
    let tensors = golden("srd_nets_golden.safetensors");
    let config = mpvit_golden_config();
    for_each_backend!(&tensors, mpvit_with_hr_decoder, &config);
}
