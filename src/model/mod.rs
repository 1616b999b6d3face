//! The Vis-MVSNet network (the official `model_cas.py`): [`FeatExt`] features, then a cascade
//! of [`Stage`]s, each refining the previous depth around its upsampled estimate.
//!
//! VarStore paths are the official state_dict keys without `module.`
//! (`feat_ext.unet.enc_blocks.2d2_0.0.conv1.weight`, `stage1.reg.unet...`,
//! `refine.sobel_conv.weight`); BatchNorm has no `num_batches_tracked`.
//! The stage module of config entry k (0-based) is `stage{k+1}`.
pub mod blocks;
pub mod cost_volume;
pub mod feature;
pub mod loss;
pub mod refine;
pub mod regularizer;
pub mod stage;
pub mod uncertainty;
pub mod volume_fusion;

use serde::{Deserialize, Serialize};
use tch::nn;
use tch::{Kind, Tensor};

use crate::geometry;
use crate::kernels::layout::{channels_last, empty};
pub use crate::kernels::Kernels;
use crate::traceable::empty_like_sized;
use crate::{Error, Result};
pub use blocks::EvalLayout;
use feature::FeatExt;
use refine::SobelFilters;
use stage::{Hypotheses, Stage, StageCameras};

/// How the per-source latent volumes of a stage are fused into one cost volume (the paper's
/// Table 2 rows); not to be confused with [`crate::fusion`], the point-cloud fusion of depth maps.
#[derive(Serialize, Deserialize, Clone, Copy, Debug, PartialEq, Eq, Default)]
#[serde(rename_all = "snake_case")]
pub enum VolumeFusion {
    /// V = Σ_i exp(−S_i) V_i / Σ_i exp(−S_i) (the official `soft` mode).
    #[default]
    Visibility,
    /// Plain mean of the latent volumes.
    Average,
    /// Elementwise maximum of the latent volumes.
    MaxPool,
    /// MVSNet's variance of the 32-channel features over all views, averaged within the 8 groups;
    /// no pair branch.
    Variance,
}

impl VolumeFusion {
    /// Whether the stage runs the pair branch (reg, reg_pair, pair depth, S).
    pub fn has_pairs(self) -> bool {
        self != VolumeFusion::Variance
    }
    /// Whether the loss has the pair uncertainty term.
    pub fn has_uncertainty_loss(self) -> bool {
        self == VolumeFusion::Visibility
    }
}

/// The arithmetic precision of eval-mode inference (training is always in the variables' kind).
///
/// With [`Precision::Bf16`] the convolutions of the feature net and of the 3D regularisers run in
/// bfloat16 (weights cast per call, BatchNorm folded in float32 first); everything whose rounding
/// moves the depth stays in float32: the features as stored and warped (the homography, its
/// sampling grid and the bilinear sampling), the group correlation (rounded to bfloat16 once, as
/// the regulariser's input), the fused-volume sums, the soft-argmax, the probability maps, the
/// entropy and the uncertainty net.
#[derive(Serialize, Deserialize, Clone, Copy, Debug, PartialEq, Eq, Default)]
#[serde(rename_all = "snake_case")]
pub enum Precision {
    /// float32 everywhere (the official code).
    #[default]
    Fp32,
    /// bfloat16 convolutions, float32 geometry and read-outs.
    Bf16,
}

impl std::str::FromStr for Precision {
    type Err = Error;
    /// `fp32` or `bf16`.
    fn from_str(s: &str) -> Result<Self> {
        crate::config::from_name(s)
            .ok_or_else(|| Error::Msg(format!("precision {s:?}: expected fp32 or bf16")))
    }
}

impl Precision {
    /// The kind of the convolution inputs for eval-mode activations of kind `kind`.
    pub fn conv_kind(self, kind: Kind) -> Kind {
        match self {
            Precision::Fp32 => kind,
            Precision::Bf16 => Kind::BFloat16,
        }
    }
}

/// One cascade stage.
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct StageSpec {
    /// The features used: 1/8, 1/4 or 1/2 of the input resolution (8, 4 or 2).
    pub feature_scale: i64,
    /// Number of depth hypotheses D (even).
    pub depth_num: i64,
    /// Hypothesis spacing in units of the base interval Δ.
    pub interval_scale: f64,
}

impl StageSpec {
    /// `(feature_scale, depth_num, interval_scale)`.
    pub fn new(feature_scale: i64, depth_num: i64, interval_scale: f64) -> Self {
        StageSpec {
            feature_scale,
            depth_num,
            interval_scale,
        }
    }
}

/// The network's hyper-parameters.
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct ModelConfig {
    /// The cascade, coarse to fine (default: the training cascade (8, 32, 4), (4, 16, 2), (2, 8,
    /// 1)).
    pub stages: Vec<StageSpec>,
    /// Fusion of the pair volumes (default: visibility).
    pub fusion: VolumeFusion,
}

impl Default for ModelConfig {
    fn default() -> Self {
        ModelConfig {
            stages: ModelConfig::training_cascade(),
            fusion: VolumeFusion::Visibility,
        }
    }
}

impl ModelConfig {
    /// The paper's training cascade: (8, 32, 4), (4, 16, 2), (2, 8, 1).
    pub fn training_cascade() -> Vec<StageSpec> {
        vec![
            StageSpec::new(8, 32, 4.0),
            StageSpec::new(4, 16, 2.0),
            StageSpec::new(2, 8, 1.0),
        ]
    }
    /// The paper's test cascade: (8, 64, 4), (4, 32, 2), (2, 16, 1).
    pub fn test_cascade() -> Vec<StageSpec> {
        vec![
            StageSpec::new(8, 64, 4.0),
            StageSpec::new(4, 32, 2.0),
            StageSpec::new(2, 16, 1.0),
        ]
    }
    /// The single-stage ablation: one stage on the 1/4 features, `depth_num` hypotheses Δ apart.
    pub fn single_stage(depth_num: i64) -> Vec<StageSpec> {
        vec![StageSpec::new(4, depth_num, 1.0)]
    }

    /// Checks the stage list: at least one stage, scales 8/4/2, even positive D, positive finite
    /// interval scales. The error names the stage (1-based) and field.
    pub fn validate(&self) -> Result<()> {
        validate_stages(&self.stages)
    }
}

fn validate_stages(stages: &[StageSpec]) -> Result<()> {
    if stages.is_empty() {
        return Err(Error::Msg(
            "model.stages: at least one stage is needed".into(),
        ));
    }
    for (i, s) in stages.iter().enumerate() {
        let k = i + 1;
        if feature_index(s.feature_scale).is_none() {
            return Err(Error::Msg(format!(
                "model.stages[{k}].feature_scale = {}: must be 8, 4 or 2",
                s.feature_scale
            )));
        }
        if s.depth_num < 2 || s.depth_num % 2 != 0 {
            return Err(Error::Msg(format!(
                "model.stages[{k}].depth_num = {}: must be even and >= 2 (the 3D UNet halves D)",
                s.depth_num
            )));
        }
        if !(s.interval_scale.is_finite() && s.interval_scale > 0.0) {
            return Err(Error::Msg(format!(
                "model.stages[{k}].interval_scale = {}: must be positive",
                s.interval_scale
            )));
        }
    }
    Ok(())
}

/// FeatExt output index of a feature scale.
fn feature_index(scale: i64) -> Option<usize> {
    match scale {
        8 => Some(0),
        4 => Some(1),
        2 => Some(2),
        _ => None,
    }
}

/// One source view's pair result in a stage.
#[derive(Debug)]
pub struct PairOutput {
    /// Pair depth `[B, 1, h, w]`.
    pub depth: Tensor,
    /// S = log-uncertainty `[B, 1, h, w]`.
    pub log_uncertainty: Tensor,
}

/// One stage's result.
#[derive(Debug)]
pub struct StageOutput {
    /// Depth `[B, 1, h, w]`.
    pub depth: Tensor,
    /// Probability mass within ±2 bins of the expectation `[B, 1, h, w]`.
    pub prob: Tensor,
    /// One per source view, in input order (empty for [`VolumeFusion::Variance`]).
    pub pairs: Vec<PairOutput>,
}

/// The network's result.
#[derive(Debug)]
pub struct ModelOutput {
    /// The three feature maps `[(V+1)*B, 32, H/s, W/s]` for s = 8, 4, 2 (rows: ref batch, then src0
    /// batch, ...), only from [`VisMvsNet::forward_with_features_t`].
    pub features: Option<[Tensor; 3]>,
    /// Per stage, coarse to fine.
    pub stages: Vec<StageOutput>,
    /// The last stage's depth `[B, 1, h, w]`.
    pub depth: Tensor,
    /// Every stage's prob map bilinearly upsampled (align_corners = false) to the last stage's
    /// resolution, `[B, 1, h, w]` each.
    pub probs: Vec<Tensor>,
}

/// Vis-MVSNet: feature extractor, one [`Stage`] per configured stage, and the frozen Sobel filters.
#[derive(Debug)]
pub struct VisMvsNet {
    feat_ext: FeatExt,
    stages: Vec<Stage>,
    _refine: SobelFilters,
    cfg: ModelConfig,
    eval_layout: EvalLayout,
    precision: Precision,
    kernels: Kernels,
}

impl VisMvsNet {
    /// Creates all variables under `p`: `feat_ext`, `stage1..stageN`, `refine.sobel_conv.weight`
    /// (frozen), with the default kernels of `p`'s device ([`Kernels::for_device`]). Panics on an
    /// invalid config (check it with [`ModelConfig::validate`] first).
    pub fn new(p: &nn::Path, cfg: &ModelConfig) -> Self {
        Self::with_kernels(p, cfg, Kernels::for_device(p.device()))
    }

    /// [`VisMvsNet::new`] whose operations run on `kernels`: [`Kernels::Reference`] for libtorch's
    /// operations only (a TorchScript trace, a reference run), [`Kernels::FastCpu`] for the
    /// crate's CPU kernels where they apply.
    pub fn with_kernels(p: &nn::Path, cfg: &ModelConfig, kernels: Kernels) -> Self {
        if let Err(e) = cfg.validate() {
            panic!("invalid model config: {e}");
        }
        VisMvsNet {
            feat_ext: FeatExt::new(&(p / "feat_ext")),
            stages: (1..=cfg.stages.len())
                .map(|k| Stage::new(&(p / format!("stage{k}").as_str())))
                .collect(),
            _refine: SobelFilters::new(&(p / "refine")),
            cfg: cfg.clone(),
            eval_layout: EvalLayout::Auto,
            precision: Precision::Fp32,
            kernels,
        }
    }

    /// Sets the eval-mode activation layout (default [`EvalLayout::Auto`]); the results agree to
    /// float rounding.
    pub fn set_eval_layout(&mut self, layout: EvalLayout) {
        self.eval_layout = layout;
    }

    /// The eval-mode activation layout.
    pub fn eval_layout(&self) -> EvalLayout {
        self.eval_layout
    }

    /// Sets the eval-mode precision (default [`Precision::Fp32`]); training ignores it.
    pub fn set_precision(&mut self, precision: Precision) {
        self.precision = precision;
    }

    /// The kernels the network runs on, chosen when it was built.
    pub fn kernels(&self) -> Kernels {
        self.kernels
    }

    /// The eval-mode precision.
    pub fn precision(&self) -> Precision {
        self.precision
    }

    /// The config the network was built with.
    pub fn config(&self) -> &ModelConfig {
        &self.cfg
    }

    /// Checks that `stages` may run on this network: the same count and feature scales as the
    /// config (depth numbers and interval scales may differ, e.g. the test cascade).
    pub fn check_stages(&self, stages: &[StageSpec]) -> Result<()> {
        validate_stages(stages)?;
        let same = stages.len() == self.cfg.stages.len()
            && stages
                .iter()
                .zip(&self.cfg.stages)
                .all(|(a, b)| a.feature_scale == b.feature_scale);
        if !same {
            return Err(Error::Msg(format!(
                "stages {:?} do not match the network's feature scales {:?}",
                stages.iter().map(|s| s.feature_scale).collect::<Vec<_>>(),
                self.cfg
                    .stages
                    .iter()
                    .map(|s| s.feature_scale)
                    .collect::<Vec<_>>()
            )));
        }
        Ok(())
    }

    /// images `[B, V+1, 3, H, W]` (ref first, the official data loaders normalised, H and W
    /// multiples of 16), cams `[B, V+1, 2, 4, 4]` official layout at input resolution. `stages` may differ from the
    /// config's in depth_num and interval_scale, not in count or feature scales (panics otherwise:
    /// see [`VisMvsNet::check_stages`]).
    pub fn forward_t(
        &self,
        images: &Tensor,
        cams: &Tensor,
        stages: &[StageSpec],
        train: bool,
    ) -> ModelOutput {
        self.run(images.shallow_clone(), cams, stages, train, false)
    }

    /// [`VisMvsNet::forward_t`] that takes the images and lets them go once the feature net has
    /// run: where the caller keeps no other handle on them, their memory is free for the cost
    /// volumes.
    pub fn forward_owned_t(
        &self,
        images: Tensor,
        cams: &Tensor,
        stages: &[StageSpec],
        train: bool,
    ) -> ModelOutput {
        self.run(images, cams, stages, train, false)
    }

    /// [`VisMvsNet::forward_t`] that also returns the feature maps (for parity tests).
    pub fn forward_with_features_t(
        &self,
        images: &Tensor,
        cams: &Tensor,
        stages: &[StageSpec],
        train: bool,
    ) -> ModelOutput {
        self.run(images.shallow_clone(), cams, stages, train, true)
    }

    /// The features of all views, one block per scale: `[(V+1)*B, 32, H/s, W/s]` for s = 8, 4, 2,
    /// rows ref batch, then src0 batch, ... (channels-last in eval mode per the [`EvalLayout`]).
    fn features(&self, images: &Tensor, train: bool) -> [Tensor; 3] {
        let s = images.size();
        let (b, n) = (s[0], s[1]);
        if train {
            // One batch, so that BatchNorm's statistics cover every image as in the official code.
            let all = images.transpose(0, 1).reshape([n * b, s[2], s[3], s[4]]);
            return self.feat_ext.forward_t(&all, true, self.kernels);
        }
        // In eval mode BatchNorm uses running statistics, so one view at a time gives the same
        // result with the feature net's memory independent of the number of views. Each view's
        // maps are copied into one block per scale: a few long-lived allocations instead of three
        // per view scattered between the feature net's temporaries, which would fragment the heap
        // that the cost volumes reuse.
        let cl = self.eval_layout.channels_last_on(images.device());
        let conv_kind = self.precision.conv_kind(images.kind());
        let mut blocks: Option<[Tensor; 3]> = None;
        for v in 0..n {
            let view = images.select(1, v).to_dtype(conv_kind, false, false);
            let view = if cl { channels_last(&view) } else { view };
            let f = self.feat_ext.forward_t(&view, false, self.kernels);
            // The blocks keep the input's kind: the features are warped in float32 whatever
            // the convolutions ran in (copy_ converts).
            let blocks = blocks.get_or_insert_with(|| {
                f.each_ref().map(|t| {
                    let z = t.size();
                    let size = [n * b, z[1], z[2], z[3]];
                    if cl {
                        empty(&size, true, (images.kind(), t.device()))
                    } else {
                        empty_like_sized(t, &size, images.kind())
                    }
                })
            });
            for (block, t) in blocks.iter_mut().zip(&f) {
                block.narrow(0, v * b, b).copy_(t);
            }
        }
        blocks.expect("at least one view")
    }

    fn run(
        &self,
        images: Tensor,
        cams: &Tensor,
        stages: &[StageSpec],
        train: bool,
        keep_features: bool,
    ) -> ModelOutput {
        if let Err(e) = self.check_stages(stages) {
            panic!("{e}");
        }
        let n_views = images.size()[1];
        let feats = self.features(&images, train);
        // The kind of the cost volumes and their regularisers.
        let volume_kind = if train {
            images.kind()
        } else {
            self.precision.conv_kind(images.kind())
        };
        let b = images.size()[0];
        drop(images);
        let features = keep_features.then(|| feats.each_ref().map(|f| f.contiguous()));
        // Each scale's block is dropped after the last stage that uses it.
        let last_use = |i: usize| {
            stages
                .iter()
                .rposition(|s| feature_index(s.feature_scale) == Some(i))
        };
        let mut feats = feats.map(Some);
        let ref_cam = cams.select(1, 0);
        let (d0, base_interval) = geometry::depth_start_interval(&ref_cam);
        let mut outputs: Vec<StageOutput> = Vec::with_capacity(stages.len());
        for (k, (stage, spec)) in self.stages.iter().zip(stages).enumerate() {
            let fi = feature_index(spec.feature_scale).expect("validated");
            let scale = spec.feature_scale as f64;
            let stage_cams = StageCameras {
                ref_k: geometry::scaled_intrinsics(&ref_cam, scale),
                ref_e: ref_cam.select(1, 0),
                src: (1..n_views)
                    .map(|v| {
                        let c = cams.select(1, v);
                        (geometry::scaled_intrinsics(&c, scale), c.select(1, 0))
                    })
                    .collect(),
            };
            let block = feats[fi].as_ref().expect("kept until its last stage");
            let ref_feat = &block.narrow(0, 0, b);
            let size = ref_feat.size();
            let interval = &base_interval * spec.interval_scale;
            let start = match outputs.last() {
                None => d0.shallow_clone(),
                // Centred on the previous depth (detached), asymmetric: −D/2 ... D/2 − 1 bins.
                Some(prev) => {
                    prev.depth
                        .detach()
                        .upsample_bilinear2d([size[2], size[3]], false, None, None)
                        - &interval * (spec.depth_num / 2) as f64
                }
            };
            let hyp = Hypotheses {
                start,
                interval,
                num: spec.depth_num,
            };
            let srcs: Vec<Tensor> = (1..n_views).map(|v| block.narrow(0, v * b, b)).collect();
            outputs.push(stage.forward_t(
                ref_feat,
                &srcs,
                &stage_cams,
                &hyp,
                self.cfg.fusion,
                volume_kind,
                train,
                self.kernels,
            ));
            drop(srcs);
            if last_use(fi) == Some(k) {
                feats[fi] = None;
            }
        }
        let last = outputs.last().expect("at least one stage");
        let size = last.depth.size();
        let probs = outputs
            .iter()
            .map(|o| {
                if o.prob.size() == size {
                    o.prob.shallow_clone()
                } else {
                    o.prob
                        .upsample_bilinear2d([size[2], size[3]], false, None, None)
                }
            })
            .collect();
        ModelOutput {
            features,
            depth: last.depth.shallow_clone(),
            stages: outputs,
            probs,
        }
    }
}
