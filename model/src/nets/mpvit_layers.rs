//! The building blocks of MPViT (the SRD authors' `networks/mpvit.py`, behaviour as pinned
//! down in the golden set's `SRD_NETS.md`, "Behaviour that is easy to get wrong: MPViT"):
//! convolutions with BatchNorm and Hardswish, the inverted residual block, and the
//! transformer layer with factorized attention and convolutional position encodings.
//!
//! Field names follow the authors' modules, so their state-dict keys map onto these paths by
//! a few renames ([`super::mpvit::load_mpvit`]).

use burn::module::Module;
use burn::nn::conv::{Conv2d, Conv2dConfig};
use burn::nn::{LayerNorm, LayerNormConfig, Linear, LinearConfig, PaddingConfig2d};
use burn::tensor::Tensor;
use burn::tensor::activation::{gelu, hard_swish, softmax};
use burn::tensor::backend::Backend;

use super::layers::{BatchNorm2d, conv2d, drop_path};

/// The attention blocks' LayerNorms use eps 1e-6 (the authors' `partial(nn.LayerNorm,
/// eps=1e-6)`), not PyTorch's default; the spec warns that 1e-5 moves the outputs by only
/// 2e-5, so a golden test alone would hardly notice.
pub const LAYER_NORM_EPSILON: f64 = 1e-6;

/// Window sizes of the convolutional relative position encoding and how many heads each
/// covers, in head order (the authors' `crpe_window={3: 2, 5: 3, 7: 3}`): 8 heads in all.
pub const CRPE_WINDOWS: [(usize, usize); 3] = [(3, 2), (5, 3), (7, 3)];

/// The number of heads [`CRPE_WINDOWS`] splits: the only head count the authors' code runs.
pub const CRPE_HEADS: usize = 8;

/// A depthwise `kernel`x`kernel` convolution over `channels` with "same" zero padding.
pub fn depthwise<B: Backend>(
    channels: usize,
    kernel: usize,
    stride: usize,
    bias: bool,
    device: &B::Device,
) -> Conv2d<B> {
    let pad = kernel / 2;
    Conv2dConfig::new([channels, channels], [kernel, kernel])
        .with_stride([stride, stride])
        .with_padding(PaddingConfig2d::Explicit(pad, pad, pad, pad))
        .with_groups(channels)
        .with_bias(bias)
        .init(device)
}

/// The authors' `Conv2d_BN`: a convolution without bias, BatchNorm, and optionally Hardswish.
#[derive(Module, Debug)]
pub struct ConvBn<B: Backend> {
    /// The convolution (no bias: the BN shifts).
    pub conv: Conv2d<B>,
    /// Its BatchNorm.
    pub bn: BatchNorm2d<B>,
    /// Whether Hardswish follows (`act_layer=nn.Hardswish`), else identity.
    pub act: bool,
}

impl<B: Backend> ConvBn<B> {
    /// From `channels[0]` to `channels[1]`, `kernel` square with zero padding `kernel / 2`.
    pub fn new(
        channels: [usize; 2],
        kernel: usize,
        stride: usize,
        act: bool,
        device: &B::Device,
    ) -> Self {
        Self {
            conv: conv2d(channels, kernel, stride, kernel / 2, false, device),
            bn: BatchNorm2d::new(channels[1], device),
            act,
        }
    }

    /// Convolution, BN, then Hardswish if configured.
    pub fn forward(&self, x: Tensor<B, 4>) -> Tensor<B, 4> {
        let x = self.bn.forward(self.conv.forward(x), 1);
        if self.act { hard_swish(x) } else { x }
    }
}

/// One patch embedding (the authors' `DWCPatchEmbed`, whose `patch_conv` is a
/// `DWConv2d_BN`): depthwise 3x3 without bias, pointwise 1x1 without bias, BN, Hardswish.
#[derive(Module, Debug)]
pub struct DwConvBn<B: Backend> {
    /// The depthwise 3x3 (stride 2 in a stage's first path).
    pub dwconv: Conv2d<B>,
    /// The pointwise 1x1.
    pub pwconv: Conv2d<B>,
    /// BatchNorm after the pointwise convolution.
    pub bn: BatchNorm2d<B>,
}

impl<B: Backend> DwConvBn<B> {
    /// An embedding of `channels` channels to as many.
    pub fn new(channels: usize, stride: usize, device: &B::Device) -> Self {
        Self {
            dwconv: depthwise(channels, 3, stride, false, device),
            pwconv: conv2d([channels, channels], 1, 1, 0, false, device),
            bn: BatchNorm2d::new(channels, device),
        }
    }

    /// Depthwise, pointwise, BN, Hardswish.
    pub fn forward(&self, x: Tensor<B, 4>) -> Tensor<B, 4> {
        let x = self.pwconv.forward(self.dwconv.forward(x));
        hard_swish(self.bn.forward(x, 1))
    }
}

/// The authors' `ResBlock` (`InvRes`), the convolutional path of an MHCA stage:
/// `x + conv2(hardswish(norm(dwconv(conv1(x)))))`.
#[derive(Module, Debug)]
pub struct ResBlock<B: Backend> {
    /// 1x1 Conv-BN-Hardswish.
    pub conv1: ConvBn<B>,
    /// Depthwise 3x3 without bias.
    pub dwconv: Conv2d<B>,
    /// BatchNorm after the depthwise convolution.
    pub norm: BatchNorm2d<B>,
    /// 1x1 Conv-BN without activation.
    pub conv2: ConvBn<B>,
}

impl<B: Backend> ResBlock<B> {
    /// A block over `channels` (hidden width = `channels`, as the authors build it).
    pub fn new(channels: usize, device: &B::Device) -> Self {
        Self {
            conv1: ConvBn::new([channels, channels], 1, 1, true, device),
            dwconv: depthwise(channels, 3, 1, false, device),
            norm: BatchNorm2d::new(channels, device),
            conv2: ConvBn::new([channels, channels], 1, 1, false, device),
        }
    }

    /// The residual block; keeps the shape.
    pub fn forward(&self, x: Tensor<B, 4>) -> Tensor<B, 4> {
        let feat = self.dwconv.forward(self.conv1.forward(x.clone()));
        let feat = hard_swish(self.norm.forward(feat, 1));
        x + self.conv2.forward(feat)
    }
}

/// The convolutional relative position encoding (`ConvRelPosEnc`): depthwise convolutions of
/// `v` laid out as an image (channel = head * Ch + c), one per group of heads in
/// [`CRPE_WINDOWS`], multiplying the **unscaled** `q`.
#[derive(Module, Debug)]
pub struct ConvRelPosEnc<B: Backend> {
    /// One depthwise convolution (with bias) per window, in head order (`conv_list`).
    pub conv_list: Vec<Conv2d<B>>,
}

impl<B: Backend> ConvRelPosEnc<B> {
    /// The encoding for heads of `head_dim` channels each.
    pub fn new(head_dim: usize, device: &B::Device) -> Self {
        Self {
            conv_list: CRPE_WINDOWS
                .iter()
                .map(|&(window, heads)| depthwise(heads * head_dim, window, 1, true, device))
                .collect(),
        }
    }

    /// `q ⊙ conv(v)` for `q`, `v` `[B, heads, N, Ch]` of an `h` x `w` map.
    pub fn forward(&self, q: Tensor<B, 4>, v: Tensor<B, 4>, [h, w]: [usize; 2]) -> Tensor<B, 4> {
        let [b, heads, n, ch] = v.dims();
        let image = v.swap_dims(2, 3).reshape([b, heads * ch, h, w]);
        let splits = CRPE_WINDOWS.iter().map(|&(_, k)| k * ch).collect();
        let convolved: Vec<_> = image
            .split_with_sizes(splits, 1)
            .into_iter()
            .zip(&self.conv_list)
            .map(|(part, conv)| conv.forward(part))
            .collect();
        let conv_v = Tensor::cat(convolved, 1)
            .reshape([b, heads, ch, n])
            .swap_dims(2, 3);
        q * conv_v
    }
}

/// Factorized attention (`FactorAtt_ConvRelPosEnc`) without its shared position encoding:
/// `proj(Ch^-0.5 · q (softmax_N(k)ᵀ v) + crpe(q, v))`.
#[derive(Module, Debug)]
pub struct FactorAtt<B: Backend> {
    /// Tokens to q, k, v (with bias), laid out `(3, heads, Ch)` along the features.
    pub qkv: Linear<B>,
    /// The output projection.
    pub proj: Linear<B>,
    /// Heads (8: see [`CRPE_HEADS`]).
    pub num_heads: usize,
}

impl<B: Backend> FactorAtt<B> {
    /// Attention over `dim` features in `num_heads` heads.
    pub fn new(dim: usize, num_heads: usize, device: &B::Device) -> Self {
        Self {
            qkv: LinearConfig::new(dim, 3 * dim).init(device),
            proj: LinearConfig::new(dim, dim).init(device),
            num_heads,
        }
    }

    /// Tokens `[B, N, C]` of an `h` x `w` map to as many, with the encoder's `crpe`.
    pub fn forward(
        &self,
        x: Tensor<B, 3>,
        crpe: &ConvRelPosEnc<B>,
        size: [usize; 2],
    ) -> Tensor<B, 3> {
        let [b, n, c] = x.dims();
        let (heads, ch) = (self.num_heads, c / self.num_heads);
        // [B, N, 3, heads, Ch] -> [3, B, heads, N, Ch]
        let qkv = self
            .qkv
            .forward(x)
            .reshape([b, n, 3, heads, ch])
            .permute([2, 0, 3, 1, 4]);
        let [q, k, v] = [0, 1, 2].map(|i| qkv.clone().narrow(0, i, 1).reshape([b, heads, n, ch]));
        // Softmax over the tokens, not the channels: this is what makes it linear in N.
        let k_softmax = softmax(k, 2);
        let context = k_softmax.swap_dims(2, 3).matmul(v.clone()); // [B, heads, Ch, Ch]
        let factor = q.clone().matmul(context);
        let crpe = crpe.forward(q, v, size);
        let x = factor * (ch as f64).powf(-0.5) + crpe;
        self.proj.forward(x.swap_dims(1, 2).reshape([b, n, c]))
    }
}

/// The feed-forward network (`Mlp`): Linear, exact (erf) GELU, Linear.
#[derive(Module, Debug)]
pub struct Mlp<B: Backend> {
    /// `dim` -> `dim * mlp_ratio`.
    pub fc1: Linear<B>,
    /// Back to `dim`.
    pub fc2: Linear<B>,
}

impl<B: Backend> Mlp<B> {
    /// An MLP over `dim` features with `hidden` hidden ones.
    pub fn new(dim: usize, hidden: usize, device: &B::Device) -> Self {
        Self {
            fc1: LinearConfig::new(dim, hidden).init(device),
            fc2: LinearConfig::new(hidden, dim).init(device),
        }
    }

    /// `fc2(gelu(fc1(x)))`.
    pub fn forward(&self, x: Tensor<B, 3>) -> Tensor<B, 3> {
        self.fc2.forward(gelu(self.fc1.forward(x)))
    }
}

/// One transformer layer (`MHCABlock`) without the position encodings it shares with the
/// other layers of its encoder: `x + att(LN1 x)`, then `x + mlp(LN2 x)`.
#[derive(Module, Debug)]
pub struct MhcaBlock<B: Backend> {
    /// The factorized attention (`factoratt_crpe`).
    pub factoratt_crpe: FactorAtt<B>,
    /// The feed-forward network.
    pub mlp: Mlp<B>,
    /// LayerNorm before the attention.
    pub norm1: LayerNorm<B>,
    /// LayerNorm before the MLP.
    pub norm2: LayerNorm<B>,
    /// Stochastic depth of both residual branches in training.
    pub drop_path: f64,
}

impl<B: Backend> MhcaBlock<B> {
    /// A layer over `dim` features whose branches drop at `drop_path` in training.
    pub fn new(
        dim: usize,
        num_heads: usize,
        mlp_ratio: usize,
        drop_path: f64,
        device: &B::Device,
    ) -> Self {
        let norm = || {
            LayerNormConfig::new(dim)
                .with_epsilon(LAYER_NORM_EPSILON)
                .init(device)
        };
        Self {
            factoratt_crpe: FactorAtt::new(dim, num_heads, device),
            mlp: Mlp::new(dim, dim * mlp_ratio, device),
            norm1: norm(),
            norm2: norm(),
            drop_path,
        }
    }

    /// Tokens `[B, N, C]` (already position-encoded) to as many.
    pub fn forward(
        &self,
        x: Tensor<B, 3>,
        crpe: &ConvRelPosEnc<B>,
        size: [usize; 2],
    ) -> Tensor<B, 3> {
        let attended = self
            .factoratt_crpe
            .forward(self.norm1.forward(x.clone()), crpe, size);
        let x = x + drop_path(attended, self.drop_path);
        x.clone() + drop_path(self.mlp.forward(self.norm2.forward(x)), self.drop_path)
    }
}

/// One path's transformer (`MHCAEncoder`): its layers, and the two position encodings that
/// **all** of them re-apply (the authors pass one `cpe` and one `crpe` to every layer).
#[derive(Module, Debug)]
pub struct MhcaEncoder<B: Backend> {
    /// The convolutional position encoding (`ConvPosEnc.proj`): `x + dwconv3x3(x)`, with bias.
    pub cpe: Conv2d<B>,
    /// The convolutional relative position encoding inside the attention.
    pub crpe: ConvRelPosEnc<B>,
    /// The layers (`MHCA_layers`).
    pub mhca_layers: Vec<MhcaBlock<B>>,
}

impl<B: Backend> MhcaEncoder<B> {
    /// One layer per drop-path rate of `drop_paths`, over `dim` features in `num_heads` heads.
    pub fn new(
        dim: usize,
        drop_paths: &[f64],
        num_heads: usize,
        mlp_ratio: usize,
        device: &B::Device,
    ) -> Self {
        assert_eq!(
            num_heads, CRPE_HEADS,
            "MPViT's relative position encoding splits exactly {CRPE_HEADS} heads"
        );
        assert_eq!(
            dim % num_heads,
            0,
            "{dim} channels do not split into {num_heads} heads"
        );
        Self {
            cpe: depthwise(dim, 3, 1, true, device),
            crpe: ConvRelPosEnc::new(dim / num_heads, device),
            mhca_layers: drop_paths
                .iter()
                .map(|&rate| MhcaBlock::new(dim, num_heads, mlp_ratio, rate, device))
                .collect(),
        }
    }

    /// A map `[B, C, H, W]` to as many.
    pub fn forward(&self, x: Tensor<B, 4>) -> Tensor<B, 4> {
        let [b, c, h, w] = x.dims();
        self.mhca_layers.iter().fold(x, |x, layer| {
            let x = x.clone() + self.cpe.forward(x);
            let tokens = x.reshape([b, c, h * w]).swap_dims(1, 2);
            let tokens = layer.forward(tokens, &self.crpe, [h, w]);
            tokens.swap_dims(1, 2).reshape([b, c, h, w])
        })
    }
}
