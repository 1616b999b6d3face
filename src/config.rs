//! Typed YAML configuration files. The structs live next to the code they configure (model,
//! training, inference); this module only reads and writes them, so the YAML library stays an
//! implementation detail. Every field is documented in `docs/config.md`.
//!
//! Config structs use `#[serde(deny_unknown_fields)]`: a typo is an [`Error::Config`] naming the
//! file, the field path and the line, e.g.
//! `config run.yaml: train: unknown field `lerning_rate`, expected ... at line 3 column 3`.
use std::io::Write;
use std::path::Path;

use serde::de::{DeserializeOwned, DeserializeSeed, IgnoredAny, MapAccess, Visitor};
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

/// Reads the section `name` of the YAML file `path` into `T`, leaving the other sections (of
/// other tools) unread, so errors in this one keep their line numbers in the file. A file
/// without that section is an error naming the keys it has.
pub fn load_section<T: DeserializeOwned>(path: &Path, name: &'static str) -> Result<T> {
    let text = read_text(path)?;
    let config_error = |msg: String| Error::Config {
        path: path.to_path_buf(),
        msg,
    };
    let empty = matches!(
        serde_yaml_ng::from_str::<serde_yaml_ng::Value>(&text),
        Ok(serde_yaml_ng::Value::Null)
    );
    let (section, others) = if empty {
        (None, Vec::new())
    } else {
        Section::<T> {
            name,
            _t: std::marker::PhantomData,
        }
        .deserialize(serde_yaml_ng::Deserializer::from_str(&text))
        .map_err(|e| config_error(e.to_string()))?
    };
    section.ok_or_else(|| {
        config_error(if others.is_empty() {
            format!("no `{name}:` section (the file is empty)")
        } else {
            format!(
                "no `{name}:` section (the file has {})",
                others
                    .iter()
                    .map(|k| format!("`{k}:`"))
                    .collect::<Vec<_>>()
                    .join(", ")
            )
        })
    })
}

/// Reads one section of a mapping and skips the others, noting their keys.
struct Section<T> {
    name: &'static str,
    _t: std::marker::PhantomData<T>,
}

impl<'de, T: DeserializeOwned> DeserializeSeed<'de> for Section<T> {
    type Value = (Option<T>, Vec<String>);

    fn deserialize<D: serde::Deserializer<'de>>(
        self,
        d: D,
    ) -> std::result::Result<Self::Value, D::Error> {
        d.deserialize_map(self)
    }
}

impl<'de, T: DeserializeOwned> Visitor<'de> for Section<T> {
    type Value = (Option<T>, Vec<String>);

    fn expecting(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
        write!(f, "a mapping of sections, one of them `{}`", self.name)
    }

    fn visit_map<A: MapAccess<'de>>(
        self,
        mut map: A,
    ) -> std::result::Result<Self::Value, A::Error> {
        let (mut section, mut others) = (None, Vec::new());
        while let Some(key) = map.next_key::<String>()? {
            if key == self.name {
                // An empty section (`fusion:` alone) means its defaults.
                let value: Option<T> = map.next_value()?;
                section = Some(match value {
                    Some(v) => v,
                    None => serde_yaml_ng::from_str("{}").map_err(serde::de::Error::custom)?,
                });
            } else {
                map.next_value::<IgnoredAny>()?;
                others.push(key);
            }
        }
        Ok((section, others))
    }
}

/// `p` joined to `base` (a config file's folder) when it is relative and not empty.
pub fn relative_to(base: &Path, p: &mut std::path::PathBuf) {
    if p.is_relative() && !p.as_os_str().is_empty() {
        *p = base.join(&*p);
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
