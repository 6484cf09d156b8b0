//! Weights under the state-dict keys of the reference PyTorch code (the SRD authors' HR
//! decoder, MPViT and Swin; torchvision's ResNet): how the networks read and write them. Each
//! network gives only its mapping from a tensor's path here to the reference key; checking,
//! transposing and applying are done once, here.

use burn::module::Module;
use burn::tensor::TensorData;
use burn::tensor::backend::Backend;
use burn_store::ModuleSnapshot;

use crate::weights::{NamedTensors, WeightsError, apply_named, named_tensors};

/// Why the authors' weights could not be loaded into one of their networks.
#[derive(Debug, thiserror::Error)]
pub enum AuthorsWeightsError {
    /// A tensor the network needs is not in the state dict.
    #[error("the state dict has no `{key}`")]
    Missing {
        /// The authors' key, with the prefix.
        key: String,
    },
    /// A tensor has the wrong shape (both in the authors' layout).
    #[error("`{key}` has shape {found:?}; the network expects {expected:?}")]
    Shape {
        /// The authors' key, with the prefix.
        key: String,
        /// Its shape in the state dict.
        found: Vec<usize>,
        /// The shape the network needs.
        expected: Vec<usize>,
    },
    /// Applying the mapped tensors failed.
    #[error(transparent)]
    Apply(#[from] WeightsError),
}

/// PyTorch stores a Linear's weight `[out, in]`, burn `[in, out]`; everything else is alike.
#[derive(Clone, Copy, Debug, PartialEq)]
pub(crate) enum Layout {
    /// As stored.
    Same,
    /// A Linear weight: transposed.
    Transposed,
}

/// A 2-D tensor transposed on the host.
pub(crate) fn transposed(data: &TensorData) -> TensorData {
    let [rows, cols] = [data.shape[0], data.shape[1]];
    let values = data
        .clone()
        .convert::<f32>()
        .to_vec::<f32>()
        .expect("f32 data");
    let t = (0..cols)
        .flat_map(|c| (0..rows).map(move |r| (r, c)))
        .map(|(r, c)| values[r * cols + c])
        .collect();
    TensorData::new(t, [cols, rows])
}

/// Loads the tensors of `module` from `tensors`, where `key_of(path, rank)` names the
/// authors' key (behind `prefix`) and layout of the tensor at `path`. Every tensor the module
/// has must be there with its shape; keys it does not use are ignored.
pub(crate) fn load<B: Backend, M: Module<B> + ModuleSnapshot<B>>(
    module: &mut M,
    tensors: &NamedTensors,
    prefix: &str,
    key_of: impl Fn(&str, usize) -> (String, Layout),
) -> Result<(), AuthorsWeightsError> {
    load_reporting(module, tensors, prefix, key_of, |_| false).map(drop)
}

/// What `load_reporting` left aside: nothing is dropped without being named.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct KeyReport {
    /// Tensors loaded.
    pub loaded: usize,
    /// Keys of the state dict (behind the prefix, without it) that no tensor took: classifier
    /// heads, buffers recomputed here, aliases of shared modules, `num_batches_tracked`.
    pub unused: Vec<String>,
    /// Keys (without the prefix) the state dict lacks whose tensors kept their values, as
    /// `may_lack` allowed.
    pub kept: Vec<String>,
}

/// [`load`], except that a tensor whose key (without the prefix) `may_lack` accepts keeps its
/// value when the state dict lacks it, and what was used and left is reported. Nothing is
/// applied unless every other tensor is there with its shape.
pub(crate) fn load_reporting<B: Backend, M: Module<B> + ModuleSnapshot<B>>(
    module: &mut M,
    tensors: &NamedTensors,
    prefix: &str,
    key_of: impl Fn(&str, usize) -> (String, Layout),
    may_lack: impl Fn(&str) -> bool,
) -> Result<KeyReport, AuthorsWeightsError> {
    let mut mapped = NamedTensors::new();
    let mut used = std::collections::BTreeSet::new();
    let mut kept = Vec::new();
    for (path, ours) in named_tensors(module) {
        let (key, layout) = key_of(&path, ours.shape.len());
        let full_key = format!("{prefix}{key}");
        let Some(data) = tensors.get(&full_key) else {
            if may_lack(&key) {
                kept.push(key);
                mapped.insert(path, ours);
                continue;
            }
            return Err(AuthorsWeightsError::Missing { key: full_key });
        };
        let mut expected = ours.shape.to_vec();
        if layout == Layout::Transposed {
            expected.reverse();
        }
        if data.shape.to_vec() != expected {
            let found = data.shape.to_vec();
            return Err(AuthorsWeightsError::Shape {
                key: full_key,
                found,
                expected,
            });
        }
        let data = match layout {
            Layout::Same => data.clone(),
            Layout::Transposed => transposed(data),
        };
        mapped.insert(path, data);
        used.insert(full_key);
    }
    let unused = tensors
        .keys()
        .filter(|k| !used.contains(*k))
        .filter_map(|k| k.strip_prefix(prefix).map(str::to_string))
        .collect();
    let loaded = used.len();
    apply_named(module, mapped)?;
    kept.sort();
    Ok(KeyReport {
        loaded,
        unused,
        kept,
    })
}

/// The tensors of `module` under the authors' keys (`key_of` as for [`load`]).
pub(crate) fn export<B: Backend, M: Module<B> + ModuleSnapshot<B>>(
    module: &M,
    key_of: impl Fn(&str, usize) -> (String, Layout),
) -> NamedTensors {
    named_tensors(module)
        .into_iter()
        .map(|(path, data)| match key_of(&path, data.shape.len()) {
            (key, Layout::Same) => (key, data),
            (key, Layout::Transposed) => (key, transposed(&data)),
        })
        .collect()
}
