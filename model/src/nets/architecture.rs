//! The choices of depth encoder and decoder, and which image sizes they take.

use serde::{Deserialize, Serialize};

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
}

/// The depth network's decoder.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
#[cfg_attr(feature = "clap", derive(clap::ValueEnum))]
pub enum Decoder {
    /// Monodepth2's decoder; offset refinement as `offset_refinement` says.
    #[default]
    Monodepth2,
    /// HR-Depth's nested decoder as the SRD authors use it: always with offset refinement.
    Hr,
}

/// Every encoder halves the image five times and the decoders concatenate each scale with the
/// one below upsampled, so both sides must be multiples of 32; the smallest map must also be 2
/// pixels for the 3x3 convolutions' reflection padding, hence at least 64.
pub const SIZE_MULTIPLE: usize = 32;
/// The smallest height or width (see [`SIZE_MULTIPLE`]).
pub const MIN_SIZE: usize = 64;

/// A configuration the networks cannot be built or run with.
#[derive(Debug, thiserror::Error, PartialEq, Eq)]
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
}
