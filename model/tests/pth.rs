//! `.pth` files read by `model::pth::read_pth` equal the golden safetensors they were written
//! from, tensor for tensor and bit for bit (see the golden README, section "pth/").
//!
//! The folder comes from `MONODIST_GOLDEN` (default `../shared/golden`, relative to the
//! workspace).

use std::path::PathBuf;

use model::pth::{PthError, read_pth};
use model::weights::{NamedTensors, read_safetensors, read_weights};

fn golden_dir() -> PathBuf {
    std::env::var_os("MONODIST_GOLDEN")
        .map(PathBuf::from)
        .unwrap_or_else(|| {
            PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/../../shared/golden"))
        })
}

fn pth(file: &str) -> NamedTensors {
    let path = golden_dir().join("pth").join(file);
    read_pth(&path).unwrap_or_else(|e| panic!("{e} (set MONODIST_GOLDEN)"))
}

/// The tensors of `file` whose names start with `prefix`, the prefix stripped.
fn safetensors_under(file: &str, prefix: &str) -> NamedTensors {
    let path = golden_dir().join(file);
    let all = read_safetensors(&path).unwrap_or_else(|e| panic!("{e} (set MONODIST_GOLDEN)"));
    strip(all, prefix)
}

fn strip(tensors: NamedTensors, prefix: &str) -> NamedTensors {
    tensors
        .into_iter()
        .filter_map(|(k, v)| k.strip_prefix(prefix).map(|k| (k.to_string(), v)))
        .collect()
}

/// All shards `md2_resnet18_weights.*.safetensors`, merged.
fn md2_weights() -> NamedTensors {
    let mut out = NamedTensors::new();
    for entry in std::fs::read_dir(golden_dir()).expect("golden folder") {
        let path = entry.unwrap().path();
        let name = path.file_name().unwrap().to_string_lossy().into_owned();
        if name.starts_with("md2_resnet18_weights.") && name.ends_with(".safetensors") {
            out.extend(read_safetensors(&path).unwrap());
        }
    }
    out
}

/// The cut-down Monodepth2 encoder the md2 `.pth` files hold: `encoder.conv1`, `encoder.bn1`
/// and `encoder.layer1.*` in `encoder.pth`'s names.
fn md2_encoder_subset() -> NamedTensors {
    strip(md2_weights(), "encoder.")
        .into_iter()
        .filter(|(k, _)| {
            ["encoder.conv1.", "encoder.bn1.", "encoder.layer1."]
                .iter()
                .any(|p| k.starts_with(p))
        })
        .collect()
}

/// Same names, shapes and f32 bits on both sides.
fn assert_identical(got: &NamedTensors, want: &NamedTensors) {
    let missing: Vec<_> = want.keys().filter(|k| !got.contains_key(*k)).collect();
    let extra: Vec<_> = got.keys().filter(|k| !want.contains_key(*k)).collect();
    assert!(
        missing.is_empty() && extra.is_empty(),
        "missing {missing:?}, extra {extra:?}"
    );
    for (name, w) in want {
        let g = &got[name];
        assert_eq!(g.shape, w.shape, "{name}: shape");
        let (g, w) = (g.to_vec::<f32>().unwrap(), w.to_vec::<f32>().unwrap());
        let differ = g
            .iter()
            .zip(&w)
            .filter(|(a, b)| a.to_bits() != b.to_bits())
            .count();
        assert_eq!(differ, 0, "{name}: {differ} of {} values differ", w.len());
    }
    println!("{} tensors identical", want.len());
}

/// Round every value to f16 and back, as `tensor.half()` then `.float()` does.
fn through_f16(tensors: NamedTensors) -> NamedTensors {
    tensors
        .into_iter()
        .map(|(k, v)| {
            let values: Vec<f32> = v
                .to_vec::<f32>()
                .unwrap()
                .into_iter()
                .map(|x| half::f16::from_f32(x).to_f32())
                .collect();
            (k, burn::tensor::TensorData::new(values, v.shape.clone()))
        })
        .collect()
}

#[test]
#[ignore = "needs MONODIST_GOLDEN"]
fn mpvit_pth_matches_safetensors() {
    let want = safetensors_under("srd_nets_golden.safetensors", "mpvit.param.");
    assert_identical(&pth("mpvit_golden.pth"), &want);
}

#[test]
#[ignore = "needs MONODIST_GOLDEN"]
fn swin_pth_matches_safetensors() {
    let want = safetensors_under("srd_nets_golden.safetensors", "swin.param.");
    assert_identical(&pth("swin_golden.pth"), &want);
}

#[test]
#[ignore = "needs MONODIST_GOLDEN"]
fn md2_encoder_pth_skips_non_tensors() {
    let got = pth("md2_encoder.pth");
    for key in ["height", "width", "use_stereo"] {
        assert!(!got.contains_key(key), "{key} should be skipped");
    }
    assert_identical(&got, &md2_encoder_subset());
}

#[test]
#[ignore = "needs MONODIST_GOLDEN"]
fn f16_data_parallel_pth_matches_rounded_safetensors() {
    let want = through_f16(md2_encoder_subset());
    assert_identical(&pth("resnet_module_prefix.pth"), &want);
}

#[test]
fn missing_file_is_an_error_naming_it() {
    let path = PathBuf::from("/nonexistent/weights.pth");
    let err = read_pth(&path).unwrap_err();
    assert!(matches!(err, PthError::Io { .. }), "{err:?}");
    assert!(
        err.to_string().contains("/nonexistent/weights.pth"),
        "{err}"
    );
}

#[test]
fn non_checkpoint_is_an_error_naming_it() {
    let dir = std::env::temp_dir().join(format!("monodist-pth-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("not_a_checkpoint.pth");
    std::fs::write(&path, b"this is not a pickle nor a zip archive\n").unwrap();
    let err = read_pth(&path).unwrap_err();
    std::fs::remove_dir_all(&dir).unwrap();
    assert!(
        matches!(err, PthError::Format { .. } | PthError::Empty { .. }),
        "{err:?}"
    );
    assert!(err.to_string().contains("not_a_checkpoint.pth"), "{err}");
}

#[test]
#[ignore = "needs MONODIST_GOLDEN"]
fn read_weights_dispatches_on_extension() {
    let from_pth = read_weights(&golden_dir().join("pth").join("md2_encoder.pth")).unwrap();
    assert_identical(&from_pth, &md2_encoder_subset());
    let from_safetensors = read_weights(&golden_dir().join("srd_nets_golden.safetensors")).unwrap();
    let want = read_safetensors(&golden_dir().join("srd_nets_golden.safetensors")).unwrap();
    assert_identical(&from_safetensors, &want);
}
