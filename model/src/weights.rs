//! Weights on disk: safetensors in the project's own names, and Monodepth2 / torchvision state
//! dicts (converted to safetensors) mapped onto the same modules by name.
//!
//! Modules are matched by parameter *path* (`depth.encoder.layer1.0.conv1.weight`), never by
//! burn's per-process parameter ids, so every replica and every file agrees.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use burn::module::{Module, ParamId};
use burn::tensor::backend::Backend;
use burn::tensor::{DType, TensorData};
use burn_store::{ModuleSnapshot, TensorSnapshot};
use safetensors::{Dtype, SafeTensors};

/// Named host tensors, sorted by name.
pub type NamedTensors = BTreeMap<String, TensorData>;

/// Why weights could not be read, written or applied.
#[derive(Debug, thiserror::Error)]
pub enum WeightsError {
    /// A weights file cannot be read or written.
    #[error("cannot read {path}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The I/O error.
        source: std::io::Error,
    },
    /// A file or blob is not valid safetensors.
    #[error("{path} is not a valid safetensors file: {source}")]
    Format {
        /// The file (`<in-memory safetensors>` for a blob).
        path: PathBuf,
        /// The parser's error.
        source: safetensors::SafeTensorError,
    },
    /// A tensor has a dtype that does not convert to f32.
    #[error("{path}: tensor `{name}` has dtype {dtype:?}; expected F32, F64, F16 or BF16")]
    Dtype {
        /// The file (`<in-memory safetensors>` for a blob).
        path: PathBuf,
        /// The tensor's name.
        name: String,
        /// Its dtype.
        dtype: Dtype,
    },
    /// Names or shapes do not match the network, or a saved state lacks an entry; holds what is
    /// wrong.
    #[error("weights do not fit the network: {0}")]
    Mismatch(String),
    /// Serialising to safetensors failed.
    #[error("cannot serialise weights: {0}")]
    Serialise(safetensors::SafeTensorError),
    /// A PyTorch checkpoint could not be read (through [`read_weights`]).
    #[error(transparent)]
    Pth(#[from] crate::pth::PthError),
}

/// Read every tensor of a weights file as f32: PyTorch checkpoints (`.pth`, `.pt`, any case)
/// through [`crate::pth::read_pth`], anything else as safetensors.
///
/// The extension decides because both readers would otherwise have to guess from the bytes, and
/// the extension is what PyTorch and safetensors users already name their files by.
pub fn read_weights(path: &Path) -> Result<NamedTensors, WeightsError> {
    let is_pth = path
        .extension()
        .and_then(|e| e.to_str())
        .is_some_and(|e| e.eq_ignore_ascii_case("pth") || e.eq_ignore_ascii_case("pt"));
    if is_pth {
        Ok(crate::pth::read_pth(path)?)
    } else {
        read_safetensors(path)
    }
}

/// Read every tensor of a safetensors file as f32.
pub fn read_safetensors(path: &Path) -> Result<NamedTensors, WeightsError> {
    let bytes = std::fs::read(path).map_err(|source| WeightsError::Io {
        path: path.into(),
        source,
    })?;
    decode_safetensors(&bytes).map_err(|e| match e {
        DecodeError::Format(source) => WeightsError::Format {
            path: path.into(),
            source,
        },
        DecodeError::Dtype(name, dtype) => WeightsError::Dtype {
            path: path.into(),
            name,
            dtype,
        },
    })
}

enum DecodeError {
    Format(safetensors::SafeTensorError),
    Dtype(String, Dtype),
}

/// Decode a safetensors blob received from elsewhere (a peer, a checkpoint).
pub fn decode_named(bytes: &[u8]) -> Result<NamedTensors, WeightsError> {
    Ok(decode_with_metadata(bytes)?.0)
}

/// Decode a safetensors blob and its string metadata.
pub fn decode_with_metadata(
    bytes: &[u8],
) -> Result<(NamedTensors, std::collections::HashMap<String, String>), WeightsError> {
    let path = PathBuf::from("<in-memory safetensors>");
    let tensors = decode_safetensors(bytes).map_err(|e| match e {
        DecodeError::Format(source) => WeightsError::Format {
            path: path.clone(),
            source,
        },
        DecodeError::Dtype(name, dtype) => WeightsError::Dtype {
            path: path.clone(),
            name,
            dtype,
        },
    })?;
    let (_, header) = SafeTensors::read_metadata(bytes)
        .map_err(|source| WeightsError::Format { path, source })?;
    Ok((tensors, header.metadata().clone().unwrap_or_default()))
}

fn decode_safetensors(bytes: &[u8]) -> Result<NamedTensors, DecodeError> {
    let file = SafeTensors::deserialize(bytes).map_err(DecodeError::Format)?;
    let mut out = NamedTensors::new();
    for (name, view) in file.tensors() {
        let data = view.data();
        let values: Vec<f32> = match view.dtype() {
            Dtype::F32 => data
                .chunks_exact(4)
                .map(|c| f32::from_le_bytes(c.try_into().unwrap()))
                .collect(),
            Dtype::F64 => data
                .chunks_exact(8)
                .map(|c| f64::from_le_bytes(c.try_into().unwrap()) as f32)
                .collect(),
            Dtype::BF16 => data
                .chunks_exact(2)
                .map(|c| half::bf16::from_le_bytes([c[0], c[1]]).to_f32())
                .collect(),
            Dtype::F16 => data
                .chunks_exact(2)
                .map(|c| half::f16::from_le_bytes([c[0], c[1]]).to_f32())
                .collect(),
            other => return Err(DecodeError::Dtype(name, other)),
        };
        out.insert(name, TensorData::new(values, view.shape().to_vec()));
    }
    Ok(out)
}

/// Serialise named f32 tensors (plus string metadata) as safetensors bytes.
pub fn encode_safetensors(
    tensors: &NamedTensors,
    metadata: Option<std::collections::HashMap<String, String>>,
) -> Result<Vec<u8>, WeightsError> {
    let views: Vec<(String, safetensors::tensor::TensorView<'_>)> = tensors
        .iter()
        .map(|(name, data)| {
            let view = safetensors::tensor::TensorView::new(
                Dtype::F32,
                data.shape.to_vec(),
                data.as_bytes(),
            )
            .expect("TensorData shape and bytes agree");
            (name.clone(), view)
        })
        .collect();
    safetensors::serialize(views, metadata).map_err(WeightsError::Serialise)
}

/// Every parameter and BatchNorm statistic of a module, by path, as f32 host data.
pub fn named_tensors<B: Backend, M: Module<B> + ModuleSnapshot<B>>(module: &M) -> NamedTensors {
    module
        .collect(None, None, false)
        .into_iter()
        .map(|snapshot| {
            let data = snapshot
                .to_data()
                .expect("a module's own tensors materialise");
            (snapshot.full_path(), data.convert_dtype(DType::F32))
        })
        .collect()
}

/// Load named tensors into a module; every tensor of the module must be given, and every
/// given tensor must be used, with the right shape.
pub fn apply_named<B: Backend, M: Module<B> + ModuleSnapshot<B>>(
    module: &mut M,
    tensors: NamedTensors,
) -> Result<(), WeightsError> {
    let snapshots = tensors
        .into_iter()
        .map(|(name, data)| {
            let path = name.split('.').map(str::to_string).collect();
            TensorSnapshot::from_data(data, path, Vec::new(), ParamId::new())
        })
        .collect();
    let result = module.apply(snapshots, None, None, false);
    let mut problems = Vec::new();
    if !result.errors.is_empty() {
        problems.push(format!(
            "{} with the wrong shape or type: {:?}",
            result.errors.len(),
            result.errors
        ));
    }
    if !result.missing.is_empty() {
        let names: Vec<_> = result.missing.iter().map(|(p, _)| p.as_str()).collect();
        problems.push(format!("missing {}: {}", names.len(), abbreviate(&names)));
    }
    if !result.unused.is_empty() {
        let names: Vec<_> = result.unused.iter().map(String::as_str).collect();
        problems.push(format!(
            "not in the network {}: {}",
            names.len(),
            abbreviate(&names)
        ));
    }
    if problems.is_empty() {
        Ok(())
    } else {
        Err(WeightsError::Mismatch(problems.join("; ")))
    }
}

/// The first few names, and how many more there are.
pub(crate) fn abbreviate(names: &[&str]) -> String {
    const SHOWN: usize = 6;
    let mut s = names
        .iter()
        .take(SHOWN)
        .copied()
        .collect::<Vec<_>>()
        .join(", ");
    if names.len() > SHOWN {
        s.push_str(&format!(", ... ({} more)", names.len() - SHOWN));
    }
    s
}

/// Map one key of a Monodepth2 checkpoint (its four `.pth` files merged with the prefixes
/// `encoder.`, `depth.`, `pose_encoder.` and `pose.`) to this project's path; `None` for keys
/// that have no counterpart (torchvision's classifier, BatchNorm's `num_batches_tracked`).
pub fn monodepth2_key(key: &str) -> Option<String> {
    if key.ends_with("num_batches_tracked") || key.contains(".fc.") {
        return None;
    }
    let resnet = |rest: &str| {
        rest.replace("downsample.0.", "downsample.conv.")
            .replace("downsample.1.", "downsample.bn.")
    };
    if let Some(rest) = key.strip_prefix("encoder.encoder.") {
        return Some(format!("depth.encoder.{}", resnet(rest)));
    }
    if let Some(rest) = key.strip_prefix("pose_encoder.encoder.") {
        return Some(format!("pose.encoder.{}", resnet(rest)));
    }
    if let Some(rest) = key.strip_prefix("depth.decoder.") {
        let (index, tail) = rest.split_once('.')?;
        let index: usize = index.parse().ok()?;
        // Ten upconvs (scales 4..0, two each), then the four dispconvs.
        return Some(if index < 10 {
            format!("depth.decoder.upconvs.{index}.{tail}")
        } else {
            format!("depth.decoder.dispconvs.{}.{tail}", index - 10)
        });
    }
    if let Some(rest) = key.strip_prefix("pose.net.") {
        let (index, tail) = rest.split_once('.')?;
        let name = ["squeeze", "pose0", "pose1", "pose2"].get(index.parse::<usize>().ok()?)?;
        return Some(format!("pose.decoder.{name}.{tail}"));
    }
    None
}

/// Monodepth2's pose encoder from a single-image encoder: the same weights with the first
/// convolution repeated over the stacked frames and divided by their number.
pub fn pose_encoder_from_depth_encoder(tensors: &mut NamedTensors, num_input_images: usize) {
    let derived: Vec<(String, TensorData)> = tensors
        .iter()
        .filter_map(|(name, data)| {
            let rest = name.strip_prefix("depth.encoder.")?;
            let data = if rest == "conv1.weight" {
                repeat_input_channels(data, num_input_images)
            } else {
                data.clone()
            };
            Some((format!("pose.encoder.{rest}"), data))
        })
        .collect();
    tensors.extend(derived);
}

/// A first convolution's weight `[out, in, kh, kw]` over `times` stacked images: each filter
/// repeated over them and divided by their number, so equal images give the same response.
pub(crate) fn repeat_input_channels(weight: &TensorData, times: usize) -> TensorData {
    let shape = weight.shape.to_vec();
    let [out_c, in_c, kh, kw] = [shape[0], shape[1], shape[2], shape[3]];
    let values = weight.as_slice::<f32>().expect("weights are f32");
    let per_out = in_c * kh * kw;
    let mut repeated = Vec::with_capacity(values.len() * times);
    for o in 0..out_c {
        let filter = &values[o * per_out..(o + 1) * per_out];
        for _ in 0..times {
            repeated.extend(filter.iter().map(|v| v / times as f32));
        }
    }
    TensorData::new(repeated, [out_c, in_c * times, kh, kw])
}

/// Save a module's tensors, by path, as safetensors.
pub fn save_module<B: Backend, M: Module<B> + ModuleSnapshot<B>>(
    module: &M,
    path: &Path,
) -> Result<(), WeightsError> {
    let bytes = encode_safetensors(&named_tensors(module), None)?;
    std::fs::write(path, bytes).map_err(|source| WeightsError::Io {
        path: path.into(),
        source,
    })
}

/// Load a module saved by [`save_module`].
pub fn load_module<B: Backend, M: Module<B> + ModuleSnapshot<B>>(
    module: &mut M,
    path: &Path,
) -> Result<(), WeightsError> {
    apply_named(module, read_safetensors(path)?)
}
