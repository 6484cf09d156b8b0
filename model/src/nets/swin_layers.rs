//! The building blocks of the Swin Transformer (the SRD authors' `networks/swin_transformer.py`,
//! behaviour as pinned down in the golden set's `SRD_NETS.md`, "Behaviour that is easy to get
//! wrong: Swin"): patch embedding, window attention with its relative position bias, the
//! (shifted-)window block and patch merging.
//!
//! Maps are kept channels-last, `[B, H, W, C]`, between the blocks: the LayerNorms and
//! Linears act on the last axis, and windows are cut without transposes. Field names follow
//! the authors' modules, so their state-dict keys map onto these paths by a few renames
//! ([`super::swin::load_swin`]).

use burn::module::{Module, Param};
use burn::nn::conv::{Conv2d, Conv2dConfig};
use burn::nn::{LayerNorm, LayerNormConfig, Linear, LinearConfig};
use burn::tensor::activation::softmax;
use burn::tensor::backend::Backend;
use burn::tensor::ops::PadMode;
use burn::tensor::{Distribution, Int, Tensor, TensorData};

use super::layers::drop_path;
use super::mpvit_layers::Mlp;

/// Every Swin LayerNorm uses PyTorch's default eps (the authors' `nn.LayerNorm`), unlike
/// MPViT's 1e-6.
pub const LAYER_NORM_EPSILON: f64 = 1e-5;

/// What the attention mask adds between tokens of different regions of a shifted window: the
/// authors' `-100`, not `-inf` (a token alone in its region still sees the others a little).
pub const MASK_VALUE: f32 = -100.0;

/// A LayerNorm over `dim` features with [`LAYER_NORM_EPSILON`].
pub fn layer_norm<B: Backend>(dim: usize, device: &B::Device) -> LayerNorm<B> {
    LayerNormConfig::new(dim)
        .with_epsilon(LAYER_NORM_EPSILON)
        .init(device)
}

/// Zero-pads `[B, H, W, C]` on the bottom and right to `[B, hp, wp, C]`.
fn pad_to<B: Backend>(x: Tensor<B, 4>, [hp, wp]: [usize; 2]) -> Tensor<B, 4> {
    let [_, h, w, _] = x.dims();
    if (h, w) == (hp, wp) {
        return x;
    }
    x.pad([(0, hp - h), (0, wp - w), (0, 0)], PadMode::Constant(0.0))
}

/// The relative position index of a `window` x `window` window, row-major `[N * N]` with
/// `N = window²`: entry (i, j) is `(Δy + w - 1) · (2w - 1) + (Δx + w - 1)`, Δ = position of
/// query i − position of key j (the authors' `relative_position_index` buffer).
pub fn relative_position_index(window: usize) -> Vec<i32> {
    let n = window * window;
    let w = window as i32;
    let position = |t: usize| ((t / window) as i32, (t % window) as i32);
    (0..n * n)
        .map(|ij| {
            let ((yi, xi), (yj, xj)) = (position(ij / n), position(ij % n));
            (yi - yj + w - 1) * (2 * w - 1) + (xi - xj + w - 1)
        })
        .collect()
}

/// The shifted windows' attention mask `[nW, N, N]` for a padded `hp` x `wp` map: 0 between
/// tokens of the same region, [`MASK_VALUE`] otherwise. Each axis has the regions
/// `[0, len - window)`, `[len - window, len - shift)` and `[len - shift, len)` of the rolled
/// map (the authors' `img_mask` slices), so tokens the roll wrapped around never mix.
pub fn shift_mask(hp: usize, wp: usize, window: usize, shift: usize) -> Vec<f32> {
    let region = |i: usize, len: usize| {
        if i < len - window {
            0
        } else if i < len - shift {
            1
        } else {
            2
        }
    };
    let n = window * window;
    let mut mask = Vec::with_capacity(hp / window * wp / window * n * n);
    for wy in 0..hp / window {
        for wx in 0..wp / window {
            let label = |t: usize| {
                let (y, x) = (wy * window + t / window, wx * window + t % window);
                region(y, hp) * 3 + region(x, wp)
            };
            let labels: Vec<usize> = (0..n).map(label).collect();
            for &li in &labels {
                mask.extend(
                    labels
                        .iter()
                        .map(|&lj| if li == lj { 0.0 } else { MASK_VALUE }),
                );
            }
        }
    }
    mask
}

/// `[B, Hp, Wp, C]` to its windows `[B · nW, window², C]`, row-major per sample.
fn window_partition<B: Backend>(x: Tensor<B, 4>, window: usize) -> Tensor<B, 3> {
    let [b, hp, wp, c] = x.dims();
    x.reshape([b, hp / window, window, wp / window, window, c])
        .permute([0, 1, 3, 2, 4, 5])
        .reshape([b * (hp / window) * (wp / window), window * window, c])
}

/// The inverse of [`window_partition`], back to `[B, Hp, Wp, C]`.
fn window_reverse<B: Backend>(
    windows: Tensor<B, 3>,
    window: usize,
    [b, hp, wp, c]: [usize; 4],
) -> Tensor<B, 4> {
    windows
        .reshape([b, hp / window, wp / window, window, window, c])
        .permute([0, 1, 3, 2, 4, 5])
        .reshape([b, hp, wp, c])
}

/// The patch embedding (`PatchEmbed`): zero-pad bottom/right to a multiple of the patch, a
/// `patch` x `patch` convolution with stride `patch` and bias, then LayerNorm.
#[derive(Module, Debug)]
pub struct PatchEmbed<B: Backend> {
    /// The patch projection.
    pub proj: Conv2d<B>,
    /// LayerNorm over the embedding (`patch_norm=True`).
    pub norm: LayerNorm<B>,
    /// The patch size.
    pub patch_size: usize,
}

impl<B: Backend> PatchEmbed<B> {
    /// Patches of `patch` pixels of 3-channel images to `embed_dim` features.
    pub fn new(patch: usize, embed_dim: usize, device: &B::Device) -> Self {
        Self {
            proj: Conv2dConfig::new([3, embed_dim], [patch, patch])
                .with_stride([patch, patch])
                .init(device),
            norm: layer_norm(embed_dim, device),
            patch_size: patch,
        }
    }

    /// Images `[B, 3, H, W]` to tokens `[B, ⌈H/p⌉, ⌈W/p⌉, C]`.
    pub fn forward(&self, x: Tensor<B, 4>) -> Tensor<B, 4> {
        let [_, _, h, w] = x.dims();
        let p = self.patch_size;
        let x = if h % p != 0 || w % p != 0 {
            let (pad_h, pad_w) = (h.next_multiple_of(p) - h, w.next_multiple_of(p) - w);
            x.pad((0, pad_w, 0, pad_h), PadMode::Constant(0.0))
        } else {
            x
        };
        self.norm
            .forward(self.proj.forward(x).permute([0, 2, 3, 1]))
    }
}

/// Window multi-head self-attention with a relative position bias (`WindowAttention`).
#[derive(Module, Debug)]
pub struct WindowAttention<B: Backend> {
    /// Tokens to q, k, v (with bias), laid out `(3, heads, head_dim)` along the features.
    pub qkv: Linear<B>,
    /// The output projection.
    pub proj: Linear<B>,
    /// One bias per relative offset and head, `[(2w - 1)², heads]`.
    pub relative_position_bias_table: Param<Tensor<B, 2>>,
    /// Heads.
    pub num_heads: usize,
    /// The window side `w`.
    pub window_size: usize,
}

impl<B: Backend> WindowAttention<B> {
    /// Attention over `dim` features in `num_heads` heads within `window` x `window` windows.
    pub fn new(dim: usize, num_heads: usize, window: usize, device: &B::Device) -> Self {
        assert_eq!(dim % num_heads, 0, "{dim} features in {num_heads} heads");
        let offsets = (2 * window - 1) * (2 * window - 1);
        let table = Tensor::random(
            [offsets, num_heads],
            Distribution::Normal(0.0, 0.02),
            device,
        );
        Self {
            qkv: LinearConfig::new(dim, 3 * dim).init(device),
            proj: LinearConfig::new(dim, dim).init(device),
            relative_position_bias_table: Param::from_tensor(table),
            num_heads,
            window_size: window,
        }
    }

    /// The bias `[1, heads, N, N]`: bias[h, i, j] = table[index[i, j], h].
    fn bias(&self) -> Tensor<B, 4> {
        let table = self.relative_position_bias_table.val();
        let n = self.window_size * self.window_size;
        let index = TensorData::new(relative_position_index(self.window_size), [n * n]);
        let index = Tensor::<B, 1, Int>::from_data(index, &table.device());
        table
            .select(0, index)
            .reshape([n, n, self.num_heads])
            .permute([2, 0, 1])
            .unsqueeze()
    }

    /// Windows `[B · nW, N, C]` to as many, with the shifted windows' `mask` `[nW, N, N]`.
    pub fn forward(&self, x: Tensor<B, 3>, mask: Option<&Tensor<B, 3>>) -> Tensor<B, 3> {
        let [bw, n, c] = x.dims();
        let (heads, head_dim) = (self.num_heads, c / self.num_heads);
        // [B·nW, N, 3, heads, hd] -> [3, B·nW, heads, N, hd]
        let qkv = self
            .qkv
            .forward(x)
            .reshape([bw, n, 3, heads, head_dim])
            .permute([2, 0, 3, 1, 4]);
        let [q, k, v] = [0, 1, 2].map(|i| {
            qkv.clone()
                .narrow(0, i, 1)
                .reshape([bw, heads, n, head_dim])
        });
        let q = q * (head_dim as f64).powf(-0.5);
        let attn = q.matmul(k.swap_dims(2, 3)) + self.bias();
        // The mask comes after the bias, per window of every sample.
        let attn = match mask {
            Some(mask) => {
                let windows = mask.dims()[0];
                let masked = attn.reshape([bw / windows, windows, heads, n, n])
                    + mask.clone().reshape([1, windows, 1, n, n]);
                masked.reshape([bw, heads, n, n])
            }
            None => attn,
        };
        let x = softmax(attn, 3)
            .matmul(v)
            .swap_dims(1, 2)
            .reshape([bw, n, c]);
        self.proj.forward(x)
    }
}

/// One Swin block (`SwinTransformerBlock`): window attention, shifted by `shift` in odd
/// blocks, then the MLP, each with a residual.
#[derive(Module, Debug)]
pub struct SwinBlock<B: Backend> {
    /// LayerNorm before the attention.
    pub norm1: LayerNorm<B>,
    /// The window attention.
    pub attn: WindowAttention<B>,
    /// LayerNorm before the MLP.
    pub norm2: LayerNorm<B>,
    /// The feed-forward network (exact GELU).
    pub mlp: Mlp<B>,
    /// The cyclic shift (0, or half the window).
    pub shift: usize,
    /// Stochastic depth of both residual branches in training.
    pub drop_path: f64,
}

impl<B: Backend> SwinBlock<B> {
    /// A block over `dim` features with `hidden` MLP features.
    pub fn new(
        dim: usize,
        num_heads: usize,
        [window, shift]: [usize; 2],
        hidden: usize,
        drop_path: f64,
        device: &B::Device,
    ) -> Self {
        assert!(
            shift < window,
            "the shift {shift} must be below the window {window}"
        );
        Self {
            norm1: layer_norm(dim, device),
            attn: WindowAttention::new(dim, num_heads, window, device),
            norm2: layer_norm(dim, device),
            mlp: Mlp::new(dim, hidden, device),
            shift,
            drop_path,
        }
    }

    /// A map `[B, H, W, C]` to as many; `mask` is the stage's, for shifted blocks.
    pub fn forward(&self, x: Tensor<B, 4>, mask: Option<&Tensor<B, 3>>) -> Tensor<B, 4> {
        let [b, h, w, c] = x.dims();
        let window = self.attn.window_size;
        let padded = [h.next_multiple_of(window), w.next_multiple_of(window)];
        // Padding comes after LN1, so padded tokens are zeros, and they are not masked (spec).
        let y = pad_to(self.norm1.forward(x.clone()), padded);
        // burn's `roll(s)` takes element i + s to i: the authors' `torch.roll(-s)`.
        let s = self.shift as isize;
        let y = if s > 0 { y.roll(&[s, s], &[1, 2]) } else { y };
        let mask = if s > 0 { mask } else { None };
        let attended = self.attn.forward(window_partition(y, window), mask);
        let y = window_reverse(attended, window, [b, padded[0], padded[1], c]);
        let y = if s > 0 { y.roll(&[-s, -s], &[1, 2]) } else { y };
        let x = x + drop_path(y.narrow(1, 0, h).narrow(2, 0, w), self.drop_path);
        let tokens = x.clone().reshape([b, h * w, c]);
        let mlp = self.mlp.forward(self.norm2.forward(tokens));
        x + drop_path(mlp.reshape([b, h, w, c]), self.drop_path)
    }
}

/// Patch merging (`PatchMerging`): each 2x2 neighbourhood, concatenated as
/// `[x(0,0), x(1,0), x(0,1), x(1,1)]` (row offset first), LayerNorm, then a Linear
/// 4C -> 2C without bias. Odd sizes are zero-padded.
#[derive(Module, Debug)]
pub struct PatchMerging<B: Backend> {
    /// LayerNorm over the 4C concatenation.
    pub norm: LayerNorm<B>,
    /// 4C -> 2C, no bias.
    pub reduction: Linear<B>,
}

impl<B: Backend> PatchMerging<B> {
    /// Merging of a `dim`-feature map.
    pub fn new(dim: usize, device: &B::Device) -> Self {
        Self {
            norm: layer_norm(4 * dim, device),
            reduction: LinearConfig::new(4 * dim, 2 * dim)
                .with_bias(false)
                .init(device),
        }
    }

    /// `[B, H, W, C]` to `[B, ⌈H/2⌉, ⌈W/2⌉, 2C]`.
    pub fn forward(&self, x: Tensor<B, 4>) -> Tensor<B, 4> {
        let [b, h, w, c] = x.dims();
        let (h2, w2) = (h.div_ceil(2), w.div_ceil(2));
        // [B, H/2, dy, W/2, dx, C] -> [B, H/2, W/2, dx, dy, C]: feature dx·2C + dy·C + c is
        // the authors' cat[x0, x1, x2, x3].
        let x = pad_to(x, [2 * h2, 2 * w2])
            .reshape([b, h2, 2, w2, 2, c])
            .permute([0, 1, 3, 4, 2, 5])
            .reshape([b, h2, w2, 4 * c]);
        self.reduction.forward(self.norm.forward(x))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The index is the authors' formula: symmetric offsets around the centre entry.
    #[test]
    fn swin_relative_position_index_matches_the_formula() {
        let index = relative_position_index(7);
        assert_eq!(index.len(), 49 * 49);
        assert!(index.iter().all(|&i| (0..169).contains(&i)));
        // The same token: Δ = 0, the centre of the 13 x 13 table.
        assert!((0..49).all(|i| index[i * 49 + i] == 6 * 13 + 6));
        // Query (0, 0), key (6, 6): Δ = (-6, -6).
        assert_eq!(index[48], 0);
        assert_eq!(index[48 * 49], 168);
    }

    /// One window of a 7 x 7 map shifted by 3: the regions [0, 4) and [4, 7) per axis.
    #[test]
    fn swin_shift_mask_separates_the_regions() {
        let mask = shift_mask(7, 7, 7, 3);
        assert_eq!(mask.len(), 49 * 49);
        let at = |a: (usize, usize), b: (usize, usize)| mask[(a.0 * 7 + a.1) * 49 + b.0 * 7 + b.1];
        assert_eq!(at((0, 0), (3, 3)), 0.0);
        assert_eq!(at((0, 0), (4, 0)), MASK_VALUE);
        assert_eq!(at((5, 5), (6, 6)), 0.0);
        assert_eq!(at((5, 5), (5, 2)), MASK_VALUE);
    }
}
