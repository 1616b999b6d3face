//! Which reference views a run computes, and the datasets that load them: the view list (config
//! or pair file, then the shard), sources that cannot be read, views already complete, and one
//! dataset per resize.
use std::collections::hash_map::Entry;
use std::collections::{BTreeSet, HashMap};
use std::path::{Path, PathBuf};

use rayon::prelude::*;

use super::{FailedView, InferConfig, OutputNames, SizePlan, SIZE_MULTIPLE};
use crate::data::{MvsDataset, Resize, Sample, Size};
use crate::io::{PairEntry, PairList};
use crate::{Error, Result};

/// The scene as its pair file lists it, at the files' own size.
pub(super) struct Scene {
    /// The dataset of every listed view (no resizing).
    pub probe: MvsDataset,
    /// Dataset index of each reference view id.
    pub index_of: HashMap<usize, usize>,
}

impl Scene {
    /// Reads the scene's pair file and view list.
    pub fn open(cfg: &InferConfig) -> Result<Self> {
        let probe = MvsDataset::new(cfg.dataset_config(Resize::Keep, None)).map_err(|e| {
            match crate::data::Layout::guess(&cfg.data) {
                Some((l, marker)) if l != cfg.layout => Error::Msg(format!(
                    "{e}; {} looks like the {} layout (it has {marker}): add --layout {}",
                    cfg.data.display(),
                    l.name(),
                    l.name()
                )),
                _ => e,
            }
        })?;
        let index_of = probe
            .items()
            .iter()
            .enumerate()
            .map(|(i, it)| (it.ref_id, i))
            .collect();
        Ok(Scene { probe, index_of })
    }

    /// The pair file's records.
    fn pairs(&self) -> &PairList {
        &self.probe.scenes()[0].pairs
    }

    /// The reference views of this run (the config's list without repeats, or every listed
    /// view; then the shard's part), and the requested ids the pair file does not list.
    pub fn select(&self, cfg: &InferConfig) -> (Vec<usize>, Vec<FailedView>) {
        let listed: Vec<usize> = match &cfg.views {
            Some(v) => {
                let mut seen = BTreeSet::new();
                v.iter().copied().filter(|id| seen.insert(*id)).collect()
            }
            None => self.probe.items().iter().map(|it| it.ref_id).collect(),
        };
        let pair_path = &self.probe.scenes()[0].pair_path;
        let (mut selected, mut unlisted) = (Vec::new(), Vec::new());
        for (pos, &id) in listed.iter().enumerate() {
            if cfg.shard.is_some_and(|s| pos % s.count != s.index) {
                continue;
            }
            if self.index_of.contains_key(&id) {
                selected.push(id);
            } else {
                unlisted.push(FailedView {
                    view: id,
                    reason: format!("view {id} has no record in {}", pair_path.display()),
                });
            }
        }
        (selected, unlisted)
    }

    /// Views among those `selected` use (as reference or source) whose image does not decode or
    /// whose camera does not parse or is unusable, with the reason.
    pub fn unreadable_views(&self, selected: &[usize]) -> HashMap<usize, String> {
        let wanted: BTreeSet<usize> = selected
            .iter()
            .flat_map(|id| {
                let e = &self.pairs().entries[self.index_of[id]];
                std::iter::once(e.ref_id).chain(e.sources.iter().map(|s| s.0))
            })
            .collect();
        let ds = &self.probe;
        let item = ds.items()[0];
        let ids: Vec<usize> = wanted.into_iter().collect();
        ids.par_iter()
            .filter_map(|&id| {
                let check = || -> Result<()> {
                    let f = ds.view_files(item.scene, item.light, id)?;
                    let (cam, _) = crate::io::cam::read_cam(&f.cam)?;
                    let finite = cam.extrinsic.iter().flatten().all(|x| x.is_finite())
                        && cam.intrinsic.iter().flatten().all(|x| x.is_finite());
                    if !finite || !cam.intrinsic_is_invertible() {
                        return Err(Error::invalid(
                            &f.cam,
                            "camera is not finite or not invertible",
                        ));
                    }
                    crate::io::image::read_rgb(&f.image)?;
                    Ok(())
                };
                check().err().map(|e| (id, e.to_string()))
            })
            .collect()
    }

    /// Writes `<out>/.pair.readable.txt`: the pair file without the `unreadable` views among the
    /// sources (so the next ones in each list take their place). Returns its path.
    pub fn write_readable_pairs(
        &self,
        out: &Path,
        unreadable: &HashMap<usize, String>,
    ) -> Result<PathBuf> {
        let filtered = PairList {
            entries: self
                .pairs()
                .entries
                .iter()
                .map(|e| PairEntry {
                    ref_id: e.ref_id,
                    sources: e
                        .sources
                        .iter()
                        .copied()
                        .filter(|s| !unreadable.contains_key(&s.0))
                        .collect(),
                })
                .collect(),
        };
        let p = out.join(".pair.readable.txt");
        crate::io::pair::write_pair(&p, &filtered)?;
        Ok(p)
    }
}

/// One dataset per resize: `Cover` depends on each reference image's size.
pub(super) struct Datasets<'a> {
    cfg: &'a InferConfig,
    pairs: Option<PathBuf>,
    /// The dataset of `Fit` (all views), or of `Keep` (for listing files and sources).
    base: MvsDataset,
    by_size: HashMap<(usize, usize), MvsDataset>,
}

impl<'a> Datasets<'a> {
    /// The datasets of `cfg`, reading the pair file `pairs` instead of the scene's when given.
    pub fn new(cfg: &'a InferConfig, pairs: Option<PathBuf>) -> Result<Self> {
        let (resize, crop) = match cfg.size_plan() {
            SizePlan::Fit { max_dim, pad } => (
                Resize::FitMultiple {
                    max_dim,
                    multiple: SIZE_MULTIPLE,
                    pad,
                },
                None,
            ),
            SizePlan::Cover(_) => (Resize::Keep, None),
        };
        let base = Self::make(cfg, &pairs, resize, crop)?;
        Ok(Datasets {
            cfg,
            pairs,
            base,
            by_size: HashMap::new(),
        })
    }

    fn make(
        cfg: &InferConfig,
        pairs: &Option<PathBuf>,
        resize: Resize,
        crop: Option<Size>,
    ) -> Result<MvsDataset> {
        let mut d = cfg.dataset_config(resize, crop);
        if let (Some(p), Some(paths)) = (pairs, d.paths.as_mut()) {
            paths.pair = p.display().to_string();
        }
        MvsDataset::new(d)
    }

    /// The views of `selected` still to compute, as (view id, dataset index), and the ids of
    /// those complete already (every file the settings ask for exists).
    pub fn to_compute(
        &self,
        selected: &[usize],
        index_of: &HashMap<usize, usize>,
        names: &OutputNames,
    ) -> (Vec<(usize, usize)>, Vec<usize>) {
        let mut todo = Vec::new();
        let mut complete = Vec::new();
        for &id in selected {
            let index = index_of[&id];
            let done = match self.base.sources(index, None) {
                Ok((srcs, _)) => names
                    .required(self.cfg, id, &srcs)
                    .iter()
                    .all(|p| p.is_file()),
                Err(_) => false,
            };
            if done {
                complete.push(id);
            } else {
                todo.push((id, index));
            }
        }
        (todo, complete)
    }

    /// Sample `index`, resized by the size plan.
    pub fn get(&mut self, index: usize) -> Result<Sample> {
        let SizePlan::Cover(target) = self.cfg.size_plan() else {
            return self.base.get(index);
        };
        let image = self.base.files(index)?.image;
        let (w, h) = crate::io::image::dimensions(&image)?;
        let (w, h) = (w as usize, h as usize);
        let ds = match self.by_size.entry((w, h)) {
            Entry::Occupied(e) => e.into_mut(),
            Entry::Vacant(e) => {
                let resized = cover(Size::new(w, h), target);
                let resize = Resize::Fixed {
                    width: resized.width,
                    height: resized.height,
                };
                e.insert(Self::make(self.cfg, &self.pairs, resize, Some(target))?)
            }
        };
        ds.get(index)
    }
}

/// The smallest aspect-preserving size of `from` that covers `to`.
pub fn cover(from: Size, to: Size) -> Size {
    let s = (to.width as f64 / from.width as f64).max(to.height as f64 / from.height as f64);
    Size::new(
        ((from.width as f64 * s).round() as usize).max(to.width),
        ((from.height as f64 * s).round() as usize).max(to.height),
    )
}
