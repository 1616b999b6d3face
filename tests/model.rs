//! The network's structure, forward shapes and checkpoints (numerics: tests/parity.rs).
use std::collections::BTreeMap;

use tch::{nn, Device, Kind, Tensor};
use vismvsnet::checkpoint::{load_weights, save_weights};
use vismvsnet::model::loss::{loss, LossConfig};
use vismvsnet::model::{EvalLayout, ModelConfig, Precision, StageSpec, VisMvsNet, VolumeFusion};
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
        (VolumeFusion::Visibility, false),
        (VolumeFusion::Average, false),
        (VolumeFusion::MaxPool, false),
        (VolumeFusion::Variance, false),
        (VolumeFusion::Visibility, true),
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
                        if fusion == VolumeFusion::Variance {
                            0
                        } else {
                            n_src
                        }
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
                        assert_eq!(s.pair_l1.is_some(), fusion != VolumeFusion::Variance);
                        assert_eq!(s.pair_uncert.is_some(), fusion == VolumeFusion::Visibility);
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
    for fusion in [VolumeFusion::Visibility, VolumeFusion::Variance] {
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
        fusion: VolumeFusion::Visibility,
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
        fusion: VolumeFusion::Visibility,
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
        fusion: VolumeFusion::MaxPool,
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
        fusion: VolumeFusion::Visibility,
    };
    assert!(bad
        .validate()
        .unwrap_err()
        .to_string()
        .contains("stages[1].depth_num"));
    let bad = ModelConfig {
        stages: vec![StageSpec::new(16, 16, 1.0)],
        fusion: VolumeFusion::Visibility,
    };
    assert!(bad
        .validate()
        .unwrap_err()
        .to_string()
        .contains("feature_scale"));
}

/// bfloat16 inference keeps float32 where the issue asks for it: the features as warped, every
/// depth, probability and uncertainty map, for the pair fusions and the variance volume, in both
/// layouts; and it really computes in bfloat16 (the outputs differ from float32, by little: the
/// close-to-fp32 bound with trained weights is `bf16_inference_stays_close_to_fp32`).
#[test]
fn bf16_keeps_the_read_outs_in_float32() {
    tch::manual_seed(4);
    let (h, w, n_src) = (64i64, 80i64, 2usize);
    let images = Tensor::randn([1, n_src as i64 + 1, 3, h, w], (Kind::Float, Device::Cpu));
    let cams = test_cams(n_src + 1, h, w);
    for fusion in [
        VolumeFusion::Visibility,
        VolumeFusion::Average,
        VolumeFusion::Variance,
    ] {
        let stages = small_stages(false);
        let cfg = ModelConfig {
            stages: stages.clone(),
            fusion,
        };
        let vs = nn::VarStore::new(Device::Cpu);
        let mut net = VisMvsNet::new(&vs.root(), &cfg);
        assert_eq!(net.precision(), Precision::Fp32, "the default");
        for layout in [EvalLayout::Contiguous, EvalLayout::ChannelsLast] {
            net.set_eval_layout(layout);
            let mut run = |p: Precision| {
                net.set_precision(p);
                tch::no_grad(|| net.forward_with_features_t(&images, &cams, &stages, false))
            };
            let (fp32, bf16) = (run(Precision::Fp32), run(Precision::Bf16));
            let what = format!("{fusion:?}, {layout:?}");
            let mut maps = vec![(&bf16.depth, &fp32.depth)];
            maps.extend(bf16.probs.iter().zip(&fp32.probs));
            for (a, b) in bf16.stages.iter().zip(&fp32.stages) {
                maps.push((&a.depth, &b.depth));
                maps.push((&a.prob, &b.prob));
                for (p, q) in a.pairs.iter().zip(&b.pairs) {
                    maps.push((&p.depth, &q.depth));
                    maps.push((&p.log_uncertainty, &q.log_uncertainty));
                }
            }
            let features = bf16.features.as_ref().unwrap();
            for f in features {
                assert_eq!(f.kind(), Kind::Float, "{what}: features");
            }
            for (i, (a, _)) in maps.iter().enumerate() {
                assert_eq!(a.kind(), Kind::Float, "{what}: map {i}");
            }
            // bfloat16 features differ from float32 ones by its rounding: 8 significant bits,
            // compounded over the 2D UNet's layers; 5 % of the largest value is 12 ulps.
            for (a, b) in features.iter().zip(fp32.features.as_ref().unwrap()) {
                let scale = f64::try_from(b.abs().max()).unwrap();
                let d = f64::try_from((a - b).abs().max()).unwrap();
                assert!(d > 0.0, "{what}: the features did not change: no bfloat16?");
                assert!(d < 0.05 * scale, "{what}: features off by {d} of {scale}");
            }
            let d = f64::try_from((&bf16.depth - &fp32.depth).abs().max()).unwrap();
            assert!(d > 0.0, "{what}: the depth did not change: no bfloat16?");
        }
    }
}

/// With the shipped synthetic checkpoint on a small held-out scene (160x128, 2 sources, seed
/// 16_016, never seen in training), bfloat16 inference scores what float32 does: the <1 and <3
/// interval accuracy against the ground truth within 0.02 of float32's (the issue asks 0.01 over
/// ten views, scripts/bench_precision.sh; one small view has ~5000 pixels, so its shares move
/// more). Measured 2026-12-17 (fp32 -> bf16 accuracy, pixels within one interval of float32,
/// mean distance of the probability maps):
///
/// | weights | <1 | <3 | within 1 | prob |
/// |---|---|---|---|---|
/// | mean of steps 6000-6500 (shipped) | 0.2744 -> 0.2746 | 0.3729 -> 0.3750 | 93.7 % | 0.0154 |
/// | step 5500 | 0.2715 -> 0.2744 | 0.3775 -> 0.3777 | 98.1 % | 0.0105 |
/// | step 3500 | 0.2303 -> 0.2311 | 0.3020 -> 0.3023 | 99.9 % | 0.0099 |
/// | step 2500 | 0.2023 -> 0.2014 | 0.3045 -> 0.3055 | 98.5 % | 0.0076 |
/// | step 2000 | 0.2002 -> 0.2004 | 0.3000 -> 0.3000 | 95.9 % | 0.014 |
/// | step 750 | 0.2137 -> 0.2152 | 0.3172 -> 0.3148 | 88 % | 0.025 |
/// | from scratch, step 1000 | 0.0199 -> 0.0223 | | 69 % | |
///
/// The less trained a network, the more pixels have a flat distribution, whose expectation any
/// rounding moves. Their bounds (60 %, 0.08) still catch a broken bfloat16 path: unrelated
/// depths over 64 hypotheses agree within one interval on a few per cent.
#[test]
fn bf16_inference_stays_close_to_fp32() {
    use vismvsnet::data::Layout;
    use vismvsnet::inference::{run, InferConfig};
    use vismvsnet::io::pfm::read_pfm_map;
    use vismvsnet::metrics::{evaluate_depth, DepthEvalConfig};
    use vismvsnet::synth::{render_scene, SceneConfig};
    let tmp = crate::common::tmpdir();
    let data = tmp.path().join("scene");
    let scene = SceneConfig {
        views: 3,
        width: 160,
        height: 128,
        ..SceneConfig::default()
    };
    render_scene(&scene, 16_016, &data).unwrap();
    let infer = |p: Precision| {
        let out = tmp.path().join(format!("{p:?}"));
        let s = run(
            &InferConfig {
                data: data.clone(),
                layout: Layout::Blended,
                checkpoint: crate::common::root().join("checkpoints/vismvsnet-synth.safetensors"),
                out: out.clone(),
                num_src: Some(2),
                views: Some(vec![0]),
                threads: 2,
                precision: p,
                previews: false,
                write_uncertainty: false,
                ..InferConfig::default()
            },
            &mut |_| {},
        )
        .unwrap();
        assert_eq!(s.views_done, 1, "{p:?}: {:?}", s.views_failed);
        assert_eq!(s.precision, p);
        out
    };
    let (fp32, bf16) = (infer(Precision::Fp32), infer(Precision::Bf16));
    let accuracy = |out: &std::path::Path| {
        let r = evaluate_depth(out, &data, &DepthEvalConfig::default()).unwrap();
        let (_, _, less1, less3, _) = *r.mean.iter().find(|m| m.0 == 3).unwrap();
        (less1, less3)
    };
    let ((a1, a3), (b1, b3)) = (accuracy(&fp32), accuracy(&bf16));
    let read = |dir: &std::path::Path, name: &str| read_pfm_map(&dir.join(name)).unwrap();
    let (d32, d16) = (
        read(&fp32, "00000000_flow3.pfm"),
        read(&bf16, "00000000_flow3.pfm"),
    );
    let (p32, p16) = (
        read(&fp32, "00000000_flow3_prob.pfm"),
        read(&bf16, "00000000_flow3_prob.pfm"),
    );
    let (_, range) = vismvsnet::io::cam::read_cam(&fp32.join("cam_00000000_flow3.txt")).unwrap();
    let n = d32.len() as f64;
    let within = d32
        .iter()
        .zip(d16.iter())
        .filter(|(a, b)| ((*a - *b) as f64).abs() < range.interval)
        .count() as f64
        / n;
    let prob_diff = p32
        .iter()
        .zip(p16.iter())
        .map(|(a, b)| (a - b).abs() as f64)
        .sum::<f64>()
        / n;
    eprintln!(
        "<1: fp32 {a1:.4} bf16 {b1:.4}; <3: fp32 {a3:.4} bf16 {b3:.4}; \
         {within:.4} within 1 interval; prob diff {prob_diff:.4}"
    );
    assert!((a1 - b1).abs() <= 0.02, "<1 accuracy {a1:.4} -> {b1:.4}");
    assert!((a3 - b3).abs() <= 0.02, "<3 accuracy {a3:.4} -> {b3:.4}");
    assert!(within >= 0.6, "only {within:.4} within 1 interval");
    assert!(prob_diff < 0.08, "prob maps differ by {prob_diff:.4}");
}
