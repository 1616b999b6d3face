//! The documentation runs: every fenced YAML block of the Markdown files parses into the config
//! types the tools read (and validates), and the error message shown for a typo is the real one.
use std::path::{Path, PathBuf};

use vismvsnet::colmap::ImportJob;
use vismvsnet::evaluation::EvalSection;
use vismvsnet::fusion::FuseJob;
use vismvsnet::inference::InferConfig;
use vismvsnet::synth::SynthJob;
use vismvsnet::training::TrainConfig;

use crate::common::root;

/// README.md and every Markdown file under docs/.
fn markdown_files() -> Vec<PathBuf> {
    let mut files = vec![root().join("README.md")];
    let mut docs: Vec<PathBuf> = std::fs::read_dir(root().join("docs"))
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|e| e == "md"))
        .collect();
    docs.sort();
    files.extend(docs);
    files
}

/// The fenced blocks of `text` whose info string is `lang`: (1-based line of the fence, body
/// with the fence's indentation removed, as in a list item).
fn fenced_blocks(text: &str, lang: &str) -> Vec<(usize, String)> {
    let mut blocks = Vec::new();
    // (line, indent, info, body) of the open fence.
    let mut open: Option<(usize, usize, String, String)> = None;
    for (i, line) in text.lines().enumerate() {
        let t = line.trim_start();
        let indent = line.len() - t.len();
        match &mut open {
            None => {
                if let Some(info) = t.strip_prefix("```") {
                    open = Some((i + 1, indent, info.trim().to_string(), String::new()));
                }
            }
            Some((start, fence_indent, info, body)) => {
                if t.starts_with("```") {
                    if info == lang {
                        blocks.push((*start, std::mem::take(body)));
                    }
                    open = None;
                } else {
                    body.push_str(&line[indent.min(*fence_indent)..]);
                    body.push('\n');
                }
            }
        }
    }
    assert!(open.is_none(), "an unclosed code fence");
    blocks
}

/// Parses one YAML document as the tools do: `synth:` as `vismvs-synth` reads it, `colmap:`
/// as `vismvs-colmap`, `inference:` as `vismvs-infer`, `fusion:` as `vismvs-fuse` and `eval:`
/// as `vismvs-eval` (each subsection given checked as its subcommand checks it), the rest
/// (`model:`, `data:`, `val:`, `train:`) as a training config, validated.
fn check_yaml(text: &str, origin: &Path) -> Result<(), String> {
    let value: serde_yaml_ng::Value =
        vismvsnet::config::from_str(text, origin).map_err(|e| e.to_string())?;
    let serde_yaml_ng::Value::Mapping(mut m) = value else {
        return Err("not a mapping of sections".into());
    };
    let dir = crate::common::tmpdir();
    // The section alone in a file, as its tool reads it.
    let alone = |name: &str, section: serde_yaml_ng::Value| {
        let doc =
            serde_yaml_ng::to_string(&serde_yaml_ng::Mapping::from_iter([(name.into(), section)]))
                .unwrap();
        let p = dir.path().join("block.yaml");
        std::fs::write(&p, doc).unwrap();
        p
    };
    if let Some(inf) = m.remove("inference") {
        let cfg = InferConfig::load(&alone("inference", inf)).map_err(|e| e.to_string())?;
        cfg.validate().map_err(|e| e.to_string())?;
    }
    if let Some(f) = m.remove("synth") {
        let job = SynthJob::load(&alone("synth", f)).map_err(|e| e.to_string())?;
        job.validate().map_err(|e| e.to_string())?;
        job.scene_config()
            .validate(origin)
            .map_err(|e| e.to_string())?;
    }
    if let Some(c) = m.remove("colmap") {
        let job = ImportJob::load(&alone("colmap", c)).map_err(|e| e.to_string())?;
        job.options().map_err(|e| e.to_string())?;
    }
    if let Some(f) = m.remove("fusion") {
        let job = FuseJob::load(&alone("fusion", f)).map_err(|e| e.to_string())?;
        job.validate().map_err(|e| e.to_string())?;
    }
    if let Some(e) = m.remove("eval") {
        let given = |sub: &str| e.get(sub).is_some();
        let s = EvalSection::load(&alone("eval", e.clone())).map_err(|e| e.to_string())?;
        let err = |e: vismvsnet::Error| e.to_string();
        if given("depth") {
            s.depth.config().map_err(err)?;
        }
        if given("points") {
            s.points.config().map_err(err)?;
        }
        if given("dtu") {
            s.dtu.config().map_err(err)?;
        }
        if given("tnt") {
            s.tnt.config().map_err(err)?;
        }
    }
    let rest = serde_yaml_ng::to_string(&m).unwrap();
    let cfg: TrainConfig = vismvsnet::config::from_str(&rest, origin).map_err(|e| e.to_string())?;
    cfg.validate().map_err(|e| e.to_string())?;
    if let Some(v) = &cfg.val {
        v.validate().map_err(|e| e.to_string())?;
    }
    cfg.data.validate().map_err(|e| e.to_string())
}

#[test]
fn every_yaml_block_in_the_docs_parses_and_validates() {
    let mut checked = 0;
    let mut failures = Vec::new();
    for f in markdown_files() {
        let text = std::fs::read_to_string(&f).unwrap();
        for (line, block) in fenced_blocks(&text, "yaml") {
            checked += 1;
            let name = format!("{}:{line}", f.strip_prefix(root()).unwrap().display());
            if let Err(e) = check_yaml(&block, Path::new(&name)) {
                failures.push(format!("{name}: {e}\n{block}"));
            }
        }
    }
    assert!(failures.is_empty(), "{}", failures.join("\n\n"));
    assert!(checked >= 3, "only {checked} YAML blocks found");
}

#[test]
fn a_bad_yaml_block_is_caught() {
    // The checker itself: a wrong mode name, an unknown field and a bad value each fail.
    for bad in [
        "model: {fusion: soft}\n",
        "train: {milestones: [0.5]}\n",
        "inference: {stage_depths: [64, 32, 16]}\n",
        "train: {steps: 0}\n",
    ] {
        assert!(check_yaml(bad, Path::new("x.yaml")).is_err(), "{bad}");
    }
    let md = "a\n```yaml\nx: 1\n```\n- item\n  ```yaml\n  y:\n    - 2\n  ```\n```text\nz\n```\n";
    assert_eq!(
        fenced_blocks(md, "yaml"),
        vec![(2, "x: 1\n".to_string()), (6, "y:\n  - 2\n".to_string())]
    );
}

#[test]
fn the_documented_typo_message_is_the_real_one() {
    // docs/config.md shows the file of its `text` block's first line and the error it gives.
    let text = std::fs::read_to_string(root().join("docs/config.md")).unwrap();
    let yaml = fenced_blocks(&text, "yaml-error");
    assert_eq!(yaml.len(), 1, "one `yaml-error` block (the typo example)");
    let e = vismvsnet::config::from_str::<TrainConfig>(&yaml[0].1, Path::new("run.yaml"))
        .unwrap_err()
        .to_string();
    let shown = fenced_blocks(&text, "text");
    assert!(
        shown.iter().any(|(_, b)| b.trim() == format!("error: {e}")),
        "docs/config.md should show `error: {e}`"
    );
}

/// Every shipped training config (`configs/train/*.yaml`, `configs/ablation/*.yaml`) loads and
/// validates as `vismvs-train` reads it, and the weights each starts from are shipped or are a
/// checkpoint of another shipped config's run (an earlier leg of a recipe).
#[test]
fn every_shipped_training_config_loads_and_validates() {
    let mut configs = Vec::new();
    for dir in ["configs/train", "configs/ablation"] {
        for e in std::fs::read_dir(root().join(dir)).unwrap() {
            let p = e.unwrap().path();
            if p.extension().is_some_and(|e| e == "yaml") {
                // `load` validates too.
                let cfg = TrainConfig::load(&p).unwrap_or_else(|e| panic!("{}: {e}", p.display()));
                configs.push((p, cfg));
            }
        }
    }
    // Relative paths are the config folder's (both sides resolved from configs/train here).
    let run_dirs: Vec<_> = configs
        .iter()
        .map(|(_, c)| c.train.run_dir.clone())
        .collect();
    for (p, cfg) in &configs {
        if let Some(init) = &cfg.train.init {
            let of_a_run = init
                .parent()
                .is_some_and(|d| run_dirs.iter().any(|r| r == d));
            assert!(
                init.is_file() || of_a_run,
                "{}: no {}, and no shipped config runs in its folder",
                p.display(),
                init.display()
            );
        }
    }
    assert!(configs.len() >= 9, "only {} configs found", configs.len());
}

/// Every shipped ablation checkpoint (`checkpoints/ablation/V.safetensors`) loads strictly into
/// the network its `.yaml` describes: the five variants of docs/ablation.md are all there.
#[test]
fn every_ablation_checkpoint_loads_into_its_network() {
    let dir = root().join("checkpoints/ablation");
    for v in [
        "variance",
        "average",
        "max_pool",
        "visibility",
        "single_stage",
    ] {
        let yaml = dir.join(format!("{v}.yaml"));
        let cfg = TrainConfig::load(&yaml).unwrap_or_else(|e| panic!("{}: {e}", yaml.display()));
        let mut vs = tch::nn::VarStore::new(tch::Device::Cpu);
        let _net = vismvsnet::model::VisMvsNet::new(&vs.root(), &cfg.model);
        let weights = dir.join(format!("{v}.safetensors"));
        vismvsnet::checkpoint::load_weights(&mut vs, &weights)
            .unwrap_or_else(|e| panic!("{}: {e}", weights.display()));
    }
}

/// The shipped synthetic checkpoint's `.yaml` is the resolved config of a run (it loads and
/// validates as `vismvs-train` reads it), its `model:` section is the network the weights load
/// into, and it says where the weights came from without naming itself: its `train.init` is the
/// weights the run started from, which are not this file.
#[test]
fn the_shipped_checkpoint_config_names_its_origin_not_itself() {
    let weights = root().join("checkpoints/vismvsnet-synth.safetensors");
    let yaml = weights.with_extension("yaml");
    let cfg = TrainConfig::load(&yaml).unwrap_or_else(|e| panic!("{}: {e}", yaml.display()));
    let init = cfg
        .train
        .init
        .as_deref()
        .expect("train.init names the starting weights");
    assert!(
        !init.ends_with("vismvsnet-synth.safetensors"),
        "{}: train.init names the checkpoint itself ({})",
        yaml.display(),
        init.display()
    );
    let (model, source) = vismvsnet::inference::model_config_for(&weights).unwrap();
    assert_eq!(source, yaml.display().to_string());
    assert_eq!(model, cfg.model);
    let mut vs = tch::nn::VarStore::new(tch::Device::Cpu);
    let _net = vismvsnet::model::VisMvsNet::new(&vs.root(), &model);
    vismvsnet::checkpoint::load_weights(&mut vs, &weights)
        .unwrap_or_else(|e| panic!("{}: {e}", weights.display()));
}
