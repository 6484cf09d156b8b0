//! Where the encoders' official ImageNet weights are downloaded from: what the coordinator
//! names when a run starts from random weights, and what the `model` crate's `pretrained`
//! module reads once downloaded.

use crate::architecture::{Encoder, MonodepthConfig};

/// Torchvision's ImageNet ResNet18, the pose encoder's weights (and Monodepth2's encoder's).
pub const TORCHVISION_RESNET18_URL: &str =
    "https://download.pytorch.org/models/resnet18-f37072fd.pth";

/// Where the official ImageNet weights of `model`'s depth encoder are downloaded from: the
/// file itself where its authors link one, else the page listing it.
pub fn official_url(model: &MonodepthConfig) -> &'static str {
    match model.encoder {
        // The links of MPViT's README (github.com/youngwanLEE/MPViT, "ImageNet-1K").
        Some(Encoder::MpvitTiny) => "https://dl.dropbox.com/s/1cmquqyjmaeeg1n/mpvit_tiny.pth",
        Some(Encoder::MpvitSmall) => "https://dl.dropbox.com/s/y3dnmmy8h4npz7a/mpvit_small.pth",
        // The link of Swin's README (github.com/microsoft/Swin-Transformer, ImageNet-22K).
        Some(Encoder::SwinTiny) => {
            "https://github.com/SwinTransformer/storage/releases/download/v1.0.8/swin_tiny_patch4_window7_224_22k.pth"
        }
        Some(Encoder::Resnet18 | Encoder::Resnet50) | None => match model.depth_resnet_layers() {
            Some(18) => TORCHVISION_RESNET18_URL,
            Some(50) => "https://download.pytorch.org/models/resnet50-0676ba61.pth",
            _ => "https://pytorch.org/vision/stable/models.html",
        },
    }
}
