//! The golden folder and the reduced network configurations its tensors were made with.
#![allow(dead_code)] // each test binary uses its own part of it

use std::path::PathBuf;

use model::nets::mpvit::MpvitConfig;
use model::nets::swin::SwinConfig;

/// `MONODIST_GOLDEN`, or `../shared/golden` relative to the workspace.
pub fn golden_dir() -> PathBuf {
    std::env::var_os("MONODIST_GOLDEN")
        .map(PathBuf::from)
        .unwrap_or_else(|| {
            PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/../../shared/golden"))
        })
}

/// The JSON metadata entry `key` of `srd_nets_golden.safetensors`.
fn srd_nets_metadata(key: &str) -> serde_json::Value {
    let path = golden_dir().join("srd_nets_golden.safetensors");
    let bytes = std::fs::read(&path).unwrap_or_else(|e| panic!("{path:?}: {e}"));
    let (_, metadata) = model::weights::decode_with_metadata(&bytes).unwrap();
    serde_json::from_str(&metadata[key]).unwrap()
}

/// An MPViT configuration as the golden generators record it (`num_stages`, `num_path`, ...).
pub fn mpvit_config(json: &serde_json::Value) -> MpvitConfig {
    MpvitConfig::new(
        json["num_stages"].as_u64().unwrap() as usize,
        list(json, "num_path"),
        list(json, "num_layers"),
        list(json, "embed_dims"),
        list(json, "mlp_ratios"),
        list(json, "num_heads"),
    )
}

fn list(json: &serde_json::Value, key: &str) -> Vec<usize> {
    serde_json::from_value(json[key].clone()).unwrap()
}

/// The reduced MPViT configuration the golden set was made with, from its metadata.
pub fn mpvit_golden_config() -> MpvitConfig {
    mpvit_config(&srd_nets_metadata("mpvit.config"))
}

/// The reduced Swin configuration the golden set was made with, from its metadata.
pub fn swin_golden_config() -> SwinConfig {
    let json = srd_nets_metadata("swin.config");
    let number = |key: &str| json[key].as_u64().unwrap() as usize;
    // The generated set's one change to the authors' code: `conv.0` takes `embed_dim`.
    assert_eq!(number("conv0_in_channels"), number("embed_dim"));
    SwinConfig::new(
        number("embed_dim"),
        list(&json, "depths"),
        list(&json, "num_heads"),
    )
    .with_window_size(number("window_size"))
    .with_mlp_ratio(json["mlp_ratio"].as_f64().unwrap())
    .with_patch_size(number("patch_size"))
}
