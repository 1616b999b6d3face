//! PyTorch parity: the Rust network against the independent PyTorch reference
//! (tests/parity/vismvsnet_ref.py) on the fixtures of tests/parity/make_fixtures.py, which this
//! module runs once into a temporary folder.
//!
//! The PyTorch side of each case, in short:
//! ```python
//! model = VisMVSNet(stages, fusion); model.load_state_dict(weights)
//! model.eval(); out = model(images, cams)                       # eval cases, under no_grad
//! model.train(); out = model(images, cams)                      # train cases
//! total, terms = vis_mvsnet_loss(out, gt, cams, max_d, stage_weights, fusion)
//! grads = torch.autograd.grad(total, [params[n] for n in grad_params])
//! ```
//! Tolerance: max |rust − torch| ≤ 1e-4 · max(1, max |torch|) per tensor, i.e. 1e-4 absolute for
//! the O(1) maps (features, depths in metres, S, probabilities) and 1e-4 relative for the few
//! quantities larger than 1 (random-weight losses reach ~500 and gradients ~1e3, where float32
//! itself only resolves ~1e-7 relative and torch's own thread count moves them by ~1e-5).
//! Gradients: train-mode BatchNorm over tiny random batches makes some float32 gradients
//! ill-conditioned (PyTorch's own float32 vs float64 gradients differ by up to ~5e-3 of max |g|),
//! so the 1e-4 gradient check runs the Rust network in float64 against the reference in float64
//! (`expected64.safetensors`); the float32 gradients only get a 2e-2·max|g| sanity bound.
//! Prob maps are compared where the ±2-bin window is not within 1e-4 bins of flipping
//! (`prob_margin.safetensors`): there a hard comparison makes any float difference a jump.
use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::OnceLock;

use tch::{nn, Device, Kind, Tensor};
use vismvsnet::checkpoint::load_weights;
use vismvsnet::model::loss::{loss, LossConfig, LossOutput};
use vismvsnet::model::{ModelConfig, StageSpec, VisMvsNet, VolumeFusion};

use super::common;

/// The stated tolerance (see the module doc).
pub const TOLERANCE: f64 = 1e-4;
/// float32 gradients against the float64 reference: bound relative to max |g|. Both float32
/// implementations (Rust and PyTorch) scatter by up to ~5e-3 here on random weights; the strict
/// 1e-4 gradient check is float64 against float64.
const F32_GRAD_REL: f64 = 2e-2;
/// Prob-map pixels whose window edge is closer than this (in bins) to a bin are not compared.
const PROB_MARGIN: f64 = 1e-4;

/// The fixture folder, generated once per test process.
pub fn fixtures() -> &'static Path {
    static DIR: OnceLock<PathBuf> = OnceLock::new();
    DIR.get_or_init(|| {
        let dir = common::tmpdir().keep();
        let status = Command::new(common::python())
            .arg(common::root().join("tests/parity/make_fixtures.py"))
            .arg("--out")
            .arg(&dir)
            .status()
            .expect("run tests/parity/make_fixtures.py with .venv/bin/python");
        assert!(status.success(), "make_fixtures.py failed");
        dir
    })
}

/// A case's config.json.
#[derive(serde::Deserialize)]
pub struct CaseConfig {
    pub fusion: String,
    pub stages: Vec<(i64, i64, f64)>,
    pub train: bool,
    pub max_d: i64,
    pub stage_weights: Vec<f64>,
    pub grad_params: Vec<String>,
}

impl CaseConfig {
    pub fn read(dir: &Path) -> Self {
        serde_json::from_str(&std::fs::read_to_string(dir.join("config.json")).unwrap()).unwrap()
    }
    pub fn model_config(&self) -> ModelConfig {
        let fusion = match self.fusion.as_str() {
            "visibility" => VolumeFusion::Visibility,
            "average" => VolumeFusion::Average,
            "maxpool" => VolumeFusion::MaxPool,
            "variance" => VolumeFusion::Variance,
            other => panic!("unknown fusion {other}"),
        };
        ModelConfig {
            stages: self
                .stages
                .iter()
                .map(|&(s, d, i)| StageSpec::new(s, d, i))
                .collect(),
            fusion,
        }
    }
}

/// Reads a safetensors file into a name -> tensor map.
pub fn read(path: &Path) -> HashMap<String, Tensor> {
    Tensor::read_safetensors(path)
        .unwrap_or_else(|e| panic!("{}: {e}", path.display()))
        .into_iter()
        .collect()
}

/// Compares tensors key by key and records the max diffs.
pub struct Comparison {
    case: String,
    diffs: Vec<(String, f64, f64)>,
}

impl Comparison {
    fn new(case: &str) -> Self {
        Comparison {
            case: case.into(),
            diffs: Vec::new(),
        }
    }

    /// `got` vs `want` (same shape), optionally only where `mask` is true.
    fn check(&mut self, key: &str, got: &Tensor, want: &Tensor, mask: Option<&Tensor>) {
        let got = got.detach().to_kind(want.kind());
        assert_eq!(got.size(), want.size(), "{}: {key}: shape", self.case);
        let mut diff = (&got - want).abs();
        if let Some(m) = mask {
            let kind = diff.kind();
            diff *= m.to_kind(kind);
        }
        let d = f64::try_from(diff.max()).unwrap();
        let scale = f64::try_from(want.abs().max()).unwrap().max(1.0);
        self.diffs.push((key.into(), d, scale));
    }

    /// Prints every diff and fails on the first one over tolerance (NaN fails too).
    fn finish(self) {
        let worst = self
            .diffs
            .iter()
            .map(|(_, d, s)| d / s)
            .fold(0.0f64, |a, b| if b.is_nan() { f64::NAN } else { a.max(b) });
        println!(
            "parity {}: max scaled diff {:.3e} over {} tensors",
            self.case,
            worst,
            self.diffs.len()
        );
        for (k, d, s) in &self.diffs {
            println!(
                "  {k}: {d:.3e}{}",
                if *s > 1.0 {
                    format!(" (scale {s:.3e})")
                } else {
                    String::new()
                }
            );
        }
        for (k, d, s) in &self.diffs {
            assert!(
                *d <= TOLERANCE * s,
                "{}: {k}: max abs diff {d:.3e} > {:.1e}",
                self.case,
                TOLERANCE * s
            );
        }
    }
}

fn check_loss(
    cmp: &mut Comparison,
    l: &LossOutput,
    expected: &HashMap<String, Tensor>,
    name: &str,
) {
    cmp.check("loss.total", &l.total, &expected["loss.total"], None);
    for (k, s) in l.stages.iter().enumerate() {
        let k = k + 1;
        cmp.check(
            &format!("loss.stage{k}.l1"),
            &s.l1,
            &expected[&format!("loss.stage{k}.l1")],
            None,
        );
        for (term, key) in [(&s.pair_l1, "pair_l1"), (&s.pair_uncert, "pair_uncert")] {
            let key = format!("loss.stage{k}.{key}");
            assert_eq!(term.is_some(), expected.contains_key(&key), "{name}: {key}");
            if let Some(t) = term {
                cmp.check(&key, t, &expected[&key], None);
            }
        }
    }
}

/// Runs case `name`; `weights` overrides the case's weights.safetensors.
fn run_case(name: &str, weights: Option<&Path>) {
    let dir = fixtures().join(name);
    let cfg = CaseConfig::read(&dir);
    let model_cfg = cfg.model_config();
    let mut vs = nn::VarStore::new(Device::Cpu);
    let net = VisMvsNet::new(&vs.root(), &model_cfg);
    let default_weights = dir.join("weights.safetensors");
    load_weights(&mut vs, weights.unwrap_or(&default_weights)).unwrap();
    let inputs = read(&dir.join("inputs.safetensors"));
    let expected = read(&dir.join("expected.safetensors"));
    let margins = read(&dir.join("prob_margin.safetensors"));
    let (images, cams) = (&inputs["images"], &inputs["cams"]);
    let run = || net.forward_with_features_t(images, cams, &model_cfg.stages, cfg.train);
    let out = if cfg.train { run() } else { tch::no_grad(run) };
    let mut cmp = Comparison::new(name);

    let feats = out.features.as_ref().unwrap();
    for (i, f) in feats.iter().enumerate() {
        let used = model_cfg
            .stages
            .iter()
            .any(|s| s.feature_scale == [8, 4, 2][i]);
        if used {
            cmp.check(
                &format!("feat.{}", i + 1),
                f,
                &expected[&format!("feat.{}", i + 1)],
                None,
            );
        }
    }
    for (k, st) in out.stages.iter().enumerate() {
        let k = k + 1;
        cmp.check(
            &format!("stage{k}.depth"),
            &st.depth,
            &expected[&format!("stage{k}.depth")],
            None,
        );
        let keep = margins[&format!("stage{k}.prob_margin")].gt(PROB_MARGIN);
        cmp.check(
            &format!("stage{k}.prob"),
            &st.prob,
            &expected[&format!("stage{k}.prob")],
            Some(&keep),
        );
        let n_pairs = expected
            .keys()
            .filter(|key| key.starts_with(&format!("stage{k}.pair")) && key.ends_with(".depth"))
            .count();
        assert_eq!(st.pairs.len(), n_pairs, "{name}: stage{k} pairs");
        for (i, p) in st.pairs.iter().enumerate() {
            let key = format!("stage{k}.pair{i}");
            cmp.check(
                &format!("{key}.depth"),
                &p.depth,
                &expected[&format!("{key}.depth")],
                None,
            );
            cmp.check(
                &format!("{key}.log_uncertainty"),
                &p.log_uncertainty,
                &expected[&format!("{key}.log_uncertainty")],
                None,
            );
        }
    }
    cmp.check("final.depth", &out.depth, &expected["final.depth"], None);
    let last = out.stages.len();
    for (k, p) in out.probs.iter().enumerate() {
        // The upsampled maps inherit the hard window: compare them where the finest stage's
        // upsampled margin is safe, which for the last stage is its own mask.
        let key = format!("final.prob{}", k + 1);
        let margin = &margins[&format!("stage{}.prob_margin", k + 1)];
        let size = p.size();
        // A source pixel near a flip contaminates the bilinear neighbours: erode by max-pooling.
        let unsafe_px = margin.le(PROB_MARGIN).to_kind(Kind::Float).max_pool2d(
            [3, 3],
            [1, 1],
            [1, 1],
            [1, 1],
            false,
        );
        let keep = unsafe_px
            .upsample_nearest2d([size[2], size[3]], None, None)
            .lt(0.5);
        let keep = if k + 1 == last {
            margin.gt(PROB_MARGIN)
        } else {
            keep
        };
        cmp.check(&key, p, &expected[&key], Some(&keep));
    }

    if cfg.train {
        let lcfg = LossConfig {
            stage_weights: cfg.stage_weights.clone(),
            max_d: cfg.max_d,
        };
        let l = loss(&out, &inputs["gt"], cams, &lcfg, model_cfg.fusion);
        check_loss(&mut cmp, &l, &expected, name);
        // float32 gradients: only a sanity bound against the float64 reference (see the module doc).
        l.total.backward();
        let expected64 = read(&dir.join("expected64.safetensors"));
        let vars = vs.variables();
        assert!(!cfg.grad_params.is_empty());
        for p in &cfg.grad_params {
            let key = format!("grad.{p}");
            let want = expected64[&key].to_kind(Kind::Float);
            let got = vars[p].grad();
            let d = f64::try_from((&got - &want).abs().max()).unwrap();
            let scale = f64::try_from(want.abs().max()).unwrap().max(1e-12);
            assert!(
                d <= F32_GRAD_REL * scale,
                "{name}: f32 {key}: {d:.3e} > {F32_GRAD_REL} * {scale:.3e}"
            );
        }
        drop(out);
        // float64: the same network, weights and inputs cast up, against the float64 reference.
        let mut vs64 = nn::VarStore::new(Device::Cpu);
        let net64 = VisMvsNet::new(&vs64.root(), &model_cfg);
        load_weights(&mut vs64, weights.unwrap_or(&default_weights)).unwrap();
        vs64.double();
        let f64_ = |t: &Tensor| t.to_kind(Kind::Double);
        let (images64, cams64) = (f64_(images), f64_(cams));
        let out64 = net64.forward_t(&images64, &cams64, &model_cfg.stages, true);
        let l64 = loss(
            &out64,
            &f64_(&inputs["gt"]),
            &cams64,
            &lcfg,
            model_cfg.fusion,
        );
        let mut cmp64 = Comparison::new(&format!("{name} (float64)"));
        check_loss(&mut cmp64, &l64, &expected64, name);
        l64.total.backward();
        let vars64 = vs64.variables();
        for p in &cfg.grad_params {
            let key = format!("grad.{p}");
            cmp64.check(&key, &vars64[p].grad(), &expected64[&key], None);
        }
        cmp64.finish();
    }
    cmp.finish();
}

#[test]
fn eval_visibility() {
    run_case("eval_visibility", None);
}
#[test]
fn eval_average() {
    run_case("eval_average", None);
}
#[test]
fn eval_maxpool() {
    run_case("eval_maxpool", None);
}
#[test]
fn eval_variance() {
    run_case("eval_variance", None);
}
#[test]
fn eval_single_stage() {
    run_case("eval_single_stage", None);
}
#[test]
fn train_visibility() {
    run_case("train_visibility", None);
}
#[test]
fn train_average() {
    run_case("train_average", None);
}
#[test]
fn train_variance() {
    run_case("train_variance", None);
}
#[test]
fn train_single_stage() {
    run_case("train_single_stage", None);
}

/// An official-format file (module. prefix, OrderedDict, num_batches_tracked, legacy pickle)
/// goes through scripts/convert_checkpoint.py and loads strictly.
#[test]
fn official_checkpoint() {
    let dir = fixtures().join("official_checkpoint");
    let converted = common::tmpdir();
    let out = converted.path().join("official.safetensors");
    let status = Command::new(common::python())
        .arg(common::root().join("scripts/convert_checkpoint.py"))
        .arg(dir.join("official.tar"))
        .arg(&out)
        .status()
        .unwrap();
    assert!(status.success(), "convert_checkpoint.py failed");
    run_case("official_checkpoint", Some(&out));
}
