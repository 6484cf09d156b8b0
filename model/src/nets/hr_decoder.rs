//! HR-Depth's nested decoder with attention fusion and the disparity offset refinement, as the
//! SRD authors use it (`DepthDecoder` of rnlee1998/SRD-Depth `networks/hr_decoder.py`;
//! behaviour as pinned down in the golden set's `SRD_NETS.md`, group hr18).
//!
//! The encoder's features 1..4 are fused to fixed widths ([`FUSED_CH`]), then a UNet++-like
//! grid of nodes `X_rc` (row r = resolution 1/2^(r+1), column c = depth of nesting) is filled
//! in column order. The last nodes of rows 2, 1, 0 (`X_22`, `X_13`, `X_04`) are the decoder
//! features of scales 3, 2, 1, and `X_04` upsampled once more those of scale 0; from them the
//! disparities are predicted coarse to fine with [`OffsetHead`] warps, as in the project's
//! refined Monodepth2 decoder.

use std::collections::HashMap;

use burn::config::Config;
use burn::module::Module;
use burn::nn::conv::Conv2d;
use burn::tensor::Tensor;
use burn::tensor::activation::sigmoid;
use burn::tensor::backend::Backend;
use config::architecture::NUM_SCALES;

use super::authors_keys::{self, AuthorsWeightsError, Layout};
use super::depth_decoder::NUM_CH_DEC;
use super::hr_layers::{AttentionModule, FseModule};
use super::layers::{Conv3x3, ConvBlock, conv2d, upsample_nearest2};
use super::offset::{OffsetHead, offset_heads, warp_by_offset};
use crate::weights::NamedTensors;

/// Widths of the fused encoder features `X_00..X_40`: the authors' `num_ch_enc`, hard-coded
/// whatever the encoder (ResNet18's widths). Feature 0 is not fused, so it must have 64.
pub const FUSED_CH: [usize; 5] = [64, 64, 128, 256, 512];

/// The nested nodes `(row, col)` in the order the authors compute them (01, 11, 21, 31, 02,
/// 12, 22, 03, 13, 04): every node's inputs come earlier.
pub const NODES: [(usize, usize); 10] = [
    (0, 1),
    (1, 1),
    (2, 1),
    (3, 1),
    (0, 2),
    (1, 2),
    (2, 2),
    (0, 3),
    (1, 3),
    (0, 4),
];

/// The diagonal `r + c = 4` (31, 22, 13, 04) fuses with an fSE block, the others with convs.
fn is_attention_node(row: usize, col: usize) -> bool {
    row + col == 4
}

/// Channels of node `X_rc`: the fused feature's in column 0, else the decoder's width of the
/// scale below (`X_r1..` sit at scale r + 1 of the decoder's numbering).
fn node_width(row: usize, col: usize) -> usize {
    if col == 0 {
        FUSED_CH[row]
    } else {
        NUM_CH_DEC[row + 1]
    }
}

/// The decoder's shape: the encoder's channels.
#[derive(Config, Debug, PartialEq)]
pub struct HrDepthDecoderConfig {
    /// Channels of the encoder's five feature maps (the authors' `ch_enc`). The first must be
    /// 64; the other four are fused to [`FUSED_CH`].
    pub num_ch_enc: [usize; 5],
    /// The paper's disparity offset refinement (DA); without it each scale's disparity head
    /// sees its decoded features alone, as in HR-Depth.
    #[config(default = true)]
    pub offset_refinement: bool,
}

impl HrDepthDecoderConfig {
    /// A decoder with fresh weights (offset convolutions zero, as the authors initialise them).
    pub fn init<B: Backend>(&self, device: &B::Device) -> HrDepthDecoder<B> {
        let enc = self.num_ch_enc;
        assert_eq!(
            enc[0], FUSED_CH[0],
            "the HR decoder takes feature 0 unfused: it must have {} channels",
            FUSED_CH[0]
        );
        // The tail: X_04 convolved at its resolution (X_04_Conv_0, 32 -> 16), upsampled, and
        // convolved again (X_04_Conv_1) to the full-resolution features.
        let tail_width = node_width(0, 4);
        HrDepthDecoder {
            fusions: (1..5)
                .map(|i| AttentionModule::new([enc[i], FUSED_CH[i]], device))
                .collect(),
            nodes: NODES
                .iter()
                .map(|&(row, col)| NestNode::new(row, col, device))
                .collect(),
            tail_low: ConvBlock::new([tail_width, NUM_CH_DEC[0]], device),
            tail_high: ConvBlock::new([NUM_CH_DEC[0], NUM_CH_DEC[0]], device),
            // With refinement, scales 0..2 also see the warped coarser disparity.
            dispconvs: (0..NUM_SCALES)
                .map(|s| {
                    let warped = usize::from(self.offset_refinement && s < NUM_SCALES - 1);
                    Conv3x3::new([NUM_CH_DEC[s] + warped, 1], true, device)
                })
                .collect(),
            offset_heads: match self.offset_refinement {
                true => offset_heads(NUM_CH_DEC, device),
                false => Vec::new(),
            },
        }
    }
}

/// Node `X_rc` of the nested decoder: the node below-left `X_{r+1,c-1}` is convolved at its
/// own resolution, *then* upsampled, and concatenated after it come `X_r0 .. X_r(c-1)`.
#[derive(Module, Debug)]
pub struct NestNode<B: Backend> {
    /// The authors' `X_{r+1}{c-1}_Conv_0`, applied before upsampling.
    pub up: ConvBlock<B>,
    /// From the concatenation to the node.
    pub fuse: NodeFusion<B>,
}

/// How a node turns its concatenated inputs into its features.
#[derive(Module, Debug)]
pub enum NodeFusion<B: Backend> {
    /// The diagonal nodes: the authors' `X_rc_attention`.
    Attention(FseModule<B>),
    /// The other nodes.
    Conv(NestConv<B>),
}

/// A plain node: from the third column on, a 1x1 convolution (the authors'
/// `X_rc_downsample`, no bias) to twice the node's width, then `X_{r+1}{c-1}_Conv_1`.
#[derive(Module, Debug)]
pub struct NestConv<B: Backend> {
    /// Present only in columns 2 and 3.
    pub downsample: Option<Conv2d<B>>,
    /// The conv block to the node's width.
    pub conv: ConvBlock<B>,
}

impl<B: Backend> NestNode<B> {
    /// Node `X_{row}{col}` (`col >= 1`), with fresh weights.
    pub fn new(row: usize, col: usize, device: &B::Device) -> Self {
        let up_width = FUSED_CH[row + 1] / 2;
        let inputs = up_width + FUSED_CH[row] + (col - 1) * NUM_CH_DEC[row + 1];
        let width = node_width(row, col);
        let fuse = if is_attention_node(row, col) {
            NodeFusion::Attention(FseModule::new([inputs, width], device))
        } else if col == 1 {
            NodeFusion::Conv(NestConv {
                downsample: None,
                conv: ConvBlock::new([inputs, width], device),
            })
        } else {
            NodeFusion::Conv(NestConv {
                downsample: Some(conv2d([inputs, 2 * width], 1, 1, 0, false, device)),
                conv: ConvBlock::new([2 * width, width], device),
            })
        };
        Self {
            up: ConvBlock::new([node_width(row + 1, col - 1), up_width], device),
            fuse,
        }
    }

    /// The node from the one below-left and the earlier nodes of its row, in column order.
    pub fn forward(&self, below: Tensor<B, 4>, row: &[Tensor<B, 4>]) -> Tensor<B, 4> {
        let mut inputs = vec![upsample_nearest2(self.up.forward(below))];
        inputs.extend(row.iter().cloned());
        let x = Tensor::cat(inputs, 1);
        match &self.fuse {
            NodeFusion::Attention(fse) => fse.forward(x),
            NodeFusion::Conv(plain) => {
                let x = match &plain.downsample {
                    Some(downsample) => downsample.forward(x),
                    None => x,
                };
                plain.conv.forward(x)
            }
        }
    }
}

/// HR-Depth's decoder, with or without offset refinement.
#[derive(Module, Debug)]
pub struct HrDepthDecoder<B: Backend> {
    /// Fusion of encoder features 1..4 (the authors' `convs.f1..f4`).
    pub fusions: Vec<AttentionModule<B>>,
    /// The nested nodes, in [`NODES`] order.
    pub nodes: Vec<NestNode<B>>,
    /// `X_04_Conv_0`, at half resolution.
    pub tail_low: ConvBlock<B>,
    /// `X_04_Conv_1`, at full resolution.
    pub tail_high: ConvBlock<B>,
    /// The disparity heads of scales 0..3 (`dispconv0..3`).
    pub dispconvs: Vec<Conv3x3<B>>,
    /// The offset heads of scales 0..2 (`delta_gen1..3`); none without refinement.
    pub offset_heads: Vec<OffsetHead<B>>,
}

/// Sigmoid disparities at scales 0..3 and, with refinement, the offsets of scales 0..2.
#[derive(Debug, Clone)]
pub struct HrOutputs<B: Backend> {
    /// Disparities `[B, 1, H >> s, W >> s]` in (0, 1), scale 0 (the input's resolution) first.
    pub disps: [Tensor<B, 4>; NUM_SCALES],
    /// Offsets `[B, 2, H >> s, W >> s]` of scales 0..2 in pixels of their scale, (dx, dy);
    /// empty without refinement.
    pub deltas: Vec<Tensor<B, 4>>,
}

impl<B: Backend> HrDepthDecoder<B> {
    /// Disparities and offsets from the encoder's five feature maps, finest (H/2) first.
    pub fn forward(&self, features: [Tensor<B, 4>; 5]) -> HrOutputs<B> {
        // rows[r] holds X_r0, X_r1, ... as they are computed.
        let mut rows: Vec<Vec<Tensor<B, 4>>> = features
            .into_iter()
            .enumerate()
            .map(|(i, f)| match i {
                0 => vec![f],
                _ => vec![self.fusions[i - 1].forward(f)],
            })
            .collect();
        for (node, &(row, col)) in self.nodes.iter().zip(&NODES) {
            let x = node.forward(rows[row + 1][col - 1].clone(), &rows[row]);
            rows[row].push(x);
        }
        let x04 = rows[0][4].clone();
        let full = self
            .tail_high
            .forward(upsample_nearest2(self.tail_low.forward(x04.clone())));
        self.refine([full, x04, rows[1][3].clone(), rows[2][2].clone()])
    }

    /// Coarse to fine: disparity 3 directly, then at s = 2, 1, 0 the coarser disparity warped
    /// by the offsets of `decoded[s]` and `decoded[s + 1]`, concatenated *before* `decoded[s]`.
    /// Without refinement, each scale's disparity from its decoded features.
    fn refine(&self, decoded: [Tensor<B, 4>; NUM_SCALES]) -> HrOutputs<B> {
        if self.offset_heads.is_empty() {
            let disps = (self.dispconvs.iter().zip(decoded))
                .map(|(head, x)| sigmoid(head.forward(x)))
                .collect::<Vec<_>>();
            return HrOutputs {
                disps: disps.try_into().expect("one disparity per scale"),
                deltas: Vec::new(),
            };
        }
        let coarsest = NUM_SCALES - 1;
        let mut disps = vec![sigmoid(
            self.dispconvs[coarsest].forward(decoded[coarsest].clone()),
        )];
        let mut deltas = Vec::with_capacity(coarsest);
        for s in (0..coarsest).rev() {
            let fine = decoded[s].clone();
            let delta = self.offset_heads[s].forward(fine.clone(), decoded[s + 1].clone());
            let warped = warp_by_offset(disps.last().unwrap().clone(), delta.clone());
            disps.push(sigmoid(
                self.dispconvs[s].forward(Tensor::cat(vec![warped, fine], 1)),
            ));
            deltas.push(delta);
        }
        disps.reverse();
        deltas.reverse();
        HrOutputs {
            disps: disps.try_into().expect("one disparity per scale"),
            deltas,
        }
    }
}

/// Every leaf module's path here, mapped to the authors' module path and how its tensors
/// convert. Tensor names (`weight`, `bias`, `running_mean`, `running_var`) are the same on
/// both sides, so `nodes.0.up.conv.conv.weight` is `convs.X_10_Conv_0.conv.conv.weight`.
#[derive(Default)]
struct AuthorsNames(HashMap<String, (String, Layout)>);

impl AuthorsNames {
    /// The names of the whole decoder.
    fn of_decoder() -> Self {
        let mut names = Self::default();
        for k in 0..4 {
            let (ours, theirs) = (format!("fusions.{k}"), format!("convs.f{}", k + 1));
            names.attention(&format!("{ours}.ca"), &format!("{theirs}.ca.fc"));
            names.same(format!("{ours}.conv"), format!("{theirs}.conv_se"));
        }
        for (n, &(row, col)) in NODES.iter().enumerate() {
            names.node(&format!("nodes.{n}"), row, col);
        }
        names.conv_block("tail_low", "convs.X_04_Conv_0");
        names.conv_block("tail_high", "convs.X_04_Conv_1");
        for s in 0..NUM_SCALES {
            names.same(
                format!("dispconvs.{s}.conv"),
                format!("convs.dispconv{s}.conv"),
            );
        }
        // The authors' nn.Sequential: 0 the 1x1 conv, 1 the BN, 2 the ELU, 3 the Conv3x3.
        for s in 0..NUM_SCALES - 1 {
            let (ours, theirs) = (format!("offset_heads.{s}"), format!("delta_gen{}", s + 1));
            names.same(format!("{ours}.squeeze"), format!("{theirs}.0"));
            names.same(format!("{ours}.bn"), format!("{theirs}.1"));
            names.same(format!("{ours}.offset.conv"), format!("{theirs}.3.conv"));
        }
        names
    }

    /// Node `X_{row}{col}` at `ours`: its convs are named after the node below-left.
    fn node(&mut self, ours: &str, row: usize, col: usize) {
        let (node, below) = (
            format!("convs.X_{row}{col}"),
            format!("convs.X_{}{}", row + 1, col - 1),
        );
        self.conv_block(&format!("{ours}.up"), &format!("{below}_Conv_0"));
        if is_attention_node(row, col) {
            let fse = format!("{ours}.fuse.Attention");
            self.attention(&format!("{fse}.se"), &format!("{node}_attention.fc"));
            self.same(format!("{fse}.conv"), format!("{node}_attention.conv_se"));
        } else {
            self.conv_block(
                &format!("{ours}.fuse.Conv.conv"),
                &format!("{below}_Conv_1"),
            );
            if col > 1 {
                self.same(
                    format!("{ours}.fuse.Conv.downsample"),
                    format!("{node}_downsample.conv"),
                );
            }
        }
    }

    fn same(&mut self, ours: String, theirs: String) {
        self.0.insert(ours, (theirs, Layout::Same));
    }

    /// A `ConvBlock`: its `Conv3x3`'s `Conv2d` is `conv.conv` on both sides.
    fn conv_block(&mut self, ours: &str, theirs: &str) {
        self.same(format!("{ours}.conv.conv"), format!("{theirs}.conv.conv"));
    }

    /// A `ChannelAttention`: `squeeze`, `excite` are the authors' Linears `fc.0`, `fc.2`.
    fn attention(&mut self, ours: &str, theirs_fc: &str) {
        for (linear, index) in [("squeeze", 0), ("excite", 2)] {
            let theirs = format!("{theirs_fc}.{index}");
            self.0
                .insert(format!("{ours}.{linear}"), (theirs, Layout::Transposed));
        }
    }

    /// The authors' key and layout of the tensor at `path`.
    fn key(&self, path: &str) -> (String, Layout) {
        let (module, tensor) = path.rsplit_once('.').expect("tensor paths have a module");
        let (theirs, layout) = self
            .0
            .get(module)
            .unwrap_or_else(|| panic!("`{module}` has no name in the authors' state dict"));
        (format!("{theirs}.{tensor}"), *layout)
    }
}

/// Load the authors' `DepthDecoder` state dict (keys such as
/// `convs.X_01_Conv_0.conv.conv.weight`, behind `prefix`) into `decoder`. Keys it does not
/// use are ignored: the authors' unused `X_00..X_03_Conv_0` and `uncerconv0..3`, the
/// `decoder.<n>.*` aliases of `convs.*`, `num_batches_tracked`, and anything outside
/// `prefix`.
pub fn load_hr_decoder<B: Backend>(
    decoder: &mut HrDepthDecoder<B>,
    tensors: &NamedTensors,
    prefix: &str,
) -> Result<(), AuthorsWeightsError> {
    let names = AuthorsNames::of_decoder();
    authors_keys::load(decoder, tensors, prefix, |path, _| names.key(path))
}

/// The decoder's tensors under the authors' keys (without the modules they leave unused): what
/// [`load_hr_decoder`] reads, for exchanging weights with the authors' code.
///
/// Running statistics updated under autodiff are read only once synced: pass `.valid()` of
/// such a decoder (burn's `RunningState` keeps the update aside until then).
pub fn authors_state_dict<B: Backend>(decoder: &HrDepthDecoder<B>) -> NamedTensors {
    let names = AuthorsNames::of_decoder();
    authors_keys::export(decoder, |path, _| names.key(path))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::backend::Cpu;
    use crate::nets::resnet::ResnetEncoderConfig;
    use crate::params::{Select, layout};
    use crate::weights::named_tensors;
    use burn::tensor::TensorData;

    /// The counts the authors' module gives without its unused convolutions: trainable
    /// parameters, the ones the optimiser sees (burn's `num_params` also counts the BatchNorm
    /// running statistics, 336 values here).
    #[test]
    fn hr_decoder_has_the_authors_parameter_counts() {
        let device = Default::default();
        let resnet18 = ResnetEncoderConfig::new().num_ch_enc();
        for (num_ch_enc, expected) in [(resnet18, 6_097_295), ([64, 128, 216, 288, 288], 5_261_951)]
        {
            let decoder = HrDepthDecoderConfig::new(num_ch_enc).init::<Cpu>(&device);
            let trainable: usize = layout(&decoder, Select::Params)
                .iter()
                .map(|(_, n)| n)
                .sum();
            assert_eq!(trainable, expected, "widths {num_ch_enc:?}");
        }
    }

    /// Without offset refinement the decoder lacks the three offset heads (1x1 squeeze,
    /// BatchNorm, 3x3 to two channels, none with a bias) and its disparity heads the warped
    /// disparity's input channel; it predicts four disparities and no offsets.
    #[test]
    fn hr_decoder_without_offset_refinement_is_hr_depths() {
        let device = Default::default();
        let num_ch_enc = ResnetEncoderConfig::new().num_ch_enc();
        let trainable = |refine: bool| -> usize {
            let config = HrDepthDecoderConfig::new(num_ch_enc).with_offset_refinement(refine);
            let decoder = config.init::<Cpu>(&device);
            layout(&decoder, Select::Params)
                .iter()
                .map(|(_, n)| n)
                .sum()
        };
        let heads: usize = (0..3)
            .map(|s| {
                let inputs = NUM_CH_DEC[s] + NUM_CH_DEC[s + 1];
                inputs * (inputs / 2) + 2 * (inputs / 2) + 9 * (inputs / 2) * 2
            })
            .sum();
        assert_eq!(trainable(true) - trainable(false), heads + 3 * 9);

        let decoder = HrDepthDecoderConfig::new(num_ch_enc)
            .with_offset_refinement(false)
            .init::<Cpu>(&device);
        let features = num_ch_enc
            .iter()
            .enumerate()
            .map(|(i, &c)| Tensor::<Cpu, 4>::zeros([1, c, 32 >> i, 64 >> i], &device))
            .collect::<Vec<_>>();
        let out = decoder.forward(features.try_into().unwrap());
        assert!(out.deltas.is_empty());
        let sizes: Vec<_> = out.disps.iter().map(|d| d.dims()).collect();
        assert_eq!(
            sizes,
            [
                [1, 1, 64, 128],
                [1, 1, 32, 64],
                [1, 1, 16, 32],
                [1, 1, 8, 16]
            ]
        );
    }

    /// Every tensor has an authors' key of its own, and what is exported loads back exactly.
    #[test]
    fn hr_decoder_authors_state_dict_round_trips() {
        let device = Default::default();
        let config = HrDepthDecoderConfig::new([64, 80, 96, 112, 112]);
        let source = config.init::<Cpu>(&device);
        let state = authors_state_dict(&source);
        assert_eq!(state.len(), named_tensors(&source).len(), "keys are unique");
        assert!(state.contains_key("convs.X_13_attention.fc.0.weight"));
        assert_eq!(state["convs.f1.ca.fc.0.weight"].shape.to_vec(), [5, 80]);

        let mut target = config.init::<Cpu>(&device);
        load_hr_decoder(&mut target, &state, "").unwrap();
        assert_eq!(named_tensors(&target), named_tensors(&source));
    }

    /// A missing key or a wrong shape is reported with the authors' key (and both shapes).
    #[test]
    fn hr_decoder_loading_names_the_bad_key() {
        let device = Default::default();
        let config = HrDepthDecoderConfig::new([64, 64, 128, 256, 512]);
        let mut decoder = config.init::<Cpu>(&device);
        let state: NamedTensors = authors_state_dict(&decoder)
            .into_iter()
            .map(|(k, v)| (format!("net.{k}"), v))
            .collect();

        let mut missing = state.clone();
        missing.remove("net.delta_gen2.1.running_var");
        let err = load_hr_decoder(&mut decoder, &missing, "net.").unwrap_err();
        assert!(
            matches!(&err, AuthorsWeightsError::Missing { key } if key == "net.delta_gen2.1.running_var"),
            "{err}"
        );

        let mut wrong = state;
        let key = "net.convs.f4.ca.fc.2.weight".to_string();
        wrong.insert(
            key.clone(),
            TensorData::new(vec![0f32; 32 * 500], [500, 32]),
        );
        match load_hr_decoder(&mut decoder, &wrong, "net.").unwrap_err() {
            AuthorsWeightsError::Shape {
                key: k,
                found,
                expected,
            } => assert_eq!((k, found, expected), (key, vec![500, 32], vec![512, 32])),
            other => panic!("{other}"),
        }
    }
}
