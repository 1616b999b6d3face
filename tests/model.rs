//! The network's structure, forward shapes and checkpoints (numerics: tests/parity.rs).
use std::collections::BTreeMap;

use tch::{nn, Device, Kind, Tensor};
use vismvsnet::checkpoint::{load_weights, save_weights};
use vismvsnet::model::loss::{loss, LossConfig};
use vismvsnet::model::{EvalLayout, Fusion, ModelConfig, StageSpec, VisMvsNet};
use vismvsnet::{Camera, DepthRange, Error};

/// Official keys without `module.` and without `num_batches_tracked` -> shape.
fn official_keys() -> BTreeMap<String, Vec<i64>> {
    let path = super::common::root().join("tests/parity/state_dict_keys.tsv");
    let text = std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let mut keys = BTreeMap::new();
    for line in text.lines().filter(|l| !l.trim().is_empty()) {
        let mut cols = line.split('\t');
        let name = cols.next().unwrap().trim_start_matches("module.");
        let shape: Vec<i64> = cols
            .next()
            .unwrap()
            .trim_matches(|c| c == '(' || c == ')')
            .split(',')
            .filter_map(|s| s.trim().parse().ok())
            .collect();
        if !name.ends_with("num_batches_tracked") {
            keys.insert(name.to_string(), shape);
        }
    }
    keys
}

fn model_keys(vs: &nn::VarStore) -> BTreeMap<String, Vec<i64>> {
    vs.variables()
        .into_iter()
        .map(|(k, v)| (k, v.size()))
        .collect()
}

#[test]
fn names_and_shapes_equal_the_official_state_dict() {
    let vs = nn::VarStore::new(Device::Cpu);
    let _net = VisMvsNet::new(&vs.root(), &ModelConfig::default());
    let official = official_keys();
    assert_eq!(official.len(), 368 - 56);
    assert_eq!(model_keys(&vs), official);
    // Trainable: everything except BN buffers and the frozen Sobel weight (1 162 696 parameters).
    let trainable: i64 = vs
        .trainable_variables()
        .iter()
        .map(|t| t.numel() as i64)
        .sum();
    assert_eq!(trainable, 1_162_696);
    let sobel = &vs.variables()["refine.sobel_conv.weight"];
    assert!(!sobel.requires_grad());
    assert_eq!(
        Vec::<f32>::try_from(sobel.get(1).view([-1])).unwrap(),
        vec![-1., -2., -1., 0., 0., 0., 1., 2., 1.]
    );
}

/// Cameras looking down +z from a small horizontal baseline, K for `w x h` input.
pub fn test_cams(n_views: usize, h: i64, w: i64) -> Tensor {
    let f = w as f64;
    let k = [
        [f, 0.0, w as f64 / 2.0],
        [0.0, f, h as f64 / 2.0],
        [0.0, 0.0, 1.0],
    ];
    let eye = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]];
    let range = DepthRange::new(2.0, 0.05, 128.0, 8.35);
    let cams: Vec<Tensor> = (0..n_views)
        .map(|i| {
            Camera::from_rt(eye, [-0.1 * i as f64, 0.02 * i as f64, 0.0], k)
                .to_official_tensor(&range)
        })
        .collect();
    Tensor::stack(&cams, 0).unsqueeze(0)
}

fn small_stages(single: bool) -> Vec<StageSpec> {
    if single {
        vec![StageSpec::new(4, 16, 1.0)]
    } else {
        vec![
            StageSpec::new(8, 8, 4.0),
            StageSpec::new(4, 8, 2.0),
            StageSpec::new(2, 4, 1.0),
        ]
    }
}

#[test]
fn forward_shapes_for_every_fusion_and_the_single_stage() {
    tch::manual_seed(0);
    let (h, w, n_src) = (64i64, 80i64, 2usize);
    let images = Tensor::randn([1, n_src as i64 + 1, 3, h, w], (Kind::Float, Device::Cpu));
    let cams = test_cams(n_src + 1, h, w);
    let gt = Tensor::full([1, 1, h, w], 3.0, (Kind::Float, Device::Cpu));
    let cases = [
        (Fusion::Visibility, false),
        (Fusion::Average, false),
        (Fusion::MaxPool, false),
        (Fusion::Variance, false),
        (Fusion::Visibility, true),
    ];
    for (fusion, single) in cases {
        {
            let stages = small_stages(single);
            let vs = nn::VarStore::new(Device::Cpu);
            let net = VisMvsNet::new(
                &vs.root(),
                &ModelConfig {
                    stages: stages.clone(),
                    fusion,
                },
            );
            for train in [false, true] {
                let out = net.forward_with_features_t(&images, &cams, &stages, train);
                let feats = out.features.as_ref().unwrap();
                assert_eq!(feats[0].size(), [3, 32, h / 8, w / 8]);
                assert_eq!(feats[2].size(), [3, 32, h / 2, w / 2]);
                let last = if single { 4 } else { 2 };
                assert_eq!(out.depth.size(), [1, 1, h / last, w / last]);
                assert_eq!(out.probs.len(), stages.len());
                for (st, spec) in out.stages.iter().zip(&stages) {
                    let s = spec.feature_scale;
                    assert_eq!(st.depth.size(), [1, 1, h / s, w / s]);
                    assert_eq!(st.prob.size(), [1, 1, h / s, w / s]);
                    let p = f64::try_from(st.prob.max()).unwrap();
                    assert!(p <= 1.0 + 1e-5 && f64::try_from(st.prob.min()).unwrap() >= 0.0);
                    assert_eq!(
                        st.pairs.len(),
                        if fusion == Fusion::Variance { 0 } else { n_src }
                    );
                    for pair in &st.pairs {
                        assert_eq!(pair.depth.size(), [1, 1, h / s, w / s]);
                        assert_eq!(pair.log_uncertainty.size(), [1, 1, h / s, w / s]);
                    }
                }
                for p in &out.probs {
                    assert_eq!(p.size(), out.depth.size());
                }
                if train {
                    let cfg = LossConfig {
                        stage_weights: if single {
                            vec![1.0]
                        } else {
                            vec![0.5, 1.0, 2.0]
                        },
                        max_d: 128,
                    };
                    let l = loss(&out, &gt, &cams, &cfg, fusion);
                    assert!(f64::try_from(&l.total).unwrap().is_finite(), "{fusion:?}");
                    for s in &l.stages {
                        assert_eq!(s.pair_l1.is_some(), fusion != Fusion::Variance);
                        assert_eq!(s.pair_uncert.is_some(), fusion == Fusion::Visibility);
                    }
                    l.total.backward();
                    let g = vs.variables()["feat_ext.init_conv.0.weight"].grad();
                    assert!(f64::try_from(g.abs().sum(Kind::Float)).unwrap() > 0.0);
                }
            }
        }
    }
}

/// Eval mode in the official contiguous layout and channels-last (the CPU default) agree to float
/// rounding in every output, for the pair fusions and the variance volume; `Auto` is channels-last
/// on the CPU, bit for bit.
#[test]
fn eval_layouts_agree() {
    tch::manual_seed(3);
    let (h, w, n_src) = (64i64, 80i64, 2usize);
    let images = Tensor::randn([1, n_src as i64 + 1, 3, h, w], (Kind::Float, Device::Cpu));
    let cams = test_cams(n_src + 1, h, w);
    assert!(EvalLayout::Auto.channels_last_on(Device::Cpu));
    assert!(!EvalLayout::Auto.channels_last_on(Device::Cuda(0)));
    for fusion in [Fusion::Visibility, Fusion::Variance] {
        let stages = small_stages(false);
        let cfg = ModelConfig {
            stages: stages.clone(),
            fusion,
        };
        let vs = nn::VarStore::new(Device::Cpu);
        let mut net = VisMvsNet::new(&vs.root(), &cfg);
        // Non-trivial BatchNorm parameters and statistics, so the folded eval BatchNorm matters.
        let vars = vs.variables();
        let bn: Vec<String> = vars
            .keys()
            .filter_map(|k| k.strip_suffix("running_var").map(str::to_string))
            .collect();
        tch::no_grad(|| {
            for prefix in &bn {
                for (field, shift, spread) in [
                    ("running_var", 0.5, 1.0),
                    ("weight", 0.5, 1.0),
                    ("running_mean", -0.1, 0.2),
                    ("bias", -0.1, 0.2),
                ] {
                    let mut t = vars[&format!("{prefix}{field}")].shallow_clone();
                    t.copy_(&(t.rand_like() * spread + shift));
                }
            }
        });
        let mut run = |layout: EvalLayout| {
            net.set_eval_layout(layout);
            tch::no_grad(|| net.forward_t(&images, &cams, &stages, false))
        };
        let outputs = |o: &vismvsnet::model::ModelOutput| {
            let mut all = vec![o.depth.shallow_clone()];
            all.extend(o.probs.iter().map(Tensor::shallow_clone));
            for st in &o.stages {
                for p in &st.pairs {
                    all.push(p.depth.shallow_clone());
                    all.push(p.log_uncertainty.shallow_clone());
                }
            }
            all
        };
        let (plain, cl, auto) = (
            outputs(&run(EvalLayout::Contiguous)),
            outputs(&run(EvalLayout::ChannelsLast)),
            outputs(&run(EvalLayout::Auto)),
        );
        assert_eq!(plain.len(), cl.len());
        for (i, ((a, b), c)) in plain.iter().zip(&cl).zip(&auto).enumerate() {
            let scale = f64::try_from(a.abs().max()).unwrap().max(1.0);
            let d = f64::try_from((a - b).abs().max()).unwrap();
            assert!(d < 1e-5 * scale, "{fusion:?} output {i}: {d} of {scale}");
            assert!(
                b.equal(c),
                "{fusion:?} output {i}: Auto is not channels-last"
            );
        }
    }
}

#[test]
fn first_stage_depth_stays_in_the_hypothesis_range() {
    tch::manual_seed(1);
    let vs = nn::VarStore::new(Device::Cpu);
    let cfg = ModelConfig {
        stages: small_stages(false),
        fusion: Fusion::Visibility,
    };
    let net = VisMvsNet::new(&vs.root(), &cfg);
    let images = Tensor::randn([1, 3, 3, 64, 80], (Kind::Float, Device::Cpu));
    let out = tch::no_grad(|| net.forward_t(&images, &test_cams(3, 64, 80), &cfg.stages, false));
    // Stage 1: d0 + k * 4Δ, k < 8 -> [2.0, 2.0 + 7 * 0.2].
    let d = &out.stages[0].depth;
    assert!(f64::try_from(d.min()).unwrap() >= 2.0 - 1e-5);
    assert!(f64::try_from(d.max()).unwrap() <= 3.4 + 1e-5);
}

#[test]
fn checkpoints_round_trip_and_load_strictly() {
    let dir = super::common::tmpdir();
    let path = dir.path().join("w.safetensors");
    let vs = nn::VarStore::new(Device::Cpu);
    let cfg = ModelConfig {
        stages: ModelConfig::single_stage(16),
        fusion: Fusion::Visibility,
    };
    let _net = VisMvsNet::new(&vs.root(), &cfg);
    save_weights(&vs, &path).unwrap();
    let mut vs2 = nn::VarStore::new(Device::Cpu);
    let _net2 = VisMvsNet::new(&vs2.root(), &cfg);
    load_weights(&mut vs2, &path).unwrap();
    let (a, b) = (vs.variables(), vs2.variables());
    for (k, v) in &a {
        assert!(v.equal(&b[k]), "{k}");
    }

    // Write variants: one tensor missing, one mis-shaped, one extra, plus an ignored counter.
    let mut tensors: Vec<(String, Tensor)> =
        a.iter().map(|(k, v)| (k.clone(), v.detach())).collect();
    let write = |ts: &[(String, Tensor)], name: &str| {
        let p = dir.path().join(name);
        Tensor::write_safetensors(ts, &p).unwrap();
        p
    };
    tensors.push((
        "stage1.reg.unet.enc_blocks.reg14_0.0.bn1.num_batches_tracked".into(),
        Tensor::from(7i64),
    ));
    load_weights(&mut vs2, &write(&tensors, "counter.safetensors")).unwrap();

    let missing = "stage1.uncert_net.head_convs.1.weight";
    let without: Vec<_> = tensors
        .iter()
        .filter(|(k, _)| k != missing)
        .map(|(k, v)| (k.clone(), v.shallow_clone()))
        .collect();
    let err = load_weights(&mut vs2, &write(&without, "missing.safetensors")).unwrap_err();
    assert!(matches!(err, Error::Checkpoint { .. }));
    assert!(
        err.to_string().contains(&format!("missing: 1 ({missing})")),
        "{err}"
    );

    let bad = "feat_ext.final_conv_2.weight";
    let misshaped: Vec<_> = tensors
        .iter()
        .map(|(k, v)| {
            (
                k.clone(),
                if k == bad {
                    Tensor::zeros([32, 64, 1, 1], (Kind::Float, Device::Cpu))
                } else {
                    v.shallow_clone()
                },
            )
        })
        .collect();
    let err = load_weights(&mut vs2, &write(&misshaped, "shape.safetensors")).unwrap_err();
    assert!(
        err.to_string().contains(bad) && err.to_string().contains("[32, 64, 1, 1]"),
        "{err}"
    );

    let mut extra: Vec<_> = tensors
        .iter()
        .map(|(k, v)| (k.clone(), v.shallow_clone()))
        .collect();
    extra.push((
        "stage2.reg_pair.final_conv.weight".into(),
        Tensor::zeros([1, 8, 3, 3, 3], (Kind::Float, Device::Cpu)),
    ));
    let err = load_weights(&mut vs2, &write(&extra, "extra.safetensors")).unwrap_err();
    assert!(
        err.to_string()
            .contains("unexpected: 1 (stage2.reg_pair.final_conv.weight)"),
        "{err}"
    );

    let err = load_weights(&mut vs2, &dir.path().join("absent.safetensors")).unwrap_err();
    assert!(err.to_string().contains("absent.safetensors"));
}

#[test]
fn config_is_validated_and_serde_round_trips() {
    let cfg = ModelConfig {
        stages: ModelConfig::test_cascade(),
        fusion: Fusion::MaxPool,
    };
    let json = serde_json::to_string(&cfg).unwrap();
    assert!(json.contains("\"max_pool\""));
    assert_eq!(serde_json::from_str::<ModelConfig>(&json).unwrap(), cfg);
    assert_eq!(
        serde_json::from_str::<ModelConfig>("{}").unwrap(),
        ModelConfig::default()
    );
    assert!(serde_json::from_str::<ModelConfig>("{\"fusion\": \"soft\"}").is_err());
    let bad = ModelConfig {
        stages: vec![StageSpec::new(4, 15, 1.0)],
        fusion: Fusion::Visibility,
    };
    assert!(bad
        .validate()
        .unwrap_err()
        .to_string()
        .contains("stages[1].depth_num"));
    let bad = ModelConfig {
        stages: vec![StageSpec::new(16, 16, 1.0)],
        fusion: Fusion::Visibility,
    };
    assert!(bad
        .validate()
        .unwrap_err()
        .to_string()
        .contains("feature_scale"));
}
