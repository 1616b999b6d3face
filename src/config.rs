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

/// One command-line override of a config field, `KEY=VALUE` (`--set data.num_src=5`): `KEY` is
/// the field's dotted path in the file (`train.steps`, `val.crop.width`, `model.fusion`),
/// `VALUE` is YAML (`5`, `[0.5, 1, 2]`, `null`, `{kind: keep}`). A key starting with
/// `data+val.` sets the field in both the training set (`data:`) and the validation set
/// (`val:`, when the config has one).
#[derive(Debug, Clone, PartialEq)]
pub struct Override {
    /// The dotted path, without the `data+val.` prefix.
    pub path: Vec<String>,
    /// Also in `val` (`data+val.`).
    pub data_and_val: bool,
    /// The value.
    pub value: serde_yaml_ng::Value,
    /// As written, for messages.
    pub text: String,
}

/// The prefix of [`Override`] keys that set a field of the training and the validation set.
pub const DATA_AND_VAL: &str = "data+val";

impl std::str::FromStr for Override {
    type Err = Error;

    fn from_str(s: &str) -> Result<Self> {
        let bad = |m: &str| Error::Msg(format!("--set {s:?}: {m}"));
        let (key, value) = s
            .split_once('=')
            .ok_or_else(|| bad("expected KEY=VALUE, e.g. data.num_src=5"))?;
        let mut path: Vec<String> = key.trim().split('.').map(str::to_string).collect();
        if path.iter().any(|p| p.is_empty()) {
            return Err(bad("the key is a dotted field path, e.g. train.steps"));
        }
        let data_and_val = path[0] == DATA_AND_VAL;
        if data_and_val {
            path[0] = "data".into();
            if path.len() < 2 {
                return Err(bad("data+val needs a field, e.g. data+val.num_src=5"));
            }
        }
        let value = serde_yaml_ng::from_str(value)
            .map_err(|e| bad(&format!("the value is not YAML: {e}")))?;
        Ok(Override {
            path,
            data_and_val,
            value,
            text: s.to_string(),
        })
    }
}

/// `cfg` with `overrides` applied in order. Each is checked as it is applied: an unknown field
/// (the error lists the known ones), a value of the wrong type, or a path through a field that
/// is not set is an error naming the override.
pub fn apply_overrides<T: Serialize + DeserializeOwned>(
    cfg: T,
    overrides: &[Override],
) -> Result<T> {
    if overrides.is_empty() {
        return Ok(cfg);
    }
    use serde_yaml_ng::Value;
    let origin = Path::new("--set");
    let mut tree = serde_yaml_ng::to_value(&cfg).map_err(|e| Error::Config {
        path: origin.to_path_buf(),
        msg: format!("the config cannot be written as YAML: {e}"),
    })?;
    let mut out = cfg;
    for o in overrides {
        let bad = |m: String| Error::Msg(format!("--set {}: {m}", o.text));
        let mut targets = vec![o.path.clone()];
        if o.data_and_val {
            let mut val = o.path.clone();
            val[0] = "val".into();
            // No validation set: the field is the training set's only.
            if !matches!(tree.get("val"), None | Some(Value::Null)) {
                targets.push(val);
            }
        }
        for path in &targets {
            let mut node = &mut tree;
            for (depth, key) in path.iter().enumerate() {
                let here = path[..depth].join(".");
                let map = match node {
                    Value::Mapping(m) => m,
                    Value::Null => {
                        return Err(bad(format!(
                            "`{here}` is not set in the config: set it whole, e.g. --set '{here}={{...}}'"
                        )))
                    }
                    _ => {
                        return Err(bad(format!(
                            "`{here}` is a value, not a section with fields"
                        )))
                    }
                };
                if !map.contains_key(key.as_str()) {
                    let known: Vec<String> = map
                        .keys()
                        .filter_map(|k| k.as_str().map(|k| format!("`{k}`")))
                        .collect();
                    let within = if here.is_empty() {
                        "the config".to_string()
                    } else {
                        format!("`{here}`")
                    };
                    return Err(bad(format!(
                        "unknown field `{key}` in {within}, expected one of {}",
                        known.join(", ")
                    )));
                }
                node = map.get_mut(key.as_str()).expect("checked");
            }
            *node = o.value.clone();
        }
        out = serde_yaml_ng::from_value(tree.clone()).map_err(|e| bad(e.to_string()))?;
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde::Deserialize;

    #[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
    #[serde(deny_unknown_fields, default)]
    struct Set {
        root: String,
        num_src: usize,
        crop: Option<Crop>,
    }

    #[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
    #[serde(deny_unknown_fields, default)]
    struct Crop {
        width: usize,
        height: usize,
    }

    #[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
    #[serde(deny_unknown_fields, default)]
    struct File {
        data: Set,
        val: Option<Set>,
        steps: usize,
    }

    fn set(file: File, o: &[&str]) -> Result<File> {
        let o: Vec<Override> = o.iter().map(|s| s.parse()).collect::<Result<_>>()?;
        apply_overrides(file, &o)
    }

    #[test]
    fn overrides_set_any_field_and_data_plus_val_sets_both_sets() {
        let with_val = File {
            val: Some(Set::default()),
            ..File::default()
        };
        let f = set(
            with_val.clone(),
            &[
                "steps=7",
                "data+val.num_src=5",
                "val.root=v",
                "data.crop={width: 8, height: 4}",
            ],
        )
        .unwrap();
        assert_eq!(f.steps, 7);
        assert_eq!((f.data.num_src, f.val.as_ref().unwrap().num_src), (5, 5));
        assert_eq!(
            (f.data.root.as_str(), f.val.as_ref().unwrap().root.as_str()),
            ("", "v")
        );
        assert_eq!(
            f.data.crop,
            Some(Crop {
                width: 8,
                height: 4
            })
        );
        let f = set(f, &["data.crop.width=16", "data.crop=null"]).unwrap();
        assert_eq!(f.data.crop, None);
        // No validation set: data+val sets the training set only; val.* is an error.
        let f = set(File::default(), &["data+val.num_src=2"]).unwrap();
        assert_eq!((f.data.num_src, f.val), (2, None));
        let e = set(File::default(), &["val.num_src=2"])
            .unwrap_err()
            .to_string();
        assert!(e.contains("`val` is not set"), "{e}");

        let e = set(with_val.clone(), &["data.num_scr=2"])
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("--set data.num_scr=2")
                && e.contains("unknown field `num_scr` in `data`")
                && e.contains("`num_src`"),
            "{e}"
        );
        let e = set(with_val.clone(), &["steps=many"])
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("--set steps=many") && e.contains("invalid type"),
            "{e}"
        );
        let e = set(with_val.clone(), &["steps.x=1"])
            .unwrap_err()
            .to_string();
        assert!(e.contains("`steps` is a value"), "{e}");
        for bad in ["steps", "data..root=1", "data+val=1"] {
            assert!(bad.parse::<Override>().is_err(), "{bad}");
        }
    }
}
