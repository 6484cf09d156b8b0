//! Which engine runs the convolutions, in which math mode, and where algorithm choices are
//! kept: set once per process, before the first convolution.

use std::path::PathBuf;
use std::sync::OnceLock;

pub use config::ConvEngine;

use crate::ffi;

/// How convolutions run in this process.
#[derive(Clone, Debug, PartialEq)]
pub struct Settings {
    /// The engine.
    pub engine: ConvEngine,
    /// Let cuDNN use TF32 tensor cores for f32 (PyTorch's default for convolutions); off is
    /// strict f32.
    pub tf32: bool,
    /// The kernel-cache folder: algorithm choices go to its `cudnn/` folder.
    pub cache_dir: Option<PathBuf>,
}

impl Default for Settings {
    fn default() -> Self {
        Settings {
            engine: ConvEngine::Auto,
            tf32: true,
            cache_dir: None,
        }
    }
}

/// Why the settings cannot be applied.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum SettingsError {
    /// `ConvEngine::Cudnn` without a loadable library.
    #[error(
        "--conv cudnn: libcudnn could not be loaded (looked for {names} on the loader's path, \
         LD_LIBRARY_PATH={ld_library_path}); put cuDNN 9's lib folder on LD_LIBRARY_PATH \
         (PyTorch's pip package has it under site-packages/nvidia/cudnn/lib), or use --conv auto"
    )]
    NoLibrary {
        /// The file names tried.
        names: String,
        /// The loader's extra search path, as set.
        ld_library_path: String,
    },
    /// The process already runs convolutions under other settings.
    #[error("convolution settings were already set to {0:?} in this process")]
    AlreadySet(Box<Settings>),
}

/// The settings in force, and the library when cuDNN runs.
#[derive(Debug)]
pub(crate) struct Active {
    pub settings: Settings,
    /// cuDNN's version when it runs the convolutions.
    pub cudnn: Option<usize>,
}

static ACTIVE: OnceLock<Active> = OnceLock::new();

/// Applies `settings` for the rest of the process (again with the same settings is a no-op).
pub fn configure(settings: Settings) -> Result<(), SettingsError> {
    let cudnn = match settings.engine {
        ConvEngine::Cubecl => None,
        ConvEngine::Auto => ffi::library_version(),
        ConvEngine::Cudnn => {
            Some(
                ffi::library_version().ok_or_else(|| SettingsError::NoLibrary {
                    names: ffi::library_names().join(", "),
                    ld_library_path: std::env::var("LD_LIBRARY_PATH").unwrap_or_default(),
                })?,
            )
        }
    };
    let active = ACTIVE.get_or_init(|| Active {
        settings: settings.clone(),
        cudnn,
    });
    match active.settings == settings {
        true => Ok(()),
        false => Err(SettingsError::AlreadySet(Box::new(active.settings.clone()))),
    }
}

/// The settings in force: the defaults (cuDNN when it loads) when never configured.
pub(crate) fn active() -> &'static Active {
    ACTIVE.get_or_init(|| Active {
        settings: Settings::default(),
        cudnn: ffi::library_version(),
    })
}

/// One line for a run's start: what runs the convolutions, and why.
pub fn describe() -> String {
    let active = active();
    let tf32 = match active.settings.tf32 {
        true => "TF32 allowed",
        false => "strict f32",
    };
    match (active.cudnn, active.settings.engine) {
        (Some(version), _) => {
            let file = ffi::library_file().unwrap_or_else(|| "libcudnn".into());
            let (major, minor, patch) = (version / 10000, version % 10000 / 100, version % 100);
            format!("convolutions: cuDNN {major}.{minor}.{patch} ({file}), {tf32}")
        }
        (None, ConvEngine::Cubecl) => "convolutions: CubeCL's kernels (--conv cubecl)".into(),
        (None, _) => format!(
            "convolutions: CubeCL's kernels, cuDNN not found (looked for {} on the loader's \
             path; LD_LIBRARY_PATH={})",
            ffi::library_names().join(", "),
            std::env::var("LD_LIBRARY_PATH").unwrap_or_default()
        ),
    }
}
