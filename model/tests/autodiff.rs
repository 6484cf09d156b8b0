//! Gradient checks of the differentiable pieces written here (resize, warps, SSIM, ELU,
//! BatchNorm) against central finite differences, and of how the photometric loss routes
//! gradients through its batch, under burn's autodiff on the CPU backend.
//!
//! Every random tensor comes from a local seeded generator: the backend's generator is shared
//! by the tests running in parallel, which would make the draws, and so the checks, vary from
//! run to run.

use burn::backend::Autodiff;
use burn::tensor::{ElementConversion, Tensor, TensorData};
use config::LossConfig;
use model::backend::Cpu;
use model::geometry::{inverse_intrinsics, transformation_from_parameters, warp};
use model::loss::{LossInputs, photometric_loss};
use model::nets::layers::{BatchNorm2d, elu};
use model::nets::offset::warp_by_offset;
use model::resize::resize_bilinear;
use model::ssim::ssim_loss;
use rand::{Rng, SeedableRng};

type B = Autodiff<Cpu>;

/// Checks `d/dt f(x + t v)` at 0 against `<grad f(x), v>` for a random direction `v`, with
/// `f(x) = sum(g(x) * w)` for a fixed random `w`.
fn check_gradient<const D: usize>(
    name: &str,
    x: Tensor<B, D>,
    g: impl Fn(Tensor<B, D>) -> Tensor<B, 4>,
    step: f64,
    tolerance: f64,
) {
    let seed = name
        .bytes()
        .fold(17u64, |h, b| h.wrapping_mul(31).wrapping_add(b as u64));
    let w: Tensor<B, 4> = uniform(seed, g(x.clone()).dims(), -1.0, 1.0);
    let f = |x: Tensor<B, D>| (g(x) * w.clone()).sum();
    let x = x.detach().require_grad();
    let grads = f(x.clone()).backward();
    let grad = x.grad(&grads).expect("input has a gradient");
    let v: Tensor<B, D> = uniform(seed + 1, grad.dims(), -1.0, 1.0);
    let analytic: f32 = (grad * v.clone().inner()).sum().into_scalar().elem();
    let at = |t: f64| -> f64 {
        let y: f32 = f(x.clone().detach() + v.clone() * t).into_scalar().elem();
        y as f64
    };
    let numeric = (at(step) - at(-step)) / (2.0 * step);
    let err = (analytic as f64 - numeric).abs() / numeric.abs().max(1e-3);
    println!("{name}: analytic {analytic:.6} numeric {numeric:.6} relative error {err:.2e}");
    assert!(
        err < tolerance,
        "{name}: analytic {analytic} numeric {numeric} ({err:.2e})"
    );
}

fn uniform<const D: usize>(seed: u64, shape: [usize; D], low: f32, high: f32) -> Tensor<B, D> {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let values: Vec<f32> = (0..shape.iter().product())
        .map(|_| rng.random_range(low..high))
        .collect();
    Tensor::from_data(TensorData::new(values, shape), &Default::default())
}

#[test]
fn bilinear_resize_gradient() {
    for align_corners in [false, true] {
        check_gradient(
            &format!("resize up, align_corners={align_corners}"),
            uniform(1, [2, 3, 5, 7], 0.0, 1.0),
            |x| resize_bilinear(x, [12, 20], align_corners),
            1e-2,
            1e-3,
        );
        check_gradient(
            &format!("resize down, align_corners={align_corners}"),
            uniform(2, [1, 2, 16, 24], 0.0, 1.0),
            |x| resize_bilinear(x, [6, 9], align_corners),
            1e-2,
            1e-3,
        );
    }
}

#[test]
fn border_warp_gradient_wrt_image_and_grid() {
    let grid = uniform(3, [2, 6, 8, 2], -1.2, 1.2);
    let image = uniform(4, [2, 3, 6, 8], 0.0, 1.0);
    for corners in [false, true] {
        check_gradient(
            "warp wrt image",
            image.clone(),
            |x| warp(x, grid.clone(), corners),
            1e-2,
            1e-3,
        );
        // Piecewise bilinear in the grid: a small step stays within one cell for most pixels.
        check_gradient(
            "warp wrt grid",
            grid.clone(),
            |g| warp(image.clone(), g, corners),
            1e-4,
            2e-2,
        );
    }
}

#[test]
fn offset_warp_gradient_wrt_offsets_and_disparity() {
    let disp = uniform(5, [2, 1, 4, 5], 0.0, 1.0);
    let offset = uniform(6, [2, 2, 8, 10], -0.7, 0.7);
    check_gradient(
        "offset warp wrt disparity",
        disp.clone(),
        |d| warp_by_offset(d, offset.clone()),
        1e-2,
        1e-3,
    );
    check_gradient(
        "offset warp wrt offsets",
        offset,
        |o| warp_by_offset(disp.clone(), o),
        1e-4,
        2e-2,
    );
}

#[test]
fn ssim_gradient() {
    let y = uniform(7, [1, 3, 7, 9], 0.0, 1.0);
    let x = uniform(8, [1, 3, 7, 9], 0.0, 1.0) * 0.5 + y.clone() * 0.5;
    check_gradient("ssim wrt x", x, |x| ssim_loss(x, y.clone()), 1e-3, 1e-2);
}

/// Training-mode BatchNorm, whose variance centres on a detached mean: the gradient must still
/// be the full one, through the batch statistics, of each group of the batch on its own.
#[test]
fn batchnorm_training_gradient() {
    let bn = BatchNorm2d::<B>::new(2, &Default::default());
    for (groups, x) in [
        (1, uniform(11, [3, 2, 3, 4], -1.0, 2.0)),
        (2, uniform(12, [4, 2, 3, 4], -1.0, 2.0)),
    ] {
        check_gradient("batchnorm wrt x", x, |x| bn.forward(x, groups), 1e-2, 1e-2);
    }
}

#[test]
fn elu_gradient() {
    let x = uniform(5, [1, 2, 4, 4], -3.0, 3.0);
    check_gradient("elu", x, elu, 1e-3, 1e-3);
}

/// burn's own ELU turns a large pre-activation into a NaN gradient (exp overflows in the
/// masked-out branch); ours must stay equal to it in value and finite in gradient.
#[test]
fn elu_of_large_inputs_has_finite_gradient() {
    let device = Default::default();
    let values = vec![-100.0, -1.0, 0.0, 1.0, 100.0, 1000.0];
    let x = Tensor::<B, 1>::from_floats(values.as_slice(), &device).require_grad();
    let expected = burn::tensor::activation::elu(x.clone().detach(), 1.0);
    let y = elu(x.clone());
    let error: f32 = (y.clone() - expected).abs().max().into_scalar().elem();
    assert!(error < 1e-6, "ELU differs from burn's by {error}");
    let grads = y.sum().backward();
    let grad = x.grad(&grads).unwrap().into_data().to_vec::<f32>().unwrap();
    let expected_grad = values
        .iter()
        .map(|&v: &f32| if v > 0.0 { 1.0 } else { v.exp() });
    for ((g, e), v) in grad.iter().zip(expected_grad).zip(&values) {
        assert!(
            (g - e).abs() < 1e-6,
            "ELU gradient at {v} is {g}, expected {e}"
        );
    }
}

#[test]
fn zero_offsets_warp_equals_align_corners_upsampling() {
    let device = Default::default();
    let disp = uniform(9, [2, 1, 6, 10], 0.0, 1.0).inner();
    let offsets = Tensor::<Cpu, 4>::zeros([2, 2, 12, 20], &device);
    let warped = warp_by_offset(disp.clone(), offsets);
    let upsampled = resize_bilinear(disp, [12, 20], true);
    let diff: f32 = (warped - upsampled).abs().max().into_scalar().elem();
    assert!(
        diff < 1e-6,
        "zero-offset warp differs from bilinear upsampling by {diff}"
    );
}

/// All sources and scales are warped as one batch, with copies of the camera points:
/// an image's disparity and pose must get the gradient of its own pixels only, so that
/// changing the other image of the batch leaves them exactly as they were.
#[test]
fn an_images_gradients_ignore_the_other_images() {
    let device = Default::default();
    let (b, h, w) = (2, 16, 24);
    let (fx, fy, cx, cy) = (
        0.58 * w as f32,
        1.92 * h as f32,
        0.5 * w as f32,
        0.5 * h as f32,
    );
    let k = [
        fx, 0.0, cx, 0.0, 0.0, fy, cy, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0,
    ];
    let per_image = |m: [f32; 16]| {
        Tensor::<B, 1>::from_floats(m.as_slice(), &device)
            .reshape([1, 4, 4])
            .repeat_dim(0, b)
    };
    let disps: Vec<Tensor<B, 4>> = (0..4)
        .map(|s| uniform(10 + s as u64, [b, 1, h >> s, w >> s], 0.2, 0.8))
        .collect();
    let axisangle = uniform(20, [b, 1, 3], -0.02, 0.02);
    let translation = uniform(21, [b, 1, 3], -0.1, 0.1);
    // Image 0's gradients with respect to its disparity and its translation, for frames
    // `[target, previous, next]`.
    let image_0_gradients = |[target, previous, next]: [Tensor<B, 4>; 3]| {
        let disp = disps[0].clone().require_grad();
        let translation = translation.clone().require_grad();
        let mut all = disps.clone();
        all[0] = disp.clone();
        let inputs = LossInputs {
            target: std::iter::once(target.clone())
                .chain((1..4).map(|s| resize_bilinear(target.clone(), [h >> s, w >> s], false)))
                .collect(),
            sources: vec![previous, next],
            poses: vec![
                transformation_from_parameters(axisangle.clone(), translation.clone(), true),
                transformation_from_parameters(axisangle.clone(), translation.clone(), false),
            ],
            k: per_image(k),
            inv_k: per_image(inverse_intrinsics(&k)),
            identity_noise: None,
            warp_align_corners: false,
            want_auto_masks: false,
            pixel_weights: None,
        };
        let grads = photometric_loss(&all, &inputs, &LossConfig::default())
            .total
            .backward();
        (
            disp.grad(&grads).unwrap().narrow(0, 0, 1).into_data(),
            translation
                .grad(&grads)
                .unwrap()
                .narrow(0, 0, 1)
                .into_data(),
        )
    };
    let frames = || [30, 31, 32].map(|seed| uniform(seed, [b, 3, h, w], 0.0, 1.0));
    let other_image_1 = frames().map(|frame| {
        let other = uniform(40, [b, 3, h, w], 0.0, 1.0).narrow(0, 1, 1);
        Tensor::cat(vec![frame.narrow(0, 0, 1), other], 0)
    });
    let (disp, translation) = image_0_gradients(frames());
    let (disp_other, translation_other) = image_0_gradients(other_image_1);
    disp.assert_eq(&disp_other, true);
    translation.assert_eq(&translation_other, true);
}
