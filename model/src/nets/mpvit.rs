//! MPViT, the multi-path vision transformer encoder of the SRD authors (`MPViT` of
//! rnlee1998/SRD-Depth `networks/mpvit.py`, with BN norm; behaviour as pinned down in the
//! golden set's `SRD_NETS.md`, group mpvit).
//!
//! A convolutional stem halves the image; each stage then embeds its input in `num_path`
//! chained patch embeddings (the first halving again), runs one transformer per path next to
//! a convolutional residual path, and aggregates the paths with a 1x1 convolution. The five
//! outputs, stem first, are what the HR depth decoder fuses.

use burn::config::Config;
use burn::module::Module;
use burn::tensor::Tensor;
use burn::tensor::backend::Backend;

use super::authors_keys::{self, AuthorsWeightsError, KeyReport, Layout};

use super::layers::stage_drop_path_rates;
use super::mpvit_layers::{ConvBn, DwConvBn, MhcaEncoder, ResBlock};
use crate::weights::NamedTensors;

/// The encoder's shape, per stage (the authors' `MPViT(...)` arguments).
#[derive(Config, Debug, PartialEq)]
pub struct MpvitConfig {
    /// Stages after the stem (4 for the five feature maps of [`Mpvit::forward`]).
    pub num_stages: usize,
    /// Paths (patch embeddings and transformers) per stage.
    pub num_path: Vec<usize>,
    /// Transformer layers per path, per stage.
    pub num_layers: Vec<usize>,
    /// Channels per stage; the stem emits `embed_dims[0]`.
    pub embed_dims: Vec<usize>,
    /// MLP hidden width over `embed_dims`, per stage.
    pub mlp_ratios: Vec<usize>,
    /// Attention heads per stage (8: the position encoding splits exactly 8).
    pub num_heads: Vec<usize>,
    /// Stochastic depth of the last transformer layer in training; earlier layers' rise
    /// linearly from 0 (the authors train with 0.2).
    #[config(default = 0.0)]
    pub drop_path_rate: f64,
}

impl MpvitConfig {
    /// `mpvit_tiny`: 5,626,736 parameters without the classification head.
    pub fn tiny() -> Self {
        let (paths, layers, dims) = (vec![2, 3, 3, 3], vec![1, 2, 4, 1], vec![64, 96, 176, 216]);
        Self::new(4, paths, layers, dims, vec![2; 4], vec![8; 4])
    }

    /// `mpvit_small`, the SRD authors' `mpvitnet` encoder: 22,603,400 parameters.
    pub fn small() -> Self {
        let (paths, layers, dims) = (vec![2, 3, 3, 3], vec![1, 3, 6, 3], vec![64, 128, 216, 288]);
        Self::new(4, paths, layers, dims, vec![4; 4], vec![8; 4])
    }

    /// Channels of the outputs: the stem's, then stage i's `embed_dims[i + 1]`, the last
    /// stage keeping its own width.
    pub fn out_channels(&self) -> Vec<usize> {
        let e = &self.embed_dims;
        let stages = (0..self.num_stages).map(|i| e[(i + 1).min(self.num_stages - 1)]);
        std::iter::once(e[0]).chain(stages).collect()
    }

    /// An encoder with fresh weights.
    pub fn init<B: Backend>(&self, device: &B::Device) -> Mpvit<B> {
        let n = self.num_stages;
        for (name, list) in [
            ("num_path", &self.num_path),
            ("num_layers", &self.num_layers),
            ("embed_dims", &self.embed_dims),
            ("mlp_ratios", &self.mlp_ratios),
            ("num_heads", &self.num_heads),
        ] {
            assert_eq!(list.len(), n, "{name} needs one entry per stage ({n})");
        }
        let e0 = self.embed_dims[0];
        let out = self.out_channels();
        Mpvit {
            stem: vec![
                ConvBn::new([3, e0 / 2], 3, 2, true, device),
                ConvBn::new([e0 / 2, e0], 3, 1, true, device),
            ],
            patch_embed_stages: (0..n)
                .map(|i| PatchEmbedStage::new(self.embed_dims[i], self.num_path[i], device))
                .collect(),
            mhca_stages: (0..n)
                .map(|i| MhcaStage::new(self, i, out[i + 1], device))
                .collect(),
        }
    }
}

/// A stage's patch embeddings (`Patch_Embed_stage`), **chained**: path k embeds path k-1's
/// output, and only path 0 halves the resolution.
#[derive(Module, Debug)]
pub struct PatchEmbedStage<B: Backend> {
    /// One depthwise-separable embedding per path.
    pub patch_embeds: Vec<DwConvBn<B>>,
}

impl<B: Backend> PatchEmbedStage<B> {
    /// `num_path` embeddings of `dim` channels.
    pub fn new(dim: usize, num_path: usize, device: &B::Device) -> Self {
        Self {
            patch_embeds: (0..num_path)
                .map(|k| DwConvBn::new(dim, if k == 0 { 2 } else { 1 }, device))
                .collect(),
        }
    }

    /// Every path's input, path 0 first, all at half the resolution of `x`.
    pub fn forward(&self, x: Tensor<B, 4>) -> Vec<Tensor<B, 4>> {
        let mut paths = Vec::with_capacity(self.patch_embeds.len());
        let mut x = x;
        for embed in &self.patch_embeds {
            x = embed.forward(x);
            paths.push(x.clone());
        }
        paths
    }
}

/// A stage's multi-path attention (`MHCA_stage`): `aggregate(cat[InvRes(path0),
/// encoder_0(path0), encoder_1(path1), ...])`.
#[derive(Module, Debug)]
pub struct MhcaStage<B: Backend> {
    /// One transformer per path (`mhca_blks`).
    pub mhca_blks: Vec<MhcaEncoder<B>>,
    /// The convolutional path, on path 0 (`InvRes`).
    pub inv_res: ResBlock<B>,
    /// 1x1 Conv-BN-Hardswish from all `num_path + 1` outputs to the stage's width.
    pub aggregate: ConvBn<B>,
}

impl<B: Backend> MhcaStage<B> {
    /// Stage `i` of `config`, emitting `out` channels.
    pub fn new(config: &MpvitConfig, i: usize, out: usize, device: &B::Device) -> Self {
        let (dim, paths) = (config.embed_dims[i], config.num_path[i]);
        // Each path of a stage has its layers' rates.
        let rates = &stage_drop_path_rates(config.drop_path_rate, &config.num_layers, i);
        Self {
            mhca_blks: (0..paths)
                .map(|_| {
                    let heads = config.num_heads[i];
                    MhcaEncoder::new(dim, rates, heads, config.mlp_ratios[i], device)
                })
                .collect(),
            inv_res: ResBlock::new(dim, device),
            aggregate: ConvBn::new([dim * (paths + 1), out], 1, 1, true, device),
        }
    }

    /// The stage's output from its paths' embeddings.
    pub fn forward(&self, paths: Vec<Tensor<B, 4>>) -> Tensor<B, 4> {
        let mut outputs = vec![self.inv_res.forward(paths[0].clone())];
        outputs.extend(
            paths
                .into_iter()
                .zip(&self.mhca_blks)
                .map(|(x, encoder)| encoder.forward(x)),
        );
        self.aggregate.forward(Tensor::cat(outputs, 1))
    }
}

/// The MPViT encoder.
#[derive(Module, Debug)]
pub struct Mpvit<B: Backend> {
    /// Conv-BN-Hardswish 3x3 stride 2 to `embed_dims[0] / 2`, then 3x3 stride 1.
    pub stem: Vec<ConvBn<B>>,
    /// Per stage, the patch embeddings.
    pub patch_embed_stages: Vec<PatchEmbedStage<B>>,
    /// Per stage, the multi-path attention.
    pub mhca_stages: Vec<MhcaStage<B>>,
}

impl<B: Backend> Mpvit<B> {
    /// The stem's output (H/2 — the authors' comment says H/4) and every stage's (H/4 ..),
    /// from images `[B, 3, H, W]` taken as they are (no normalisation).
    pub fn features(&self, x: Tensor<B, 4>) -> Vec<Tensor<B, 4>> {
        let x = self.stem.iter().fold(x, |x, conv| conv.forward(x));
        let mut outputs = vec![x];
        for (embed, stage) in self.patch_embed_stages.iter().zip(&self.mhca_stages) {
            let x = outputs.last().unwrap().clone();
            outputs.push(stage.forward(embed.forward(x)));
        }
        outputs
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
/// authors' names except where Rust's naming or a wrapper module differs:
/// `mhca_layers`/`MHCA_layers`, `inv_res`/`InvRes`, the `patch_conv` inside each patch
/// embedding, the `proj` inside `cpe`, and LayerNorm's `gamma`/`beta` (`weight`/`bias`).
/// Every rank-2 tensor of MPViT is a Linear weight, stored `[out, in]` by PyTorch.
fn authors_key(path: &str, rank: usize) -> (String, Layout) {
    let segments: Vec<&str> = path.split('.').collect();
    let mut key = Vec::with_capacity(segments.len() + 1);
    for (i, &segment) in segments.iter().enumerate() {
        let last = i + 1 == segments.len();
        key.push(match segment {
            "mhca_layers" => "MHCA_layers",
            "inv_res" => "InvRes",
            "gamma" if last => "weight",
            "beta" if last => "bias",
            other => other,
        });
        if segment == "cpe" {
            key.push("proj");
        }
        if i > 0 && segments[i - 1] == "patch_embeds" {
            key.push("patch_conv");
        }
    }
    let layout = if rank == 2 {
        Layout::Transposed
    } else {
        Layout::Same
    };
    (key.join("."), layout)
}

/// Load the authors' `MPViT` state dict (keys such as
/// `mhca_stages.0.mhca_blks.1.MHCA_layers.0.factoratt_crpe.qkv.weight`, behind `prefix`)
/// into `encoder`. The shared position encodings are read from their encoder-level keys
/// (`mhca_blks.<k>.cpe.*`, `.crpe.*`); the per-layer aliases of them, `num_batches_tracked`
/// and anything outside `prefix` are ignored. Errors name the authors' key.
pub fn load_mpvit<B: Backend>(
    encoder: &mut Mpvit<B>,
    tensors: &NamedTensors,
    prefix: &str,
) -> Result<(), AuthorsWeightsError> {
    authors_keys::load(encoder, tensors, prefix, authors_key)
}

/// Load an official MPViT ImageNet checkpoint (the `model` state dict of `mpvit_tiny.pth` or
/// `mpvit_small.pth`, whose keys are the ones [`load_mpvit`] reads, unprefixed) into
/// `encoder`. The classifier shares every tensor of this encoder, so each must be there with
/// its shape; its head `cls_head.*`, the per-layer aliases of the shared position encodings
/// and `num_batches_tracked` are reported unused.
pub fn load_imagenet<B: Backend>(
    encoder: &mut Mpvit<B>,
    tensors: &NamedTensors,
) -> Result<KeyReport, AuthorsWeightsError> {
    authors_keys::load_reporting(encoder, tensors, "", authors_key, |_| false)
}

/// The encoder's tensors under the authors' keys (the shared encodings once, at encoder
/// level): what [`load_mpvit`] reads. Pass `.valid()` of an autodiff encoder to see running
/// statistics updated in training.
pub fn authors_state_dict<B: Backend>(encoder: &Mpvit<B>) -> NamedTensors {
    authors_keys::export(encoder, authors_key)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::backend::Cpu;
    use crate::params::{Select, layout};
    use crate::weights::named_tensors;
    use burn::tensor::TensorData;

    /// The authors' five-scale encoders without their classification head: trainable
    /// parameters, as the optimiser sees them (not the BatchNorm running statistics).
    #[test]
    fn mpvit_has_the_authors_parameter_counts() {
        let device = Default::default();
        for (name, config, expected) in [
            ("tiny", MpvitConfig::tiny(), 5_626_736),
            ("small", MpvitConfig::small(), 22_603_400),
        ] {
            let encoder = config.init::<Cpu>(&device);
            let trainable: usize = layout(&encoder, Select::Params)
                .iter()
                .map(|(_, n)| n)
                .sum();
            assert_eq!(trainable, expected, "mpvit_{name}");
        }
    }

    /// Output shapes and channels: stem at H/2, then H/4 .. H/32.
    #[test]
    fn mpvit_outputs_have_the_documented_shapes() {
        let device = Default::default();
        let dims = vec![32, 40, 48, 56];
        let config = MpvitConfig::new(4, vec![2; 4], vec![1; 4], dims, vec![2; 4], vec![8; 4]);
        let encoder = config.init::<Cpu>(&device);
        let outputs = encoder.forward(Tensor::zeros([1, 3, 64, 96], &device));
        for (i, (out, channels)) in outputs.iter().zip(config.out_channels()).enumerate() {
            assert_eq!(out.dims(), [1, channels, 32 >> i, 48 >> i], "output {i}");
        }
    }

    /// Every tensor has an authors' key of its own, and what is exported loads back exactly;
    /// a missing key is named with the prefix.
    #[test]
    fn mpvit_authors_state_dict_round_trips() {
        let device = Default::default();
        let (paths, layers) = (vec![2, 3, 3, 3], vec![1, 2, 1, 1]);
        let config = MpvitConfig::new(4, paths, layers, vec![64; 4], vec![2; 4], vec![8; 4]);
        let source = config.init::<Cpu>(&device);
        let state = authors_state_dict(&source);
        assert_eq!(state.len(), named_tensors(&source).len(), "keys are unique");
        for key in [
            "stem.1.bn.running_var",
            "patch_embed_stages.2.patch_embeds.1.patch_conv.dwconv.weight",
            "mhca_stages.1.mhca_blks.2.MHCA_layers.1.norm2.weight",
            "mhca_stages.1.mhca_blks.2.cpe.proj.bias",
            "mhca_stages.3.mhca_blks.0.crpe.conv_list.2.weight",
            "mhca_stages.0.InvRes.norm.running_mean",
        ] {
            assert!(state.contains_key(key), "{key}");
        }
        let qkv = "mhca_stages.0.mhca_blks.0.MHCA_layers.0.factoratt_crpe.qkv.weight";
        assert_eq!(state[qkv].shape.to_vec(), [192, 64]);

        let mut target = config.init::<Cpu>(&device);
        load_mpvit(&mut target, &state, "").unwrap();
        assert_eq!(named_tensors(&target), named_tensors(&source));

        let mut wrong = state.clone();
        wrong.insert(qkv.into(), TensorData::new(vec![0f32; 64 * 192], [64, 192]));
        match load_mpvit(&mut target, &wrong, "").unwrap_err() {
            AuthorsWeightsError::Shape {
                key,
                found,
                expected,
            } => assert_eq!(
                (key.as_str(), found, expected),
                (qkv, vec![64, 192], vec![192, 64])
            ),
            other => panic!("{other}"),
        }

        let mut missing = state;
        missing.remove(qkv);
        let err = load_mpvit(&mut target, &missing, "").unwrap_err();
        assert!(
            matches!(&err, AuthorsWeightsError::Missing { key } if key == qkv),
            "{err}"
        );
    }
}
