//! On a card: all three passes of cuDNN's convolutions against CubeCL's and the CPU's, on the
//! shapes a training step has (7x7 stride 2, 3x3 on reflection-padded inputs, 1x1 stride 2,
//! a depthwise 3x3), batch 1 and 12, inputs NCHW and NHWC in memory. Strict f32: TF32's
//! rounding is the golden tests' tolerance, not this test's.
//!
//! `cargo test --release -p model --features cuda --test cudnn -- --ignored` on a card.
#![cfg(feature = "cuda")]

use burn::backend::Autodiff;
use burn::tensor::backend::Backend;
use burn::tensor::module::conv2d;
use burn::tensor::ops::ConvOptions;
use burn::tensor::{Tensor, TensorData};
use cudnn_backend::{ConvEngine, Settings};

/// One convolution: input N x C x H x W, K filters of R x R.
#[derive(Clone, Copy, Debug)]
struct Case {
    n: usize,
    c: usize,
    hw: [usize; 2],
    k: usize,
    r: usize,
    stride: usize,
    padding: usize,
    groups: usize,
    /// The input is a reflection-padded tensor (a concatenation, as the decoder's).
    reflect: bool,
    /// The input is NHWC in memory, seen as NCHW.
    nhwc: bool,
}

/// What a backend computed: y, dx, dw, db as host vectors.
struct Result4([Vec<f32>; 4]);

/// `len` values uniform in [-1, 1), the same for every backend.
fn random(len: usize, seed: u64) -> Vec<f32> {
    let mut state = seed.wrapping_mul(6364136223846793005) | 1;
    (0..len)
        .map(|_| {
            state = state
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            (state >> 40) as f32 / (1u64 << 23) as f32 - 1.0
        })
        .collect()
}

impl Case {
    /// The output's elements.
    fn output_len(&self) -> usize {
        let side = |s: usize| {
            let input = s + if self.reflect { 2 } else { 0 };
            (input + 2 * self.padding - self.r) / self.stride + 1
        };
        self.n * self.k * side(self.hw[0]) * side(self.hw[1])
    }
}

fn reflect_pad<B: Backend>(x: Tensor<B, 4>) -> Tensor<B, 4> {
    let [_, _, h, w] = x.dims();
    let rows = Tensor::cat(
        vec![x.clone().narrow(2, 1, 1), x.clone(), x.narrow(2, h - 2, 1)],
        2,
    );
    Tensor::cat(
        vec![
            rows.clone().narrow(3, 1, 1),
            rows.clone(),
            rows.narrow(3, w - 2, 1),
        ],
        3,
    )
}

fn run<B: Backend>(case: Case, inputs: &[Vec<f32>; 4], device: &B::Device) -> Result4 {
    type A<B> = Autodiff<B>;
    let Case {
        n,
        c,
        hw: [h, w],
        k,
        r,
        ..
    } = case;
    let [xv, wv, bv, rv] = inputs;
    let x = match case.nhwc {
        true => Tensor::<A<B>, 4>::from_data(TensorData::new(xv.clone(), [n, h, w, c]), device)
            .require_grad(),
        false => Tensor::<A<B>, 4>::from_data(TensorData::new(xv.clone(), [n, c, h, w]), device)
            .require_grad(),
    };
    let input = if case.nhwc {
        x.clone().permute([0, 3, 1, 2])
    } else {
        x.clone()
    };
    let input = if case.reflect {
        reflect_pad(input)
    } else {
        input
    };
    let weight = Tensor::<A<B>, 4>::from_data(
        TensorData::new(wv.clone(), [k, c / case.groups, r, r]),
        device,
    )
    .require_grad();
    let bias =
        Tensor::<A<B>, 1>::from_data(TensorData::new(bv.clone(), [k]), device).require_grad();
    let options = ConvOptions::new([case.stride; 2], [case.padding; 2], [1, 1], case.groups);
    let y = conv2d(input, weight.clone(), Some(bias.clone()), options);
    let upstream = Tensor::<A<B>, 4>::from_data(TensorData::new(rv.clone(), y.dims()), device);
    let grads = (y.clone() * upstream).sum().backward();
    let host = |t: Tensor<B, 4>| t.into_data().convert::<f32>().to_vec::<f32>().unwrap();
    let dx = x.grad(&grads).unwrap();
    let dx = if case.nhwc {
        dx.permute([0, 3, 1, 2])
    } else {
        dx
    };
    Result4([
        host(y.inner()),
        host(dx),
        host(weight.grad(&grads).unwrap()),
        bias.grad(&grads)
            .unwrap()
            .into_data()
            .to_vec::<f32>()
            .unwrap(),
    ])
}

fn relative_l2(a: &[f32], b: &[f32]) -> f64 {
    assert_eq!(a.len(), b.len());
    let diff: f64 = a.iter().zip(b).map(|(x, y)| ((x - y) as f64).powi(2)).sum();
    let norm: f64 = b.iter().map(|y| (*y as f64).powi(2)).sum();
    (diff / norm.max(1e-30)).sqrt()
}

fn cases() -> Vec<Case> {
    let base = Case {
        n: 1,
        c: 3,
        hw: [64, 96],
        k: 16,
        r: 7,
        stride: 2,
        padding: 3,
        groups: 1,
        reflect: false,
        nhwc: false,
    };
    let mut cases = Vec::new();
    for n in [1, 12] {
        for nhwc in [false, true] {
            cases.push(Case { n, nhwc, ..base });
            cases.push(Case {
                n,
                nhwc,
                c: 32,
                hw: [24, 40],
                k: 16,
                r: 3,
                stride: 1,
                padding: 0,
                reflect: true,
                ..base
            });
            cases.push(Case {
                n,
                nhwc,
                c: 32,
                hw: [24, 40],
                k: 64,
                r: 1,
                stride: 2,
                padding: 0,
                ..base
            });
            cases.push(Case {
                n,
                nhwc,
                c: 32,
                hw: [24, 40],
                k: 32,
                r: 3,
                stride: 1,
                padding: 1,
                groups: 32,
                ..base
            });
        }
    }
    cases
}

#[test]
#[ignore = "needs a CUDA device"]
fn cudnn_passes_match_cubecl_and_the_cpu() {
    cudnn_backend::configure(Settings {
        engine: ConvEngine::Cudnn,
        tf32: false,
        cache_dir: None,
    })
    .unwrap();
    println!("{}", cudnn_backend::describe());
    let gpu = cubecl::cuda::CudaDevice::new(0);
    for (i, case) in cases().into_iter().enumerate() {
        let Case {
            n,
            c,
            hw: [h, w],
            k,
            r,
            ..
        } = case;
        let seed = 4 * i as u64;
        let inputs = [
            random(n * c * h * w, seed),
            random(k * c / case.groups * r * r, seed + 1),
            random(k, seed + 2),
            random(case.output_len(), seed + 3),
        ];
        let before = cudnn_backend::counts();
        let cpu = run::<model::backend::Cpu>(case, &inputs, &Default::default());
        let cubecl = run::<cudnn_backend::Inner>(case, &inputs, &gpu);
        let cudnn = run::<model::backend::Cuda>(case, &inputs, &gpu);
        let after = cudnn_backend::counts();
        for (p, name) in ["y", "dx", "dw", "db"].iter().enumerate() {
            let (ours, theirs) = (
                relative_l2(&cudnn.0[p], &cpu.0[p]),
                relative_l2(&cubecl.0[p], &cpu.0[p]),
            );
            println!("{case:?} {name}: cudnn {ours:.2e}, cubecl {theirs:.2e} against the cpu");
            assert!(
                ours < 1e-5,
                "{case:?} {name}: cuDNN is {ours:.2e} from the CPU"
            );
        }
        for pass in 0..3 {
            assert!(
                after.cudnn[pass] > before.cudnn[pass],
                "{case:?}: pass {pass} did not reach cuDNN: {after:?}"
            );
        }
        assert_eq!(
            after.cubecl, before.cubecl,
            "{case:?}: a pass fell back to CubeCL"
        );
    }
}
