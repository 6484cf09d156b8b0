//! The networks' architecture as data: the choices of depth encoder and decoder, and which
//! image sizes they take. The `model` crate builds networks from a [`MonodepthConfig`].

use serde::{Deserialize, Serialize};

/// Disparity is predicted at 1, 1/2, 1/4 and 1/8 of the input.
pub const NUM_SCALES: usize = 4;

/// The depth network's encoder. Serialised with the command line's names (`resnet18`, ...).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
#[cfg_attr(feature = "clap", derive(clap::ValueEnum))]
pub enum Encoder {
    /// Monodepth2's ResNet18 (11.2 M parameters).
    Resnet18,
    /// ResNet50 with Monodepth2's wiring.
    Resnet50,
    /// MPViT-tiny, the SRD authors' transformer at its smallest.
    MpvitTiny,
    /// MPViT-small, the SRD authors' `mpvitnet` encoder.
    MpvitSmall,
    /// Swin-tiny, the SRD authors' `SwinEncoder(mode="swin_tiny")`.
    SwinTiny,
}

impl Encoder {
    /// The ResNet depth, for the ResNet encoders.
    pub fn resnet_layers(self) -> Option<usize> {
        match self {
            Encoder::Resnet18 => Some(18),
            Encoder::Resnet50 => Some(50),
            _ => None,
        }
    }

    /// The drop-path rate the SRD authors train this encoder with: timm's 0.2 for the
    /// transformers (`networks/mpvit.py:615`), none for a ResNet, which has no blocks to drop.
    pub fn default_drop_path(self) -> f64 {
        match self.resnet_layers() {
            Some(_) => 0.0,
            None => 0.2,
        }
    }
}

/// The depth network's decoder.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
#[cfg_attr(feature = "clap", derive(clap::ValueEnum))]
pub enum Decoder {
    /// Monodepth2's decoder.
    #[default]
    Monodepth2,
    /// HR-Depth's nested decoder as the SRD authors use it.
    Hr,
}

/// Every encoder halves the image five times and the decoders concatenate each scale with the
/// one below upsampled, so both sides must be multiples of 32; the smallest map must also be 2
/// pixels for the 3x3 convolutions' reflection padding, hence at least 64.
pub const SIZE_MULTIPLE: usize = 32;
/// The smallest height or width (see [`SIZE_MULTIPLE`]).
pub const MIN_SIZE: usize = 64;

/// A configuration the networks cannot be built or run with.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum ArchitectureError {
    /// The images' sides are not multiples of [`SIZE_MULTIPLE`] of at least [`MIN_SIZE`].
    #[error(
        "the depth and pose networks take images whose sides are multiples of {SIZE_MULTIPLE}, \
         at least {MIN_SIZE} (got {width}x{height})"
    )]
    Size {
        /// The images' height.
        height: usize,
        /// The images' width.
        width: usize,
    },
    /// A ResNet depth torchvision does not define.
    #[error("ResNet{0} does not exist: choose 18, 34, 50, 101 or 152")]
    ResnetLayers(usize),
    /// A drop-path rate outside [0, 1).
    #[error("a drop-path rate is a probability below 1 (got {0})")]
    DropPathRate(f64),
    /// Drop path asked of an encoder without transformer blocks.
    #[error("drop path drops transformer blocks; a ResNet encoder has none (got rate {0})")]
    DropPathResnet(f64),
}

/// The architecture: everything needed to build networks whose weights then load by name.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct MonodepthConfig {
    /// ResNet depth for the depth encoder when `encoder` is unset (configurations recorded
    /// before the encoder was a choice): 18, 34, 50, 101 or 152.
    pub depth_layers: usize,
    /// ResNet depth for the pose encoder (Monodepth2 uses 18).
    pub pose_layers: usize,
    /// The paper's disparity offset refinement (DA) in the depth decoder, either decoder.
    /// Recorded as `refine_offsets`: configurations recorded before the HR decoder could go
    /// without it recorded `offset_refinement`, which it then ignored
    /// ([`read_offset_refinement`]).
    #[serde(rename = "refine_offsets")]
    pub offset_refinement: bool,
    /// The depth encoder; unset, the ResNet of `depth_layers`.
    pub encoder: Option<Encoder>,
    /// The depth decoder.
    pub decoder: Decoder,
    /// Stochastic depth of a transformer encoder's blocks in training (timm's drop path, the
    /// rate of its last block; earlier blocks' rise linearly from 0). 0 for a ResNet.
    pub drop_path: f64,
}

impl Default for MonodepthConfig {
    /// Monodepth2's networks: ResNet18 encoders, its decoder without offset refinement.
    fn default() -> Self {
        MonodepthConfig {
            depth_layers: 18,
            pose_layers: 18,
            offset_refinement: false,
            encoder: None,
            decoder: Decoder::Monodepth2,
            drop_path: 0.0,
        }
    }
}

impl MonodepthConfig {
    /// Sets the depth encoder, with the drop-path rate it is trained with
    /// ([`Encoder::default_drop_path`]).
    pub fn set_encoder(&mut self, encoder: Encoder) {
        self.encoder = Some(encoder);
        self.drop_path = encoder.default_drop_path();
    }

    /// The depth encoder's ResNet depth, `None` for a transformer encoder.
    pub fn depth_resnet_layers(&self) -> Option<usize> {
        match self.encoder {
            None => Some(self.depth_layers),
            Some(encoder) => encoder.resnet_layers(),
        }
    }

    /// Whether the depth decoder refines disparities by predicted offsets (the paper's Fig. 4).
    pub fn refines_offsets(&self) -> bool {
        self.offset_refinement
    }

    /// The architecture in words (`resnet18 encoder, monodepth2 decoder with offset
    /// refinement, ResNet18 pose network`): two configurations build the same networks
    /// exactly when their descriptions are equal, however they were recorded.
    pub fn describe(&self) -> String {
        let name = |choice: serde_json::Value| choice.as_str().unwrap_or_default().to_string();
        let encoder = match self.encoder {
            Some(encoder) => name(serde_json::json!(encoder)),
            None => format!("resnet{}", self.depth_layers),
        };
        let decoder = name(serde_json::json!(self.decoder));
        let refinement = match self.refines_offsets() {
            true => " with offset refinement",
            false => "",
        };
        format!(
            "{encoder} encoder, {decoder} decoder{refinement}, ResNet{} pose network",
            self.pose_layers
        )
    }

    /// Whether networks of this architecture take `height` x `width` images: the error to
    /// report at start rather than a shape mismatch deep in the first step.
    pub fn check(&self, height: usize, width: usize) -> Result<(), ArchitectureError> {
        for layers in [self.depth_resnet_layers(), Some(self.pose_layers)]
            .into_iter()
            .flatten()
        {
            if ![18, 34, 50, 101, 152].contains(&layers) {
                return Err(ArchitectureError::ResnetLayers(layers));
            }
        }
        let rate = self.drop_path;
        if !(0.0..1.0).contains(&rate) {
            return Err(ArchitectureError::DropPathRate(rate));
        }
        if rate > 0.0 && self.depth_resnet_layers().is_some() {
            return Err(ArchitectureError::DropPathResnet(rate));
        }
        let fits = |side: usize| side >= MIN_SIZE && side.is_multiple_of(SIZE_MULTIPLE);
        if !(fits(height) && fits(width)) {
            return Err(ArchitectureError::Size { height, width });
        }
        Ok(())
    }
}

/// A recorded model configuration of an earlier version read as this one: it recorded
/// `offset_refinement`, which the HR decoder ignored (it always refined), where this version
/// records `refine_offsets`, which both decoders follow.
pub fn read_offset_refinement(model: &mut serde_json::Value) {
    let Some(fields) = model.as_object_mut() else {
        return;
    };
    let Some(old) = fields.remove("offset_refinement") else {
        return;
    };
    let hr = fields.get("decoder").and_then(|d| d.as_str()) == Some("hr");
    let refines = old.as_bool().unwrap_or(false) || hr;
    fields
        .entry("refine_offsets")
        .or_insert(serde_json::Value::Bool(refines));
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn check_names_sizes_and_depths_the_networks_cannot_take() {
        let config = MonodepthConfig {
            encoder: Some(Encoder::MpvitTiny),
            ..MonodepthConfig::default()
        };
        assert_eq!(config.check(192, 640), Ok(()));
        assert_eq!(config.check(64, 96), Ok(()));
        for (height, width) in [(200, 640), (32, 64), (64, 100)] {
            let err = config.check(height, width).unwrap_err();
            assert_eq!(err, ArchitectureError::Size { height, width });
        }
        let odd = MonodepthConfig {
            depth_layers: 20,
            ..MonodepthConfig::default()
        };
        assert_eq!(odd.check(64, 64), Err(ArchitectureError::ResnetLayers(20)));
        let dropping = |encoder, drop_path| MonodepthConfig {
            encoder,
            drop_path,
            ..MonodepthConfig::default()
        };
        assert_eq!(dropping(Some(Encoder::SwinTiny), 0.2).check(64, 64), Ok(()));
        assert_eq!(
            dropping(Some(Encoder::MpvitSmall), 1.0).check(64, 64),
            Err(ArchitectureError::DropPathRate(1.0))
        );
        assert_eq!(
            dropping(None, 0.1).check(64, 64),
            Err(ArchitectureError::DropPathResnet(0.1))
        );
    }
}
