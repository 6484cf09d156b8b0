//! The networks: a depth network (an encoder of [`Encoder`]'s choice + a disparity decoder of
//! [`Decoder`]'s) and a pose network (ResNet on two stacked frames + pose decoder).

pub mod authors_keys;
pub mod depth_decoder;
pub mod hr_decoder;
pub mod hr_layers;
pub mod layers;
pub mod mpvit;
pub mod mpvit_layers;
pub mod offset;
pub mod pose_decoder;
pub mod resnet;
pub mod swin;
pub mod swin_layers;

use burn::module::Module;
use burn::tensor::Tensor;
use burn::tensor::backend::Backend;
use config::{Decoder, Encoder, MonodepthConfig};
use depth_decoder::{DepthDecoder, DepthDecoderConfig, DepthOutput};
use hr_decoder::{HrDepthDecoder, HrDepthDecoderConfig};
use mpvit::{Mpvit, MpvitConfig};
use pose_decoder::PoseDecoder;
use resnet::{ResnetEncoder, ResnetEncoderConfig};
use swin::{Swin, SwinConfig};

/// The five channel counts of a four-stage transformer encoder.
fn five(channels: Vec<usize>) -> [usize; 5] {
    channels
        .try_into()
        .expect("the transformer presets have four stages")
}

/// The depth network: images to disparities at four scales. One encoder and one decoder are
/// set; the others are `None`, which burn leaves out of the parameter paths, so a ResNet with
/// Monodepth2's decoder keeps the names `encoder.*` and `decoder.*` it always had.
#[derive(Module, Debug)]
pub struct DepthNet<B: Backend> {
    /// ResNet on one image (Monodepth2's normalisation inside).
    pub encoder: Option<ResnetEncoder<B>>,
    /// MPViT on the image as it is.
    pub mpvit: Option<Mpvit<B>>,
    /// Swin on the image as it is.
    pub swin: Option<Swin<B>>,
    /// Monodepth2's disparity decoder, optionally with offset refinement.
    pub decoder: Option<DepthDecoder<B>>,
    /// HR-Depth's decoder with offset refinement.
    pub hr_decoder: Option<HrDepthDecoder<B>>,
}

impl<B: Backend> DepthNet<B> {
    /// The depth network of `config`: exactly one encoder field and one decoder field are set.
    fn init(config: &MonodepthConfig, device: &B::Device) -> Self {
        let mut net = DepthNet {
            encoder: None,
            mpvit: None,
            swin: None,
            decoder: None,
            hr_decoder: None,
        };
        let num_ch_enc = match config.encoder {
            Some(Encoder::SwinTiny) => {
                let swin = SwinConfig::swin_tiny().with_drop_path_rate(config.drop_path);
                net.swin = Some(swin.init(device));
                five(swin.out_channels())
            }
            Some(kind @ (Encoder::MpvitTiny | Encoder::MpvitSmall)) => {
                let mpvit = match kind {
                    Encoder::MpvitTiny => MpvitConfig::tiny(),
                    _ => MpvitConfig::small(),
                }
                .with_drop_path_rate(config.drop_path);
                net.mpvit = Some(mpvit.init(device));
                five(mpvit.out_channels())
            }
            None | Some(Encoder::Resnet18 | Encoder::Resnet50) => {
                let layers = config.depth_resnet_layers().expect("a ResNet encoder");
                let resnet = ResnetEncoderConfig::new().with_layers(layers);
                net.encoder = Some(resnet.init(device));
                resnet.num_ch_enc()
            }
        };
        match config.decoder {
            Decoder::Monodepth2 => {
                let decoder = DepthDecoderConfig::new(num_ch_enc)
                    .with_offset_refinement(config.offset_refinement);
                net.decoder = Some(decoder.init(device));
            }
            Decoder::Hr => {
                let decoder = HrDepthDecoderConfig::new(num_ch_enc)
                    .with_offset_refinement(config.offset_refinement);
                net.hr_decoder = Some(decoder.init(device))
            }
        }
        net
    }

    /// Disparities in (0, 1) at scales 0..3 (and the refinement's offsets) for images
    /// `[B, 3, H, W]` in [0, 1].
    pub fn forward(&self, images: Tensor<B, 4>) -> DepthOutput<B> {
        let features = self.features(images);
        if let Some(decoder) = &self.decoder {
            return decoder.forward(features);
        }
        let decoder = self.hr_decoder.as_ref().expect("a depth decoder");
        let features: [Tensor<B, 4>; 5] = features.try_into().expect("five feature maps");
        let out = decoder.forward(features);
        DepthOutput {
            disps: out.disps.into(),
            offsets: out.deltas,
        }
    }

    /// The encoder's five feature maps, finest (H/2) first.
    pub fn features(&self, images: Tensor<B, 4>) -> Vec<Tensor<B, 4>> {
        if let Some(encoder) = &self.encoder {
            encoder.forward(images, 1)
        } else if let Some(encoder) = &self.mpvit {
            encoder.forward(images).into()
        } else {
            let encoder = self.swin.as_ref().expect("a depth encoder");
            encoder.forward(images).into()
        }
    }
}

/// The pose network: a pair of frames to their relative motion.
#[derive(Module, Debug)]
pub struct PoseNet<B: Backend> {
    /// ResNet on two frames stacked along channels.
    pub encoder: ResnetEncoder<B>,
    /// Features to axis-angle and translation.
    pub decoder: PoseDecoder<B>,
}

impl<B: Backend> PoseNet<B> {
    /// Axis-angle and translation `[B, 2, 1, 3]` for a pair stacked in temporal order
    /// `[B, 6, H, W]`: `groups` batches of pairs stacked, each with BatchNorm statistics of its
    /// own in training, as if each ran alone.
    pub fn forward(&self, pairs: Tensor<B, 4>, groups: usize) -> (Tensor<B, 4>, Tensor<B, 4>) {
        let features = self.encoder.forward(pairs, groups);
        self.decoder.forward(features[4].clone())
    }
}

/// Depth and pose networks: the student that trains, and (a frozen copy) the teacher.
#[derive(Module, Debug)]
pub struct Monodepth<B: Backend> {
    /// Images to disparities.
    pub depth: DepthNet<B>,
    /// Frame pairs to relative poses.
    pub pose: PoseNet<B>,
}

impl<B: Backend> Monodepth<B> {
    /// Both networks of `config`, freshly initialised (random weights; ImageNet ones load
    /// afterwards).
    pub fn init(config: &MonodepthConfig, device: &B::Device) -> Self {
        let pose_encoder = ResnetEncoderConfig::new()
            .with_layers(config.pose_layers)
            .with_num_input_images(2);
        Monodepth {
            depth: DepthNet::init(config, device),
            pose: PoseNet {
                encoder: pose_encoder.init(device),
                decoder: PoseDecoder::new(pose_encoder.num_ch_enc()[4], device),
            },
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::backend::Cpu;
    use crate::params::{Select, flatten};
    use crate::train::to_host;
    use crate::weights::{apply_named, named_tensors};
    use burn::backend::Autodiff;
    use burn::module::AutodiffModule;
    use burn::tensor::Distribution;

    /// The default architecture keeps the parameter names of checkpoints and Monodepth2's
    /// converted weights: `depth.encoder.*`, `depth.decoder.*`, `pose.*`.
    #[test]
    fn default_keeps_monodepth2_names() {
        let net = Monodepth::<Cpu>::init(&MonodepthConfig::default(), &Default::default());
        let names = named_tensors(&net);
        assert!(names.contains_key("depth.encoder.conv1.weight"));
        assert!(names.contains_key("depth.decoder.dispconvs.0.conv.weight"));
        let prefixes = ["depth.encoder.", "depth.decoder.", "pose."];
        let stray: Vec<_> = names
            .keys()
            .filter(|k| !prefixes.iter().any(|p| k.starts_with(p)))
            .collect();
        assert!(stray.is_empty(), "{stray:?}");
    }

    /// A ResNet with the HR decoder and offset refinement gives what Monodepth2's gives the
    /// losses: four disparities at 1, 1/2, 1/4, 1/8 and three offset fields.
    #[test]
    fn hr_decoder_outputs_like_monodepth2s() {
        let device = Default::default();
        let config = MonodepthConfig {
            decoder: Decoder::Hr,
            offset_refinement: true,
            ..MonodepthConfig::default()
        };
        let net = Monodepth::<Cpu>::init(&config, &device);
        let images = Tensor::random([1, 3, 64, 96], Distribution::Uniform(0.0, 1.0), &device);
        let out = net.depth.forward(images);
        let dims = |ts: &[Tensor<Cpu, 4>]| ts.iter().map(|t| t.dims()).collect::<Vec<_>>();
        let expected = |c| (0..4).map(|s| [1, c, 64 >> s, 96 >> s]).collect::<Vec<_>>();
        assert_eq!(dims(&out.disps), expected(1));
        assert_eq!(dims(&out.offsets), expected(2)[..3]);
    }

    /// Two batches of pairs in one training pass give what two passes give: the same poses,
    /// the same gradients and the same running statistics (updated in the same order).
    #[test]
    fn pose_pairs_in_one_pass_equal_one_pass_each() {
        type A = Autodiff<Cpu>;
        let device = Default::default();
        let config = ResnetEncoderConfig::new().with_num_input_images(2);
        let init = || PoseNet::<A> {
            encoder: config.init(&device),
            decoder: PoseDecoder::new(config.num_ch_enc()[4], &device),
        };
        // Two nets with equal weights and statistics of their own (a clone would share its
        // running statistics, and parameters initialise lazily, on first use).
        let weights = named_tensors(&init());
        let nets = [0, 1].map(|_| {
            let mut net = init();
            apply_named(&mut net, weights.clone()).unwrap();
            net
        });
        let pairs: Vec<Tensor<A, 4>> = (0..2)
            .map(|_| Tensor::random([2, 6, 64, 96], Distribution::Uniform(0.0, 1.0), &device))
            .collect();
        let run = |net: &PoseNet<A>, stacked: bool| {
            let (axisangle, translation) = if stacked {
                net.forward(Tensor::cat(pairs.clone(), 0), 2)
            } else {
                let outputs: Vec<_> = pairs.iter().map(|p| net.forward(p.clone(), 1)).collect();
                let (a, t): (Vec<_>, Vec<_>) = outputs.into_iter().unzip();
                (Tensor::cat(a, 0), Tensor::cat(t, 0))
            };
            let poses = Tensor::cat(vec![axisangle, translation], 3);
            let grads = (poses.clone() * poses.clone()).sum().backward();
            let grad = net.encoder.conv1.weight.grad(&grads).unwrap();
            let n = grad.shape().num_elements();
            (
                to_host(poses.inner().flatten(0, 3)),
                to_host(grad.reshape([n])),
                to_host(flatten(&net.valid(), Select::RunningStats)),
            )
        };
        let (one, each) = (run(&nets[0], true), run(&nets[1], false));
        for (what, a, b) in [
            ("poses", &one.0, &each.0),
            ("conv1 gradient", &one.1, &each.1),
            ("running statistics", &one.2, &each.2),
        ] {
            let scale = b.iter().fold(0f32, |m, v| m.max(v.abs()));
            let error = a.iter().zip(b).fold(0f32, |m, (x, y)| m.max((x - y).abs()));
            assert!(
                error <= 1e-5 * scale,
                "{what}: max error {error} of {scale}"
            );
        }
    }
}
