//! The Swin Transformer encoder of the SRD authors (`SwinTransformer` of rnlee1998/SRD-Depth
//! `networks/swin_transformer.py`, as their `SwinEncoder` in `networks/swin_encoder.py` wraps
//! it under `encoder.*`; behaviour as pinned down in the golden set's `SRD_NETS.md`, group
//! swin).
//!
//! Patches of 4 pixels are embedded, then four stages of (shifted-)window attention run, each
//! but the last followed by patch merging. Every stage's output is normalised and returned;
//! the first is also upsampled to H/2 and turned into 64 channels (the authors' `conv`), so
//! the five maps are what the HR depth decoder fuses. Sizes that are not multiples of the
//! patch or the window are zero-padded, as the authors do, so 640x192 and 1024x320 work.

use burn::config::Config;
use burn::module::Module;
use burn::nn::LayerNorm;
use burn::nn::conv::Conv2d;
use burn::tensor::backend::Backend;
use burn::tensor::{Tensor, TensorData};

use super::authors_keys::{self, AuthorsWeightsError, KeyReport, Layout};
use super::layers::{BatchNorm2d, conv2d, elu, stage_drop_path_rates};
use super::swin_layers::{PatchEmbed, PatchMerging, SwinBlock, layer_norm, shift_mask};
use crate::resize::resize_bilinear;
use crate::weights::NamedTensors;

/// The prefix of the encoder's keys in a `SwinEncoder` state dict (the authors' wrapper holds
/// the `SwinTransformer` as `self.encoder`): pass it to [`load_swin`].
pub const SWIN_ENCODER_PREFIX: &str = "encoder.";

/// Channels of the first output, the authors' `conv` (`Conv2d(.., 64, 3)`, BN(64), ELU).
pub const FIRST_OUTPUT_CHANNELS: usize = 64;

/// The encoder's shape (the authors' `SwinTransformer(...)` arguments; the others keep their
/// defaults: qkv bias, patch norm, no absolute position embedding, outputs of every stage).
#[derive(Config, Debug, PartialEq)]
pub struct SwinConfig {
    /// Features after the patch embedding; stage i has `embed_dim · 2^i`.
    pub embed_dim: usize,
    /// Blocks per stage (4 stages for the five maps of [`Swin::forward`]).
    pub depths: Vec<usize>,
    /// Attention heads per stage.
    pub num_heads: Vec<usize>,
    /// Window side.
    #[config(default = 7)]
    pub window_size: usize,
    /// MLP hidden width over the features (`int(dim · mlp_ratio)`).
    #[config(default = 4.0)]
    pub mlp_ratio: f64,
    /// Patch side of the embedding.
    #[config(default = 4)]
    pub patch_size: usize,
    /// Stochastic depth of the last block in training; earlier blocks' rise linearly from 0.
    #[config(default = 0.0)]
    pub drop_path_rate: f64,
}

impl SwinConfig {
    /// `swin_tiny`, the SRD authors' `SwinEncoder(mode="swin_tiny")`: 27,576,186 parameters.
    pub fn swin_tiny() -> Self {
        Self::new(96, vec![2, 2, 6, 2], vec![3, 6, 12, 24])
    }

    /// Channels of the outputs: [`FIRST_OUTPUT_CHANNELS`], then stage i's `embed_dim · 2^i`.
    pub fn out_channels(&self) -> Vec<usize> {
        let stages = (0..self.depths.len()).map(|i| self.embed_dim << i);
        std::iter::once(FIRST_OUTPUT_CHANNELS)
            .chain(stages)
            .collect()
    }

    /// An encoder with fresh weights.
    pub fn init<B: Backend>(&self, device: &B::Device) -> Swin<B> {
        let n = self.depths.len();
        assert_eq!(
            self.num_heads.len(),
            n,
            "num_heads needs one entry per stage"
        );
        let dims: Vec<usize> = (0..n).map(|i| self.embed_dim << i).collect();
        Swin {
            patch_embed: PatchEmbed::new(self.patch_size, self.embed_dim, device),
            layers: (0..n)
                .map(|i| BasicLayer::new(self, i, i + 1 < n, device))
                .collect(),
            norms: dims.iter().map(|&dim| layer_norm(dim, device)).collect(),
            head: FirstOutput::new(self.embed_dim, device),
        }
    }
}

/// One stage (`BasicLayer`): `depth` blocks, the odd ones shifted by half a window, then patch
/// merging except in the last stage.
#[derive(Module, Debug)]
pub struct BasicLayer<B: Backend> {
    /// The blocks.
    pub blocks: Vec<SwinBlock<B>>,
    /// Patch merging to the next stage.
    pub downsample: Option<PatchMerging<B>>,
    /// Window side.
    pub window_size: usize,
}

impl<B: Backend> BasicLayer<B> {
    /// Stage `i` of `config`, merging patches afterwards if `merge`.
    pub fn new(config: &SwinConfig, i: usize, merge: bool, device: &B::Device) -> Self {
        let (dim, window) = (config.embed_dim << i, config.window_size);
        let hidden = (dim as f64 * config.mlp_ratio) as usize;
        let rates = stage_drop_path_rates(config.drop_path_rate, &config.depths, i);
        let blocks = rates
            .into_iter()
            .enumerate()
            .map(|(k, rate)| {
                let shift = if k % 2 == 0 { 0 } else { window / 2 };
                let heads = config.num_heads[i];
                SwinBlock::new(dim, heads, [window, shift], hidden, rate, device)
            })
            .collect();
        Self {
            blocks,
            downsample: merge.then(|| PatchMerging::new(dim, device)),
            window_size: window,
        }
    }

    /// The stage's output `[B, H, W, C]` and, if it merges, the next stage's input.
    pub fn forward(&self, x: Tensor<B, 4>) -> (Tensor<B, 4>, Option<Tensor<B, 4>>) {
        let [_, h, w, _] = x.dims();
        let window = self.window_size;
        let (hp, wp) = (h.next_multiple_of(window), w.next_multiple_of(window));
        // One mask per stage, on the padded grid; shifted even when the map is smaller than a
        // window (spec).
        let mask = (self.blocks.len() > 1).then(|| {
            let n = window * window;
            let data = TensorData::new(
                shift_mask(hp, wp, window, window / 2),
                [hp / window * (wp / window), n, n],
            );
            Tensor::<B, 3>::from_data(data, (&x.device(), x.dtype()))
        });
        let x = self
            .blocks
            .iter()
            .fold(x, |x, block| block.forward(x, mask.as_ref()));
        let next = self.downsample.as_ref().map(|m| m.forward(x.clone()));
        (x, next)
    }
}

/// The authors' `conv` on the upsampled first stage: a 3x3 convolution (zero padding 1,
/// bias) from `embed_dim` channels (the authors hard-code 96, which is swin_tiny's
/// `embed_dim`), BN(64), ELU.
#[derive(Module, Debug)]
pub struct FirstOutput<B: Backend> {
    /// The 3x3 convolution (`conv.0`).
    pub conv: Conv2d<B>,
    /// Its BatchNorm (`conv.1`).
    pub bn: BatchNorm2d<B>,
}

impl<B: Backend> FirstOutput<B> {
    /// From `channels` to [`FIRST_OUTPUT_CHANNELS`].
    pub fn new(channels: usize, device: &B::Device) -> Self {
        let out = FIRST_OUTPUT_CHANNELS;
        Self {
            conv: conv2d([channels, out], 3, 1, 1, true, device),
            bn: BatchNorm2d::new(out, device),
        }
    }

    /// Bilinear x2 (align_corners=True), convolution, BN, ELU.
    pub fn forward(&self, x: Tensor<B, 4>) -> Tensor<B, 4> {
        let [_, _, h, w] = x.dims();
        let x = resize_bilinear(x, [2 * h, 2 * w], true);
        elu(self.bn.forward(self.conv.forward(x), 1))
    }
}

/// The Swin Transformer encoder.
#[derive(Module, Debug)]
pub struct Swin<B: Backend> {
    /// The patch embedding.
    pub patch_embed: PatchEmbed<B>,
    /// The stages.
    pub layers: Vec<BasicLayer<B>>,
    /// One LayerNorm per stage output (the authors' `norm0`, `norm1`, ...).
    pub norms: Vec<LayerNorm<B>>,
    /// The first output's convolution (the authors' `conv`).
    pub head: FirstOutput<B>,
}

impl<B: Backend> Swin<B> {
    /// `[conv(up(out0)), out0, out1, ...]` from images `[B, 3, H, W]` taken as they are (no
    /// normalisation): the first at H/2 with 64 channels, stage i's at `H / 2^(i+2)` (sizes
    /// rounded up).
    pub fn features(&self, x: Tensor<B, 4>) -> Vec<Tensor<B, 4>> {
        let mut x = Some(self.patch_embed.forward(x));
        let mut outputs = Vec::with_capacity(self.layers.len() + 1);
        for (layer, norm) in self.layers.iter().zip(&self.norms) {
            let input = x.take().expect("only the last stage does not merge");
            let (out, next) = layer.forward(input);
            outputs.push(norm.forward(out).permute([0, 3, 1, 2]));
            x = next;
        }
        let first = self.head.forward(outputs[0].clone());
        std::iter::once(first).chain(outputs).collect()
    }

    /// The five feature maps of a four-stage encoder, finest (H/2) first, as the HR depth
    /// decoder takes them. Panics for another number of stages (use [`Self::features`]).
    pub fn forward(&self, x: Tensor<B, 4>) -> [Tensor<B, 4>; 5] {
        let features = self.features(x);
        let n = features.len();
        features
            .try_into()
            .unwrap_or_else(|_| panic!("five feature maps need four stages, not {}", n - 1))
    }
}

/// The authors' key of the tensor at our `path`, and how it converts. Our fields carry the
/// authors' names except `norms.<i>` (`norm<i>`), `head.conv`/`head.bn` (the `nn.Sequential`
/// `conv.0`/`conv.1`) and LayerNorm's `gamma`/`beta` (`weight`/`bias`). Every rank-2 tensor
/// but the bias tables is a Linear weight, stored `[out, in]` by PyTorch.
fn authors_key(path: &str, rank: usize) -> (String, Layout) {
    let mut segments: Vec<String> = path.split('.').map(str::to_string).collect();
    match segments[0].as_str() {
        "norms" => {
            let i = segments.remove(1);
            segments[0] = format!("norm{i}");
        }
        "head" => {
            segments[0] = "conv".into();
            segments[1] = if segments[1] == "conv" { "0" } else { "1" }.into();
        }
        _ => {}
    }
    let last = segments.last_mut().expect("paths are not empty");
    let is_table = last == "relative_position_bias_table";
    match last.as_str() {
        "gamma" => *last = "weight".into(),
        "beta" => *last = "bias".into(),
        _ => {}
    }
    let layout = if rank == 2 && !is_table {
        Layout::Transposed
    } else {
        Layout::Same
    };
    (segments.join("."), layout)
}

/// Load the authors' `SwinTransformer` state dict (keys such as
/// `layers.0.blocks.1.attn.qkv.weight`, behind `prefix`; [`SWIN_ENCODER_PREFIX`] for their
/// `SwinEncoder`) into `encoder`. `relative_position_index` buffers (recomputed here),
/// `num_batches_tracked` and anything outside `prefix` are ignored. Errors name the authors'
/// key.
pub fn load_swin<B: Backend>(
    encoder: &mut Swin<B>,
    tensors: &NamedTensors,
    prefix: &str,
) -> Result<(), AuthorsWeightsError> {
    authors_keys::load(encoder, tensors, prefix, authors_key)
}

/// Load the official Swin ImageNet checkpoint (the `model` state dict of
/// `swin_tiny_patch4_window7_224_22k.pth`, keys as [`load_swin`] reads them, unprefixed) into
/// `encoder`. The classifier lacks what the SRD authors add for dense prediction, the
/// per-stage output norms `norm0..` and the first output's `conv.*`: absent from the file,
/// those keep their initialisation, as the authors' non-strict load leaves them. Every other
/// tensor must be there with its shape; the classifier's `norm.*` and `head.*`, and the
/// `relative_position_index` and `attn_mask` buffers (computed here) are reported unused.
pub fn load_imagenet<B: Backend>(
    encoder: &mut Swin<B>,
    tensors: &NamedTensors,
) -> Result<KeyReport, AuthorsWeightsError> {
    authors_keys::load_reporting(
        encoder,
        tensors,
        "",
        authors_key,
        is_dense_prediction_addition,
    )
}

/// Whether an authors' key belongs to their additions to the classification network:
/// `norm<i>.*` and `conv.*`.
fn is_dense_prediction_addition(key: &str) -> bool {
    let module = key.split('.').next().unwrap_or_default();
    let stage_norm = module
        .strip_prefix("norm")
        .is_some_and(|i| !i.is_empty() && i.bytes().all(|b| b.is_ascii_digit()));
    module == "conv" || stage_norm
}

/// The encoder's tensors under the authors' `SwinTransformer` keys: what [`load_swin`] reads.
/// Pass `.valid()` of an autodiff encoder to see running statistics updated in training.
pub fn authors_state_dict<B: Backend>(encoder: &Swin<B>) -> NamedTensors {
    authors_keys::export(encoder, authors_key)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::backend::Cpu;
    use crate::params::{Select, layout};
    use crate::weights::named_tensors;

    /// The authors' Swin-T encoder, whose first output's 3x3 conv takes 96 channels:
    /// trainable parameters, as the optimiser sees them (not the BN running statistics).
    #[test]
    fn swin_tiny_has_the_authors_parameter_count() {
        let encoder = SwinConfig::swin_tiny().init::<Cpu>(&Default::default());
        let trainable: usize = layout(&encoder, Select::Params)
            .iter()
            .map(|(_, n)| n)
            .sum();
        assert_eq!(trainable, 27_576_186);
    }

    fn small_config() -> SwinConfig {
        SwinConfig::new(12, vec![2, 2, 2, 2], vec![3, 3, 3, 3])
    }

    /// Sizes that are no multiple of the patch or the window are padded: outputs round up.
    /// 192x640 (KITTI) pads every stage to a multiple of the window.
    #[test]
    fn swin_outputs_have_the_documented_shapes() {
        let device = Default::default();
        let config = small_config();
        let encoder = config.init::<Cpu>(&device);
        for [height, width] in [[70usize, 102], [192, 640]] {
            let outputs = encoder.forward(Tensor::zeros([1, 3, height, width], &device));
            let (mut h, mut w) = (height.div_ceil(4), width.div_ceil(4));
            let mut expected = vec![[1, 64, 2 * h, 2 * w]];
            for &c in &config.out_channels()[1..] {
                expected.push([1, c, h, w]);
                (h, w) = (h.div_ceil(2), w.div_ceil(2));
            }
            let shapes: Vec<[usize; 4]> = outputs.iter().map(|o| o.dims()).collect();
            assert_eq!(shapes, expected, "{height}x{width}");
        }
    }

    /// Every tensor has an authors' key of its own, and what is exported loads back exactly;
    /// a missing key is named with the prefix.
    #[test]
    fn swin_authors_state_dict_round_trips() {
        let device = Default::default();
        let config = small_config();
        let source = config.init::<Cpu>(&device);
        let state = authors_state_dict(&source);
        assert_eq!(state.len(), named_tensors(&source).len(), "keys are unique");
        let table = "layers.1.blocks.1.attn.relative_position_bias_table";
        assert_eq!(state[table].shape.to_vec(), [169, 3]);
        let qkv = "layers.0.blocks.0.attn.qkv.weight";
        assert_eq!(state[qkv].shape.to_vec(), [36, 12]);
        for key in [
            "patch_embed.proj.weight",
            "patch_embed.norm.bias",
            "layers.2.downsample.reduction.weight",
            "norm3.weight",
            "conv.0.weight",
            "conv.1.running_var",
        ] {
            assert!(state.contains_key(key), "{key}");
        }
        assert!(!state.contains_key("layers.3.downsample.norm.weight"));

        let prefixed: NamedTensors = state
            .iter()
            .map(|(k, v)| (format!("{SWIN_ENCODER_PREFIX}{k}"), v.clone()))
            .collect();
        let mut target = config.init::<Cpu>(&device);
        load_swin(&mut target, &prefixed, SWIN_ENCODER_PREFIX).unwrap();
        assert_eq!(named_tensors(&target), named_tensors(&source));

        let mut missing = state;
        missing.remove(qkv);
        let err = load_swin(&mut target, &missing, "").unwrap_err();
        assert!(
            matches!(&err, AuthorsWeightsError::Missing { key } if key == qkv),
            "{err}"
        );
    }
    /// An ImageNet classifier's state dict: no per-stage norms nor first-output conv (those
    /// keep their initialisation and are named), a final norm, a head and the attention
    /// buffers (named unused); every other tensor loads.
    #[test]
    fn swin_imagenet_keeps_the_dense_additions_and_names_the_classifier() {
        let device = Default::default();
        let config = small_config();
        let source = config.init::<Cpu>(&device);
        let mut state = authors_state_dict(&source);
        let additions: Vec<String> = state
            .keys()
            .filter(|k| k.starts_with("norm") || k.starts_with("conv."))
            .cloned()
            .collect();
        assert_eq!(
            additions.len(),
            4 * 2 + 2 + 4,
            "norm0..3, conv.0, conv.1 (BN)"
        );
        for key in &additions {
            state.remove(key);
        }
        let extras = [
            "head.bias",
            "layers.0.blocks.1.attn.relative_position_index",
            "layers.0.blocks.1.attn_mask",
            "norm.weight",
        ];
        for key in extras {
            state.insert(key.into(), TensorData::zeros::<f32, _>([1]));
        }
        let mut target = config.init::<Cpu>(&device);
        let report = load_imagenet(&mut target, &state).unwrap();
        assert_eq!(report.unused, extras);
        assert_eq!(report.kept, additions);
        let (ours, theirs) = (authors_state_dict(&target), authors_state_dict(&source));
        for (key, value) in &ours {
            if !additions.contains(key) {
                assert_eq!(value, &theirs[key], "{key}");
            }
        }
        assert!(is_dense_prediction_addition("norm12.weight"));
        assert!(!is_dense_prediction_addition("norm.weight"));
        assert!(!is_dense_prediction_addition(
            "layers.0.blocks.0.norm1.weight"
        ));
    }
}
