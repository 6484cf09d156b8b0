//! `.pth` files read by `model::pth::read_pth` equal the golden safetensors they were written
//! from, tensor for tensor and bit for bit (see the golden README, section "pth/"), and the
//! MPViT and Swin files, laid out as the official ImageNet checkpoints are, load through
//! `model::pretrained` (what `--pretrained` does) into their encoders exactly.
//!
//! The folder comes from `MONODIST_GOLDEN` (default `../shared/golden`, relative to the
//! workspace).

mod common;

use std::path::PathBuf;

use common::{golden_dir, mpvit_golden_config, swin_golden_config};
use model::backend::Cpu;
use model::nets::DepthNet;
use model::nets::authors_keys::AuthorsWeightsError;
use model::pretrained::load_depth_encoder;
use model::pth::{PthError, read_pth};
use model::weights::{NamedTensors, read_safetensors, read_weights};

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

/// A depth network of the golden reduced MPViT or Swin encoder alone, as `--pretrained` loads
/// it (no decoder: it keeps its initialisation either way).
fn golden_encoder_net(mpvit: bool) -> DepthNet<Cpu> {
    let device = Default::default();
    DepthNet {
        encoder: None,
        mpvit: mpvit.then(|| mpvit_golden_config().init(&device)),
        swin: (!mpvit).then(|| swin_golden_config().init(&device)),
        decoder: None,
        hr_decoder: None,
    }
}

/// The `.pth` file through `read_weights` and `load_depth_encoder`, the `--pretrained` path.
fn load_pretrained(net: &mut DepthNet<Cpu>, file: &str) -> Result<(), AuthorsWeightsError> {
    let tensors = read_weights(&golden_dir().join("pth").join(file)).unwrap();
    let report = load_depth_encoder(net, &tensors)?;
    assert!(report.kept.is_empty(), "{report:?}");
    assert!(report.unused.is_empty(), "{report:?}");
    assert_eq!(report.loaded, tensors.len());
    Ok(())
}

#[test]
#[ignore = "needs MONODIST_GOLDEN"]
fn mpvit_pth_through_pretrained_gives_the_golden_parameters() {
    let mut net = golden_encoder_net(true);
    load_pretrained(&mut net, "mpvit_golden.pth").unwrap();
    let ours = model::nets::mpvit::authors_state_dict(net.mpvit.as_ref().unwrap());
    let want = safetensors_under("srd_nets_golden.safetensors", "mpvit.param.");
    assert_identical(&ours, &want);
}

#[test]
#[ignore = "needs MONODIST_GOLDEN"]
fn swin_pth_through_pretrained_gives_the_golden_parameters() {
    let mut net = golden_encoder_net(false);
    load_pretrained(&mut net, "swin_golden.pth").unwrap();
    let ours = model::nets::swin::authors_state_dict(net.swin.as_ref().unwrap());
    let want = safetensors_under("srd_nets_golden.safetensors", "swin.param.");
    assert_identical(&ours, &want);
}

/// Each encoder refuses the other's file, naming the first key it needs and does not find.
#[test]
#[ignore = "needs MONODIST_GOLDEN"]
fn the_other_encoders_pth_is_refused_naming_a_key() {
    for (mpvit, file) in [(true, "swin_golden.pth"), (false, "mpvit_golden.pth")] {
        let mut net = golden_encoder_net(mpvit);
        let err = load_pretrained(&mut net, file).unwrap_err();
        let AuthorsWeightsError::Missing { key } = &err else {
            panic!("{file}: {err}");
        };
        let message = err.to_string();
        assert!(message.contains(&format!("`{key}`")), "{message}");
        println!("{file}: {message}");
    }
}

/// The reduced MPViT's file does not fit the real MPViT-tiny: a key of another shape is
/// refused with both shapes.
#[test]
#[ignore = "needs MONODIST_GOLDEN"]
fn a_pth_of_other_sizes_is_refused_naming_the_key_and_both_shapes() {
    let config = config::MonodepthConfig {
        encoder: Some(config::Encoder::MpvitTiny),
        decoder: config::Decoder::Hr,
        ..config::MonodepthConfig::default()
    };
    let mut net = model::nets::Monodepth::<Cpu>::init(&config, &Default::default()).depth;
    let err = load_pretrained(&mut net, "mpvit_golden.pth").unwrap_err();
    let AuthorsWeightsError::Shape {
        key,
        found,
        expected,
    } = &err
    else {
        panic!("{err}");
    };
    assert_ne!(found, expected);
    let message = err.to_string();
    for part in [key.clone(), format!("{found:?}"), format!("{expected:?}")] {
        assert!(message.contains(&part), "{message}");
    }
    println!("{message}");
}
