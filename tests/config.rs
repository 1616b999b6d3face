//! Config files: round trip, defaults, and errors naming the file, the field and the line.
use std::path::Path;

use serde::{Deserialize, Serialize};
use vismvsnet::config;

use crate::common::tmpdir;

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
struct Train {
    learning_rate: f64,
    steps: usize,
    milestones: Vec<f64>,
}

impl Default for Train {
    fn default() -> Self {
        Train {
            learning_rate: 1e-3,
            steps: 80_000,
            milestones: vec![0.625, 0.75, 0.875],
        }
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
#[serde(deny_unknown_fields, default)]
struct Run {
    name: String,
    train: Train,
}

fn config_msg<T: std::fmt::Debug>(r: vismvsnet::Result<T>) -> String {
    match r {
        Err(e @ vismvsnet::Error::Config { .. }) => e.to_string(),
        other => panic!("expected Error::Config, got {other:?}"),
    }
}

#[test]
fn config_round_trip_and_defaults() {
    let dir = tmpdir();
    let p = dir.path().join("run.yaml");
    let run = Run {
        name: "blended".into(),
        train: Train {
            steps: 12,
            ..Train::default()
        },
    };
    config::save(&p, &run).unwrap();
    assert_eq!(config::load::<Run>(&p).unwrap(), run);
    let partial: Run = config::from_str("train:\n  steps: 5\n", Path::new("x.yaml")).unwrap();
    assert_eq!(partial.train.steps, 5);
    assert_eq!(partial.train.learning_rate, 1e-3);
    let empty: Run = config::from_str("# nothing set\n", Path::new("e.yaml")).unwrap();
    assert_eq!(empty, Run::default());
}

#[test]
fn config_typo_names_file_line_and_field() {
    let dir = tmpdir();
    let p = dir.path().join("typo.yaml");
    std::fs::write(&p, "name: a\ntrain:\n  lerning_rate: 0.01\n  steps: 3\n").unwrap();
    let msg = config_msg(config::load::<Run>(&p));
    for needle in [
        &p.display().to_string() as &str,
        "line 3",
        "lerning_rate",
        "unknown field",
    ] {
        assert!(msg.contains(needle), "{msg:?} lacks {needle:?}");
    }
}

#[test]
fn config_wrong_type_names_field_path_and_line() {
    let msg = config_msg(config::from_str::<Run>(
        "name: a\ntrain:\n  steps: many\n",
        Path::new("cfg/type.yaml"),
    ));
    for needle in ["cfg/type.yaml", "line 3", "train.steps", "invalid type"] {
        assert!(msg.contains(needle), "{msg:?} lacks {needle:?}");
    }
}

#[test]
fn config_yaml_syntax_error_names_line() {
    let msg = config_msg(config::from_str::<Run>(
        "name: a\ntrain:\n  steps: 3\n  milestones: ]\n",
        Path::new("syntax.yaml"),
    ));
    assert!(
        msg.contains("syntax.yaml") && msg.contains("line 4"),
        "{msg:?}"
    );
}

/// configs/train/dtu.yaml loads and validates through the trainer's loader, and its data and
/// validation sections are the DTU presets (`DatasetConfig::preset`, the official sh/dtu.py and
/// data/dtu.py) with the scan lists of MVSNet's split: 79 training scans and 18 validation scans,
/// none of them an evaluation scan.
#[test]
fn dtu_training_config_is_the_official_dtu_training() {
    use vismvsnet::data::{DatasetConfig, Layout, Mode};
    use vismvsnet::training::TrainConfig;
    let cfg = TrainConfig::load(&crate::common::root().join("configs/train/dtu.yaml")).unwrap();
    let preset = |mode, scenes: &[String]| DatasetConfig {
        scenes: scenes.to_vec(),
        // Relative to the config's folder, as the loader resolves it.
        ..DatasetConfig::preset(
            Layout::Dtu,
            mode,
            crate::common::root()
                .join("configs/train")
                .join("../../data/dtu")
                .to_str()
                .unwrap(),
        )
    };
    assert_eq!(cfg.data, preset(Mode::Train, &cfg.data.scenes));
    let val = cfg.val.as_ref().expect("a validation section");
    assert_eq!(*val, preset(Mode::Val, &val.scenes));
    assert_eq!((cfg.data.scenes.len(), val.scenes.len()), (79, 18));
    let eval: Vec<String> = vismvsnet::data::layout::DTU_EVAL_SCANS
        .iter()
        .map(|s| format!("scan{s}"))
        .collect();
    assert!(cfg
        .data
        .scenes
        .iter()
        .chain(&val.scenes)
        .all(|s| !eval.contains(s)));
    assert_eq!(cfg.model, vismvsnet::model::ModelConfig::default());
    assert_eq!(
        (
            cfg.train.steps,
            cfg.train.batch_size,
            cfg.train.learning_rate
        ),
        (80_000, 2, 1e-3)
    );
    assert_eq!(cfg.train.lr_milestones, [0.625, 0.75, 0.875]);
}
