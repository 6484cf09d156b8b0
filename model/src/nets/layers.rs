//! The small building blocks shared by the networks.

use burn::module::{Module, Param, RunningState};
use burn::nn::PaddingConfig2d;
use burn::nn::conv::{Conv2d, Conv2dConfig};
use burn::tensor::backend::Backend;
use burn::tensor::{Tensor, TensorData};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::cell::RefCell;

use crate::pad::reflection_pad;

/// The drop-path rates of stage `stage`'s blocks, of `blocks_per_stage`, under stochastic
/// depth `rate`: over the blocks of every stage in turn, they rise linearly from 0 to `rate`
/// at the last block, as timm's models space them (`torch.linspace(0, rate, blocks)`, split
/// by stage).
pub fn stage_drop_path_rates(rate: f64, blocks_per_stage: &[usize], stage: usize) -> Vec<f64> {
    let steps = blocks_per_stage
        .iter()
        .sum::<usize>()
        .saturating_sub(1)
        .max(1) as f64;
    let first = blocks_per_stage[..stage].iter().sum::<usize>();
    (first..first + blocks_per_stage[stage])
        .map(|i| rate * i as f64 / steps)
        .collect()
}

thread_local! {
    /// The generator of drop path's draws on this thread: the replica seeds it per batch
    /// ([`seed_drop_path`]). The host draws them, not the backend, so that they are the same on
    /// every backend and no other user of a backend's global generator (a network being
    /// initialised on another thread) can move them.
    static DROP_PATH_DRAWS: RefCell<ChaCha8Rng> = RefCell::new(ChaCha8Rng::seed_from_u64(0));
}

/// Restarts this thread's drop-path draws from `seed`.
pub fn seed_drop_path(seed: u64) {
    DROP_PATH_DRAWS.with(|draws| *draws.borrow_mut() = ChaCha8Rng::seed_from_u64(seed));
}

/// Stochastic depth (timm's `DropPath`) of a residual branch `x [B, ...]` in training: each
/// sample's branch is zeroed with probability `rate`, the kept ones scaled by `1 / (1 - rate)`
/// so that its expectation is unchanged. Outside training (no autodiff, as BatchNorm decides)
/// the identity.
pub fn drop_path<B: Backend, const D: usize>(x: Tensor<B, D>, rate: f64) -> Tensor<B, D> {
    if rate == 0.0 || !B::ad_enabled(&x.device()) {
        return x;
    }
    let keep = 1.0 - rate;
    let samples = x.dims()[0];
    let scales: Vec<f32> = DROP_PATH_DRAWS.with(|draws| {
        let mut draws = draws.borrow_mut();
        (0..samples)
            .map(|_| {
                if draws.random_bool(keep) {
                    (1.0 / keep) as f32
                } else {
                    0.0
                }
            })
            .collect()
    });
    let mut shape = [1; D];
    shape[0] = samples;
    let scales =
        Tensor::<B, D>::from_data(TensorData::new(scales, shape), (&x.device(), x.dtype()));
    x * scales
}

/// A 2-D convolution with symmetric zero padding.
pub fn conv2d<B: Backend>(
    channels: [usize; 2],
    kernel: usize,
    stride: usize,
    padding: usize,
    bias: bool,
    device: &B::Device,
) -> Conv2d<B> {
    Conv2dConfig::new(channels, [kernel, kernel])
        .with_stride([stride, stride])
        .with_padding(PaddingConfig2d::Explicit(
            padding, padding, padding, padding,
        ))
        .with_bias(bias)
        .init(device)
}

/// BatchNorm over channels with PyTorch's semantics, which burn's `BatchNorm` does not share:
/// the running variance is updated with the *unbiased* batch variance, and parameters carry
/// PyTorch's names (`weight`, `bias`, `running_mean`, `running_var`) so state dicts load as-is.
///
/// As everywhere in burn, the mode follows the backend: batch statistics (and a running-stat
/// update) under autodiff, running statistics otherwise (the teacher, evaluation, prediction).
#[derive(Module, Debug)]
pub struct BatchNorm2d<B: Backend> {
    /// Scale per channel (gamma).
    pub weight: Param<Tensor<B, 1>>,
    /// Shift per channel (beta).
    pub bias: Param<Tensor<B, 1>>,
    /// Running mean per channel, used outside training.
    pub running_mean: RunningState<Tensor<B, 1>>,
    /// Running (unbiased) variance per channel, used outside training.
    pub running_var: RunningState<Tensor<B, 1>>,
}

const BN_EPSILON: f64 = 1e-5;
const BN_MOMENTUM: f64 = 0.1;

impl<B: Backend> BatchNorm2d<B> {
    /// BatchNorm of `channels` channels as PyTorch initialises it: weight 1, bias 0, running mean
    /// 0, running variance 1.
    pub fn new(channels: usize, device: &B::Device) -> Self {
        Self {
            weight: Param::from_tensor(Tensor::ones([channels], device)),
            bias: Param::from_tensor(Tensor::zeros([channels], device)),
            running_mean: RunningState::new(Tensor::zeros([channels], device)),
            running_var: RunningState::new(Tensor::ones([channels], device)),
        }
    }

    /// Normalises as the affine map `x * a + b` per channel. In training the statistics are
    /// reduced over the free view `[groups, batch, channels, height * width]` (no transposed
    /// copy), and the variance centres on a *detached* mean: its gradient through the mean is
    /// `sum(x - mean) = 0` anyway, so detaching is exact and spares the backward pass the
    /// reductions of a broadcast subtraction. What is left to reduce backward is the
    /// gradient of `a` and of `b`: four reductions per layer instead of ten, which on the
    /// GPU backends is four kernels instead of ten.
    ///
    /// `x` holds `groups` batches stacked along its first axis, each normalised with its own
    /// statistics and updating the running ones in turn, exactly as `groups` separate calls
    /// would, in one pass: its kernels are launched once, not once per group.
    pub fn forward(&self, x: Tensor<B, 4>, groups: usize) -> Tensor<B, 4> {
        let [stacked, channels, height, width] = x.dims();
        let batch = stacked / groups;
        assert_eq!(
            batch * groups,
            stacked,
            "{stacked} samples in {groups} groups"
        );
        let x = x.reshape([groups, batch, channels, height * width]);
        let (mean, var) = if B::ad_enabled(&x.device()) {
            let mean = x.clone().mean_dim(3).mean_dim(1);
            let var = (x.clone() - mean.clone().detach())
                .square()
                .mean_dim(3)
                .mean_dim(1);
            let count = batch * height * width;
            let unbiased = var.clone().detach() * (count as f64 / (count.max(2) - 1) as f64);
            let (mut running_mean, mut running_var) = (
                self.running_mean.value_sync(),
                self.running_var.value_sync(),
            );
            let batch_mean = mean.clone().detach();
            for group in 0..groups {
                let of_group = |t: &Tensor<B, 4>| t.clone().narrow(0, group, 1).reshape([channels]);
                running_mean =
                    running_mean * (1.0 - BN_MOMENTUM) + of_group(&batch_mean) * BN_MOMENTUM;
                running_var = running_var * (1.0 - BN_MOMENTUM) + of_group(&unbiased) * BN_MOMENTUM;
            }
            self.running_mean.update(running_mean);
            self.running_var.update(running_var);
            (mean, var)
        } else {
            (
                self.running_mean.value().reshape([1, 1, channels, 1]),
                self.running_var.value().reshape([1, 1, channels, 1]),
            )
        };
        let a = self.weight.val().reshape([1, 1, channels, 1]) / (var + BN_EPSILON).sqrt();
        let b = self.bias.val().reshape([1, 1, channels, 1]) - mean * a.clone();
        (x * a + b).reshape([stacked, channels, height, width])
    }
}

/// Monodepth2's `Conv3x3`: reflection padding by one pixel, then a 3x3 convolution.
#[derive(Module, Debug)]
pub struct Conv3x3<B: Backend> {
    /// The unpadded 3x3 convolution.
    pub conv: Conv2d<B>,
}

impl<B: Backend> Conv3x3<B> {
    /// A 3x3 convolution from `channels[0]` to `channels[1]` channels, with fresh weights.
    pub fn new(channels: [usize; 2], bias: bool, device: &B::Device) -> Self {
        Self {
            conv: conv2d(channels, 3, 1, 0, bias, device),
        }
    }

    /// Zero weights (and bias): a head that starts out predicting nothing.
    pub fn zeroed(mut self) -> Self {
        let weight = self.conv.weight.val();
        self.conv.weight = Param::from_tensor(weight.zeros_like());
        self.conv.bias = self
            .conv
            .bias
            .map(|b| Param::from_tensor(b.val().zeros_like()));
        self
    }

    /// Reflection-pads `x` by one pixel and convolves it; keeps H and W.
    pub fn forward(&self, x: Tensor<B, 4>) -> Tensor<B, 4> {
        self.conv.forward(reflection_pad(x))
    }
}

/// Monodepth2's `ConvBlock`: `Conv3x3` then ELU.
#[derive(Module, Debug)]
pub struct ConvBlock<B: Backend> {
    /// The convolution before the ELU.
    pub conv: Conv3x3<B>,
}

impl<B: Backend> ConvBlock<B> {
    /// A block from `channels[0]` to `channels[1]` channels (with bias), with fresh weights.
    pub fn new(channels: [usize; 2], device: &B::Device) -> Self {
        Self {
            conv: Conv3x3::new(channels, true, device),
        }
    }

    /// Convolution then ELU; keeps H and W.
    pub fn forward(&self, x: Tensor<B, 4>) -> Tensor<B, 4> {
        elu(self.conv.forward(x))
    }
}

/// ELU with alpha 1, written so that its backward stays finite.
///
/// burn's `activation::elu` evaluates `exp(x)` everywhere and masks it afterwards: once a
/// pre-activation passes 88, `exp` overflows and its backward multiplies the masked-out zero
/// gradient by infinity, NaN. Exponentiating only the non-positive part avoids that.
pub fn elu<B: Backend, const D: usize>(x: Tensor<B, D>) -> Tensor<B, D> {
    let positive = x.clone().greater_elem(0.0);
    let exponential = x.clone().mask_fill(positive.clone(), 0.0).exp() - 1.0;
    exponential.mask_where(positive, x)
}

/// Nearest-neighbour upsampling by two, as `F.interpolate(scale_factor=2, mode="nearest")`.
/// Written as a broadcast so its backward exists on every backend.
pub fn upsample_nearest2<B: Backend>(x: Tensor<B, 4>) -> Tensor<B, 4> {
    let [b, c, h, w] = x.dims();
    x.reshape([b, c, h, 1, w, 1])
        .expand([b, c, h, 2, w, 2])
        .reshape([b, c, 2 * h, 2 * w])
}

/// A tensor of the given shape from host values, for tests and weight loading.
pub fn tensor_from<B: Backend, const D: usize>(
    values: Vec<f32>,
    shape: [usize; D],
    device: &B::Device,
) -> Tensor<B, D> {
    Tensor::from_data(TensorData::new(values, shape), device)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::backend::Cpu;
    use crate::train::to_host;
    use burn::backend::Autodiff;
    use burn::module::AutodiffModule;

    /// In training each sample's branch is dropped or scaled by 1/(1 - rate), about `rate`
    /// of them dropped, the same ones again after the same seed; outside training nothing
    /// changes. The rates rise linearly to the last block's.
    #[test]
    fn drop_path_drops_whole_samples_in_training_only() {
        type A = Autodiff<Cpu>;
        let device = Default::default();
        let x = Tensor::<A, 3>::ones([4000, 2, 3], &device);
        let dropped = |seed| {
            seed_drop_path(seed);
            to_host(drop_path(x.clone(), 0.25).inner().reshape([-1]))
        };
        let values = dropped(7);
        assert!(values.chunks(6).all(|sample| {
            sample.iter().all(|&v| v == 0.0) || sample.iter().all(|&v| v == 1.0 / 0.75)
        }));
        let kept = values.iter().filter(|&&v| v > 0.0).count() as f64 / values.len() as f64;
        assert!((kept - 0.75).abs() < 0.03, "kept {kept}");
        assert_eq!(values, dropped(7));
        assert_ne!(values, dropped(8));
        let eval = drop_path(x.inner(), 0.25);
        assert_eq!(to_host(eval.reshape([-1])), vec![1.0; 4000 * 6]);
        let rates = |stage| stage_drop_path_rates(0.2, &[1, 3, 1], stage);
        assert_eq!(rates(0), [0.0]);
        assert_eq!(rates(1), [0.05, 0.1, 0.15000000000000002]);
        assert_eq!(rates(2), [0.2]);
        assert_eq!(stage_drop_path_rates(0.2, &[1], 0), [0.0]);
    }

    /// Training mode normalises each group of the batch by its per-channel mean and biased
    /// variance and moves the running variance towards the unbiased one (PyTorch's
    /// semantics), group after group as separate calls would; eval mode uses the running
    /// statistics.
    #[test]
    fn batchnorm_matches_the_per_channel_formula() {
        type A = Autodiff<Cpu>;
        let device = Default::default();
        let (groups, n, c, h, w) = (2, 4, 3, 2, 5);
        let (gamma, beta) = ([1.5f32, -0.5, 2.0], [0.1f32, 0.2, -0.3]);
        let values: Vec<f32> = (0..n * c * h * w)
            .map(|i| ((i * 37 % 23) as f32 - 9.0) * 0.3 + (i / (h * w) % c) as f32)
            .collect();
        // Element `v` of channel `ch` normalised by `mean` and `var`, to within 1e-5.
        let assert_normalised = |y: f32, v: f32, ch: usize, mean: f64, var: f64| {
            let expected =
                (v as f64 - mean) / (var + BN_EPSILON).sqrt() * gamma[ch] as f64 + beta[ch] as f64;
            assert!((y as f64 - expected).abs() < 1e-5, "{y} vs {expected}");
        };
        let mut bn = BatchNorm2d::<A>::new(c, &device);
        bn.weight = Param::from_tensor(tensor_from(gamma.to_vec(), [c], &device));
        bn.bias = Param::from_tensor(tensor_from(beta.to_vec(), [c], &device));
        let x = tensor_from::<A, 4>(values.clone(), [n, c, h, w], &device);
        let y = bn
            .forward(x.clone(), groups)
            .into_data()
            .to_vec::<f32>()
            .unwrap();
        let running_mean = to_host(bn.running_mean.value_sync().inner());
        let running_var = to_host(bn.running_var.value_sync().inner());
        let per_group = n / groups;
        for ch in 0..c {
            let (mut expected_mean, mut expected_var) = (0.0, 1.0);
            for group in 0..groups {
                let idx: Vec<usize> = (group * per_group..(group + 1) * per_group)
                    .flat_map(|b| (0..h * w).map(move |p| (b * c + ch) * h * w + p))
                    .collect();
                let count = idx.len() as f64;
                let mean = idx.iter().map(|&i| values[i] as f64).sum::<f64>() / count;
                let var = idx
                    .iter()
                    .map(|&i| (values[i] as f64 - mean).powi(2))
                    .sum::<f64>()
                    / count;
                for &i in &idx {
                    assert_normalised(y[i], values[i], ch, mean, var);
                }
                let unbiased = var * count / (count - 1.0);
                expected_mean = (1.0 - BN_MOMENTUM) * expected_mean + BN_MOMENTUM * mean;
                expected_var = (1.0 - BN_MOMENTUM) * expected_var + BN_MOMENTUM * unbiased;
            }
            assert!((running_mean[ch] as f64 - expected_mean).abs() < 1e-5);
            assert!((running_var[ch] as f64 - expected_var).abs() < 1e-5);
        }

        // Without autodiff: the running statistics.
        let eval = bn.valid();
        let y = eval
            .forward(x.inner(), groups)
            .into_data()
            .to_vec::<f32>()
            .unwrap();
        let running_mean = to_host(eval.running_mean.value());
        let running_var = to_host(eval.running_var.value());
        for (i, &v) in values.iter().enumerate() {
            let ch = i / (h * w) % c;
            assert_normalised(y[i], v, ch, running_mean[ch] as f64, running_var[ch] as f64);
        }
    }
}
