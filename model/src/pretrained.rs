//! ImageNet weights for the encoders, read straight from the files their authors publish, and
//! which file serves which network.
//!
//! - **The depth encoder** takes the file of its own architecture ([`TrainConfig::pretrained`]):
//!   torchvision's ResNet18 or ResNet50 (`resnet18-f37072fd.pth`, `resnet50-0676ba61.pth`),
//!   MPViT's `mpvit_tiny.pth` or `mpvit_small.pth`, Swin's
//!   `swin_tiny_patch4_window7_224_22k.pth` (the last three `{'model': state dict}`), under
//!   their official key names. Where they come from: [`config::pretrained_urls`].
//! - **The pose encoder** is Monodepth2's ResNet on two stacked frames, built from
//!   torchvision's ImageNet ResNet with the first convolution repeated over the frames and
//!   halved ([`TrainConfig::pose_pretrained_file`]: the depth encoder's file when that is the
//!   same ResNet, else [`TrainConfig::pose_pretrained`]).
//!
//! Nothing is dropped without being named: keys of a file no tensor takes (classifier heads,
//! buffers computed here, aliases) and tensors that keep their initialisation (Swin's
//! additions for dense prediction, which the classifier lacks) are listed in [`Loaded`]. A
//! tensor the encoder needs that the file lacks, or has with another shape, is an error naming
//! the key (and both shapes); nothing of that file is then applied.

use std::fmt;
use std::path::{Path, PathBuf};

use burn::tensor::backend::Backend;
use config::TrainConfig;

use crate::nets::authors_keys::{AuthorsWeightsError, KeyReport};
use crate::nets::resnet::{self, ResnetEncoder, ResnetEncoderConfig};
use crate::nets::{DepthNet, Monodepth, mpvit, swin};
use crate::weights::{
    NamedTensors, WeightsError, abbreviate, apply_named, named_tensors, read_weights,
    repeat_input_channels,
};

/// Which network a file was for.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Network {
    /// The depth network's encoder.
    DepthEncoder,
    /// The pose network's ResNet.
    PoseEncoder,
}

impl fmt::Display for Network {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            Network::DepthEncoder => "depth encoder",
            Network::PoseEncoder => "pose encoder",
        })
    }
}

/// Why ImageNet weights could not be loaded.
#[derive(Debug, thiserror::Error)]
pub enum PretrainedError {
    /// The file cannot be read (the error names it).
    #[error(transparent)]
    Read(#[from] WeightsError),
    /// The file does not hold the network's weights.
    // `problem` is in the message, not the source chain, so that it is said once.
    #[error("{} does not fit the {network}: {problem}", path.display())]
    Fit {
        /// The file.
        path: PathBuf,
        /// The network it was for.
        network: Network,
        /// The key missing or of the wrong shape.
        problem: AuthorsWeightsError,
    },
}

/// One file loaded into one network, and what of it was left aside.
#[derive(Debug, Clone, PartialEq)]
pub struct Loaded {
    /// The network.
    pub network: Network,
    /// The file.
    pub path: PathBuf,
    /// Tensors taken, keys unused, tensors that kept their initialisation.
    pub report: KeyReport,
}

impl fmt::Display for Loaded {
    /// One line naming the file, what it gave, and (abbreviated) what it did not.
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let KeyReport {
            loaded,
            unused,
            kept,
        } = &self.report;
        write!(
            f,
            "{}: {loaded} tensors from {}",
            self.network,
            self.path.display()
        )?;
        let names =
            |keys: &[String]| abbreviate(&keys.iter().map(String::as_str).collect::<Vec<_>>());
        if !kept.is_empty() {
            let n = kept.len();
            write!(
                f,
                "; {n} not in the file kept their initialisation: {}",
                names(kept)
            )?;
        }
        if !unused.is_empty() {
            let n = unused.len();
            write!(f, "; {n} keys of the file unused: {}", names(unused))?;
        }
        Ok(())
    }
}

/// Load the official ImageNet weights of the depth network's encoder (see the [module
/// documentation](self)) from `file`, leaving the decoder as it is.
pub fn load_depth_encoder<B: Backend>(
    net: &mut DepthNet<B>,
    file: &NamedTensors,
) -> Result<KeyReport, AuthorsWeightsError> {
    if let Some(encoder) = &mut net.encoder {
        resnet::load_imagenet(encoder, file)
    } else if let Some(encoder) = &mut net.mpvit {
        mpvit::load_imagenet(encoder, file)
    } else {
        let encoder = net.swin.as_mut().expect("a depth encoder");
        swin::load_imagenet(encoder, file)
    }
}

/// Load torchvision's ImageNet ResNet of `layers` from `file` into the pose encoder, as
/// Monodepth2 builds it: checked as a single-image ResNet's, then the first convolution
/// repeated over the stacked frames and divided by their number.
pub fn load_pose_encoder<B: Backend>(
    encoder: &mut ResnetEncoder<B>,
    layers: usize,
    file: &NamedTensors,
) -> Result<KeyReport, AuthorsWeightsError> {
    let device = encoder.conv1.weight.device();
    let frames = encoder.conv1.weight.dims()[1] / 3;
    let mut single = ResnetEncoderConfig::new()
        .with_layers(layers)
        .init::<B>(&device);
    let report = resnet::load_imagenet(&mut single, file)?;
    let mut tensors = named_tensors(&single);
    let conv1 = tensors.get_mut("conv1.weight").expect("a ResNet has conv1");
    *conv1 = repeat_input_channels(conv1, frames);
    apply_named(encoder, tensors)?;
    Ok(report)
}

/// Load the ImageNet weights `config` names into freshly built networks: the depth encoder
/// from [`TrainConfig::pretrained`], the pose encoder from
/// [`TrainConfig::pose_pretrained_file`], each file read once. What each file gave is
/// returned, to be logged; networks without a file keep their initialisation.
pub fn load_configured<B: Backend>(
    model: &mut Monodepth<B>,
    config: &TrainConfig,
) -> Result<Vec<Loaded>, PretrainedError> {
    let depth_file = match config.pretrained.as_deref() {
        Some(path) => Some((path, read_weights(path)?)),
        None => None,
    };
    let mut loaded = Vec::new();
    if let Some((path, tensors)) = &depth_file {
        let report = load_depth_encoder(&mut model.depth, tensors)
            .map_err(|problem| fit(path, Network::DepthEncoder, problem))?;
        loaded.push(done(Network::DepthEncoder, path, report));
    }
    if let Some(path) = config.pose_pretrained_file() {
        let read_here;
        let tensors = match &depth_file {
            Some((depth_path, tensors)) if *depth_path == path => tensors,
            _ => {
                read_here = read_weights(path)?;
                &read_here
            }
        };
        let layers = config.model.pose_layers;
        let report = load_pose_encoder(&mut model.pose.encoder, layers, tensors)
            .map_err(|problem| fit(path, Network::PoseEncoder, problem))?;
        loaded.push(done(Network::PoseEncoder, path, report));
    }
    Ok(loaded)
}

fn fit(path: &Path, network: Network, problem: AuthorsWeightsError) -> PretrainedError {
    PretrainedError::Fit {
        path: path.into(),
        network,
        problem,
    }
}

fn done(network: Network, path: &Path, report: KeyReport) -> Loaded {
    Loaded {
        network,
        path: path.into(),
        report,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::backend::Cpu;
    use burn::tensor::TensorData;
    use config::{Encoder, MonodepthConfig};

    /// A torchvision ResNet18 state dict (random weights under torchvision's names, with its
    /// classifier), as `resnet18-f37072fd.pth` holds one.
    fn torchvision_resnet18() -> NamedTensors {
        let encoder = ResnetEncoderConfig::new().init::<Cpu>(&Default::default());
        let mut state: NamedTensors = named_tensors(&encoder)
            .into_iter()
            .map(|(k, v)| {
                let k = k
                    .replace("downsample.conv.", "downsample.0.")
                    .replace("downsample.bn.", "downsample.1.");
                (k, v)
            })
            .collect();
        state.insert("fc.weight".into(), TensorData::zeros::<f32, _>([1000, 512]));
        state.insert("fc.bias".into(), TensorData::zeros::<f32, _>([1000]));
        state
    }

    fn under(tensors: &NamedTensors, prefix: &str) -> NamedTensors {
        tensors
            .iter()
            .filter_map(|(k, v)| Some((k.strip_prefix(prefix)?.to_string(), v.clone())))
            .collect()
    }

    /// A folder removed when dropped.
    struct Scratch(PathBuf);

    impl Drop for Scratch {
        fn drop(&mut self) {
            let _ = std::fs::remove_dir_all(&self.0);
        }
    }

    /// `tensors` as a safetensors file of its own, in a folder removed with the guard.
    fn written(tensors: &NamedTensors, test: &str) -> (PathBuf, Scratch) {
        let name = format!("monodist-pretrained-{test}-{}", std::process::id());
        let dir = std::env::temp_dir().join(name);
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("weights.safetensors");
        let bytes = crate::weights::encode_safetensors(tensors, None).unwrap();
        std::fs::write(&path, bytes).unwrap();
        (path, Scratch(dir))
    }

    /// One torchvision file gives both encoders of a ResNet18 network: the depth encoder as it
    /// is (`downsample.0/1` mapped), the pose encoder with conv1 repeated over both frames and
    /// halved; the classifier is named, not dropped silently.
    #[test]
    fn a_torchvision_file_builds_both_encoders_as_monodepth2_does() {
        let file = torchvision_resnet18();
        let (path, _dir) = written(&file, "both");
        let mut config = TrainConfig::baseline("d".into(), "s".into());
        config.pretrained = Some(path.clone());
        let mut model = Monodepth::<Cpu>::init(&config.model, &Default::default());
        let loaded = load_configured(&mut model, &config).unwrap();

        let networks: Vec<_> = loaded.iter().map(|l| l.network).collect();
        assert_eq!(networks, [Network::DepthEncoder, Network::PoseEncoder]);
        for l in &loaded {
            assert_eq!(l.report.unused, ["fc.bias", "fc.weight"], "{l}");
            assert!(l.report.kept.is_empty(), "{l}");
            assert_eq!(l.report.loaded, file.len() - 2);
        }
        let ours = named_tensors(&model);
        let key = "layer2.0.downsample.0.weight";
        assert_eq!(
            ours["depth.encoder.layer2.0.downsample.conv.weight"],
            file[key]
        );
        let pose = under(&ours, "pose.encoder.");
        let stacked = repeat_input_channels(&file["conv1.weight"], 2);
        assert_eq!(pose["conv1.weight"].shape.to_vec(), [64, 6, 7, 7]);
        assert_eq!(pose["conv1.weight"], stacked);
        assert_eq!(
            pose["layer4.1.bn2.running_var"],
            file["layer4.1.bn2.running_var"]
        );
    }

    /// A key the encoder needs that the file lacks, or has with another shape, is an error
    /// naming it (and both shapes), and nothing of the file is applied.
    #[test]
    fn a_file_that_does_not_fit_is_named_and_loads_nothing() {
        let model = Monodepth::<Cpu>::init(&MonodepthConfig::default(), &Default::default());
        let mut net = model.depth;
        let before = named_tensors(&net);
        let mut missing = torchvision_resnet18();
        missing.remove("layer3.1.conv2.weight");
        let err = load_depth_encoder(&mut net, &missing).unwrap_err();
        assert!(
            matches!(&err, AuthorsWeightsError::Missing { key } if key == "layer3.1.conv2.weight"),
            "{err}"
        );
        let mut reshaped = torchvision_resnet18();
        reshaped.insert("bn1.weight".into(), TensorData::zeros::<f32, _>([32]));
        let err = load_depth_encoder(&mut net, &reshaped).unwrap_err();
        assert_eq!(
            err.to_string(),
            "`bn1.weight` has shape [32]; the network expects [64]"
        );
        assert_eq!(named_tensors(&net), before, "nothing applied");
    }

    /// The error of a configured file names the file, the network and the key, once.
    #[test]
    fn a_configured_file_of_another_encoder_is_named_with_its_network() {
        let (path, _dir) = written(&torchvision_resnet18(), "other");
        let mut config = TrainConfig::baseline("d".into(), "s".into());
        config.model.encoder = Some(Encoder::MpvitTiny);
        config.pretrained = Some(path.clone());
        let mut model = Monodepth::<Cpu>::init(&config.model, &Default::default());
        let err = load_configured(&mut model, &config).unwrap_err();
        let message = err.to_string();
        let start = format!(
            "{} does not fit the depth encoder: the state dict has no `",
            path.display()
        );
        assert!(message.starts_with(&start), "{message}");
        assert!(
            std::error::Error::source(&err).is_none(),
            "said once: {message}"
        );
    }

    #[test]
    fn a_report_names_the_file_and_what_it_left() {
        let loaded = Loaded {
            network: Network::DepthEncoder,
            path: "swin.pth".into(),
            report: KeyReport {
                loaded: 3,
                unused: vec!["head.weight".into(), "norm.bias".into()],
                kept: vec!["conv.0.weight".into()],
            },
        };
        assert_eq!(
            loaded.to_string(),
            "depth encoder: 3 tensors from swin.pth; 1 not in the file kept their \
             initialisation: conv.0.weight; 2 keys of the file unused: head.weight, norm.bias"
        );
    }
}
