//! `--config FILE` and `--print-config`: a run's configuration as a file.
//!
//! The file holds a `TrainConfig`, all of it or only what differs from Monodepth2's defaults,
//! as TOML (`run.toml`, what `--print-config` writes) or as JSON (a checkpoint's
//! `config.json`, to repeat its run). A key this version does not know, or a value of the
//! wrong type, is an error naming the key and its line: a typo must not train with a default.

use std::path::{Path, PathBuf};

use config::TrainConfig;

use crate::cli::RangeError;

/// Why a configuration file cannot be used.
#[derive(Debug, thiserror::Error)]
pub enum ConfigFileError {
    #[error("{}", path.display())]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{}: {message}", path.display())]
    Syntax { path: PathBuf, message: String },
    #[error("{}{}: unknown key `{key}` (`--print-config` lists every key)", path.display(), at_line(*line))]
    UnknownKey {
        path: PathBuf,
        key: String,
        line: Option<usize>,
    },
    #[error("{}{}: `{key}`: {message}", path.display(), at_line(*line))]
    Invalid {
        path: PathBuf,
        key: String,
        line: Option<usize>,
        message: String,
    },
}

fn at_line(line: Option<usize>) -> String {
    line.map_or(String::new(), |l| format!(":{l}"))
}

/// Reads the configuration in `path` (JSON if it ends in `.json`, else TOML); every field it
/// lacks takes its default. A value `check` finds out of range is named at its line.
pub fn read(
    path: &Path,
    check: impl FnOnce(&TrainConfig) -> Result<(), RangeError>,
) -> Result<TrainConfig, ConfigFileError> {
    let text = std::fs::read_to_string(path).map_err(|source| ConfigFileError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    let json = path.extension().is_some_and(|e| e == "json");
    let syntax = |message: String| ConfigFileError::Syntax {
        path: path.to_path_buf(),
        message,
    };
    let given: serde_json::Value = if json {
        serde_json::from_str(&text).map_err(|e| syntax(e.to_string()))?
    } else {
        let table: toml::Table = toml::from_str(&text).map_err(|e| syntax(e.to_string()))?;
        serde_json::to_value(table).map_err(|e| syntax(e.to_string()))?
    };
    let invalid = |key: String, message: String| ConfigFileError::Invalid {
        line: line_of(&text, &key, json),
        path: path.to_path_buf(),
        key,
        message,
    };
    let completed =
        TrainConfig::completed(given).map_err(|e| invalid(String::new(), e.to_string()))?;
    let mut unknown: Vec<String> = Vec::new();
    let mut note_unknown = |key: serde_ignored::Path<'_>| unknown.push(key.to_string());
    let fields = serde_ignored::Deserializer::new(completed, &mut note_unknown);
    let config: TrainConfig = serde_path_to_error::deserialize(fields)
        .map_err(|e| invalid(e.path().to_string(), e.inner().to_string()))?;
    if let Some(key) = unknown.into_iter().next() {
        return Err(ConfigFileError::UnknownKey {
            line: line_of(&text, &key, json),
            path: path.to_path_buf(),
            key,
        });
    }
    check(&config).map_err(|e| invalid(e.key.to_string(), e.message))?;
    Ok(config)
}

/// The configuration as the TOML `read` takes back.
pub fn to_toml(config: &TrainConfig) -> String {
    toml::to_string_pretty(config).expect("a TrainConfig is a TOML table")
}

/// The line, 1-based, where the dotted `key` is written in the file.
fn line_of(text: &str, key: &str, json: bool) -> Option<usize> {
    let offset = if json {
        // JSON keys are quoted: the last part's first quoted occurrence after its parents'.
        let mut from = 0;
        for part in key.split('.') {
            from += text[from..].find(&format!("\"{part}\""))?;
        }
        from
    } else {
        toml_key_offset(text, key)?
    };
    Some(text[..offset].matches('\n').count() + 1)
}

/// Where TOML writes the dotted `key`, from the parser's spans.
fn toml_key_offset(text: &str, key: &str) -> Option<usize> {
    let root = toml::de::DeTable::parse(text).ok()?;
    let mut table = root.get_ref();
    let mut parts = key.split('.').peekable();
    while let Some(part) = parts.next() {
        let (name, value) = table.iter().find(|(name, _)| name.get_ref() == part)?;
        if parts.peek().is_none() {
            return Some(name.span().start);
        }
        match value.get_ref() {
            toml::de::DeValue::Table(inner) => table = inner,
            _ => return Some(name.span().start),
        }
    }
    None
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The file at `path` as `read` reads it, no value out of range.
    fn read(path: &Path) -> Result<TrainConfig, ConfigFileError> {
        super::read(path, |_| Ok(()))
    }

    fn write(dir: &Path, name: &str, text: &str) -> PathBuf {
        let path = dir.join(name);
        std::fs::write(&path, text).unwrap();
        path
    }

    #[test]
    fn a_partial_file_overrides_the_defaults() {
        let dir = tempfile::tempdir().unwrap();
        let text =
            "data = \"/kitti\"\nsplit = \"train.txt\"\nbatch_size = 6\n\n[method]\ngamma = 0.2\n";
        let config = read(&write(dir.path(), "run.toml", text)).unwrap();
        assert_eq!(config.data, PathBuf::from("/kitti"));
        assert_eq!((config.batch_size, config.method.gamma), (6, 0.2));
        assert_eq!(config.height, 192, "the rest keeps its default");
    }

    #[test]
    fn printed_and_recorded_configurations_read_back_equal() {
        let dir = tempfile::tempdir().unwrap();
        let mut config = TrainConfig::paper("/kitti".into(), "s.txt".into());
        config.optimizer.schedule = config::LrSchedule::Step {
            epoch: 15,
            factor: 0.1,
        };
        config.steps_per_epoch = Some(7);
        let toml = write(dir.path(), "run.toml", &to_toml(&config));
        assert_eq!(read(&toml).unwrap(), config);
        let json = serde_json::to_string_pretty(&config).unwrap();
        assert_eq!(
            read(&write(dir.path(), "config.json", &json)).unwrap(),
            config
        );
    }

    #[test]
    fn a_missing_file_says_why_once() {
        let error = anyhow::Error::new(read(Path::new("/no/such/run.toml")).unwrap_err());
        let said = format!("{error:#}");
        assert_eq!(said.matches("os error 2").count(), 1, "{said}");
        assert!(said.starts_with("/no/such/run.toml: "), "{said}");
    }

    #[test]
    fn unknown_keys_and_wrong_types_name_the_key_and_line() {
        let dir = tempfile::tempdir().unwrap();
        let text = "data = \"d\"\nsplit = \"s\"\n\n[method]\ngamma = 0.1\nalpah = 3.0\n";
        let err = read(&write(dir.path(), "run.toml", text))
            .unwrap_err()
            .to_string();
        assert!(
            err.ends_with(
                "run.toml:6: unknown key `method.alpah` (`--print-config` lists every key)"
            ),
            "{err}"
        );
        let text = "data = \"d\"\nsplit = \"s\"\nbatch_size = \"six\"\n";
        let err = read(&write(dir.path(), "run.toml", text))
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("run.toml:3: `batch_size`: invalid type: string \"six\""),
            "{err}"
        );
        let json = "{\n  \"data\": \"d\",\n  \"split\": \"s\",\n  \"epocs\": 3\n}";
        let err = read(&write(dir.path(), "c.json", json))
            .unwrap_err()
            .to_string();
        assert!(
            err.ends_with("c.json:4: unknown key `epocs` (`--print-config` lists every key)"),
            "{err}"
        );
        let err = read(&write(dir.path(), "bad.toml", "data = ["))
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("bad.toml: TOML parse error at line 1"),
            "{err}"
        );
    }
}
