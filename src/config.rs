//! Typed YAML configuration files. The structs live next to the code they configure (model,
//! training, inference); this module only reads and writes them, so the YAML library stays an
//! implementation detail. Every field is documented in `docs/config.md`.
//!
//! Config structs use `#[serde(deny_unknown_fields)]`: a typo is an [`Error::Config`] naming the
//! file, the field path and the line, e.g.
//! `config run.yaml: train: unknown field `lerning_rate`, expected ... at line 3 column 3`.
use std::io::Write;
use std::path::Path;

use serde::de::DeserializeOwned;
use serde::Serialize;

use crate::io::{atomic_write, read_text};
use crate::{Error, Result};

/// Reads a YAML config (as [`load`]) and checks it with `validate`; a failed check is an error
/// naming the file.
pub fn load_checked<T: DeserializeOwned>(
    path: &Path,
    validate: impl FnOnce(&T) -> Result<()>,
) -> Result<T> {
    let cfg: T = load(path)?;
    validate(&cfg).map_err(|e| Error::Config {
        path: path.to_path_buf(),
        msg: e.to_string(),
    })?;
    Ok(cfg)
}

/// Reads the YAML file `path` into `T`.
pub fn load<T: DeserializeOwned>(path: &Path) -> Result<T> {
    from_str(&read_text(path)?, path)
}

/// Parses YAML `text`; `origin` names it in errors. An empty document (nothing, or only
/// comments) is read as `{}`, so a struct with defaults gets its defaults.
pub fn from_str<T: DeserializeOwned>(text: &str, origin: &Path) -> Result<T> {
    let config_error = |e: serde_yaml_ng::Error| {
        // serde_yaml_ng's message carries the field path and ends in "at line N column M";
        // an error without a location (rare: end of stream) gets the bare message.
        Error::Config {
            path: origin.to_path_buf(),
            msg: e.to_string(),
        }
    };
    match serde_yaml_ng::from_str::<T>(text) {
        Ok(v) => Ok(v),
        Err(e) => match serde_yaml_ng::from_str::<serde_yaml_ng::Value>(text) {
            Ok(serde_yaml_ng::Value::Null) => serde_yaml_ng::from_str("{}").map_err(config_error),
            _ => Err(config_error(e)),
        },
    }
}

/// Writes `value` as YAML to `path`, atomically.
pub fn save<T: Serialize>(path: &Path, value: &T) -> Result<()> {
    let text = to_string(value, path)?;
    atomic_write(path, |w| w.write_all(text.as_bytes()))
}

/// `value` as YAML text; `origin` names the destination in errors.
pub fn to_string<T: Serialize>(value: &T, origin: &Path) -> Result<String> {
    serde_yaml_ng::to_string(value).map_err(|e| Error::Config {
        path: origin.to_path_buf(),
        msg: format!("cannot be written as YAML: {e}"),
    })
}

/// The value of a unit enum named as in config files (`"bf16"` -> `Precision::Bf16`), for the
/// `FromStr` of such enums; `None` when no variant has that name.
pub fn from_name<T: DeserializeOwned>(name: &str) -> Option<T> {
    serde_json::from_value(serde_json::Value::String(name.to_string())).ok()
}
