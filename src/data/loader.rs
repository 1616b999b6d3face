//! Batches on worker threads. The order (shuffled per epoch from the seed) and the content
//! (augmentation drawn from seed, epoch and sample index) do not depend on thread timing: workers
//! load samples ahead, and the consumer takes them back in order.
use std::collections::BTreeMap;
use std::sync::mpsc;
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;

use rand::seq::SliceRandom;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use tch::{Device, Tensor};

use super::dataset::{MvsDataset, Sample, SampleMeta};
use crate::{Error, Result};

/// Where a loader is: the epoch, and the place in that epoch's sample order where the next batch
/// starts. Save it with a checkpoint; [`Loader::resume_at`] continues exactly there.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
pub struct Position {
    /// Epoch (0-based).
    pub epoch: u64,
    /// Samples of this epoch's order already consumed.
    pub index: usize,
}

/// A batch in the model's layout.
#[derive(Debug)]
pub struct Batch {
    /// (scene, reference view id) per item.
    pub ref_ids: Vec<(String, usize)>,
    /// `[B, V+1, 3, H, W]`, reference first.
    pub images: Tensor,
    /// `[B, V+1, 2, 4, 4]`, the official camera layout.
    pub cams: Tensor,
    /// `[B, 1, H, W]`, when every item has GT.
    pub gt: Option<Tensor>,
    /// `[B, V, 1, H, W]`, 1 = visible, when every item's scene has masks.
    pub occlusion: Option<Tensor>,
    /// Per item: cameras, source ids, resize and crop.
    pub meta: Vec<SampleMeta>,
}

impl Batch {
    /// Stacks samples; they must agree in size and number of sources.
    pub fn from_samples(samples: Vec<Sample>) -> Result<Batch> {
        let first = samples
            .first()
            .ok_or_else(|| Error::Msg("an empty batch".into()))?;
        let shape = first.images.size();
        if let Some(s) = samples.iter().find(|s| s.images.size() != shape) {
            return Err(Error::Msg(format!(
                "cannot batch {} view {} ({:?}) with {} view {} ({:?}): sizes or source counts \
                 differ; use batch size 1",
                s.meta.scene,
                s.meta.ref_id,
                s.images.size(),
                first.meta.scene,
                first.meta.ref_id,
                shape
            )));
        }
        let stack_all = |get: &dyn Fn(&Sample) -> Option<&Tensor>| -> Option<Tensor> {
            let v: Option<Vec<&Tensor>> = samples.iter().map(get).collect();
            v.map(|v| Tensor::stack(&v, 0))
        };
        let gt = stack_all(&|s| s.gt.as_ref());
        let occlusion = stack_all(&|s| s.occlusion.as_ref());
        let images = Tensor::stack(&samples.iter().map(|s| &s.images).collect::<Vec<_>>(), 0);
        let cams = Tensor::stack(&samples.iter().map(|s| &s.cams).collect::<Vec<_>>(), 0);
        let meta: Vec<SampleMeta> = samples.into_iter().map(|s| s.meta).collect();
        Ok(Batch {
            ref_ids: meta.iter().map(|m| (m.scene.clone(), m.ref_id)).collect(),
            images,
            cams,
            gt,
            occlusion,
            meta,
        })
    }

    /// Items in the batch.
    pub fn len(&self) -> usize {
        self.ref_ids.len()
    }
    /// Whether it has none (never, for a loader's batch).
    pub fn is_empty(&self) -> bool {
        self.ref_ids.is_empty()
    }
    /// Source views per item.
    pub fn num_sources(&self) -> usize {
        self.images.size()[1] as usize - 1
    }
    /// `[B, 3, H, W]`.
    pub fn ref_image(&self) -> Tensor {
        self.images.select(1, 0)
    }
    /// `[B, V, 3, H, W]`.
    pub fn source_images(&self) -> Tensor {
        self.images.narrow(1, 1, self.num_sources() as i64)
    }
    /// `[B, 2, 4, 4]`.
    pub fn ref_cam(&self) -> Tensor {
        self.cams.select(1, 0)
    }
    /// `[B, V, 2, 4, 4]`.
    pub fn source_cams(&self) -> Tensor {
        self.cams.narrow(1, 1, self.num_sources() as i64)
    }
    /// The tensors moved to `device`.
    pub fn to_device(&self, device: Device) -> Batch {
        Batch {
            ref_ids: self.ref_ids.clone(),
            images: self.images.to_device(device),
            cams: self.cams.to_device(device),
            gt: self.gt.as_ref().map(|t| t.to_device(device)),
            occlusion: self.occlusion.as_ref().map(|t| t.to_device(device)),
            meta: self.meta.clone(),
        }
    }
}

/// A sample left out by `skip_invalid`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Skipped {
    /// Epoch it was met in.
    pub epoch: u64,
    /// Scene name.
    pub scene: String,
    /// Reference view id.
    pub ref_id: usize,
    /// The error, with the file it names.
    pub error: String,
}

type SkipHook = Box<dyn FnMut(&Skipped) + Send>;
type Job = (u64, usize, usize); // (epoch, position in the epoch order, dataset index)
type Done = (usize, Result<Sample>);

/// Worker threads and the samples they have loaded ahead.
struct Pool {
    jobs: Option<mpsc::Sender<Job>>,
    results: mpsc::Receiver<Done>,
    handles: Vec<JoinHandle<()>>,
    in_flight: usize,
    /// The epoch and the next position to hand out / to give back.
    epoch: u64,
    submitted: usize,
    next: usize,
    ready: BTreeMap<usize, Result<Sample>>,
}

impl Drop for Pool {
    fn drop(&mut self) {
        self.jobs.take();
        for h in self.handles.drain(..) {
            let _ = h.join();
        }
    }
}

/// Iterates batches of an [`MvsDataset`] in a seeded order, loading ahead on worker threads.
pub struct Loader {
    dataset: Arc<MvsDataset>,
    batch_size: usize,
    shuffle: bool,
    seed: u64,
    workers: usize,
    drop_last: bool,
    prefetch: usize,
    end_epoch: Option<u64>,
    pos: Position,
    order: Option<(u64, Arc<Vec<usize>>)>,
    pool: Option<Pool>,
    skipped: Vec<Skipped>,
    on_skip: SkipHook,
    emitted_this_epoch: bool,
    failed: bool,
}

impl Loader {
    /// A loader over one epoch (see [`Loader::epochs`]) from position (0, 0). `workers` = 0 loads
    /// on the calling thread. `drop_last` drops an epoch's last, incomplete batch.
    pub fn new(
        dataset: Arc<MvsDataset>,
        batch_size: usize,
        shuffle: bool,
        seed: u64,
        workers: usize,
        drop_last: bool,
    ) -> Self {
        let batch_size = batch_size.max(1);
        Loader {
            dataset,
            batch_size,
            shuffle,
            seed,
            workers,
            drop_last,
            prefetch: 2 * batch_size.max(workers).max(1),
            end_epoch: Some(1),
            pos: Position::default(),
            order: None,
            pool: None,
            skipped: Vec::new(),
            // The library never prints: skipped samples are kept in `skipped_samples`, and a
            // caller that wants to report them as they happen sets `on_skip`.
            on_skip: Box::new(|_: &Skipped| {}),
            emitted_this_epoch: false,
            failed: false,
        }
    }

    /// Stops before epoch `n` (absolute); `None` runs forever (training counts its own steps).
    pub fn epochs(mut self, n: Option<u64>) -> Self {
        self.end_epoch = n;
        self
    }

    /// How many samples the workers may load ahead (default 2 x max(batch size, workers)).
    pub fn prefetch(mut self, samples: usize) -> Self {
        self.prefetch = samples.max(1);
        self
    }

    /// Called for each skipped sample as it is skipped (by default nothing is done; every skip is
    /// also kept in [`Loader::skipped_samples`]).
    pub fn on_skip(mut self, hook: impl FnMut(&Skipped) + Send + 'static) -> Self {
        self.on_skip = Box::new(hook);
        self
    }

    /// The dataset.
    pub fn dataset(&self) -> &Arc<MvsDataset> {
        &self.dataset
    }

    /// Where the next batch starts.
    pub fn position(&self) -> Position {
        self.pos
    }

    /// Continues at `position` (from [`Loader::position`]): the next batch is the one that came
    /// after it originally.
    pub fn resume_at(&mut self, position: Position) {
        self.pos = position;
        self.emitted_this_epoch = position.index > 0;
        self.failed = false;
    }

    /// Batches per epoch when no sample is skipped.
    pub fn batches_per_epoch(&self) -> usize {
        let n = self.dataset.len();
        if self.drop_last {
            n / self.batch_size
        } else {
            n.div_ceil(self.batch_size)
        }
    }

    /// How many samples `skip_invalid` has skipped so far.
    pub fn skipped(&self) -> usize {
        self.skipped.len()
    }

    /// The skipped samples, with their errors (for a summary at the end).
    pub fn skipped_samples(&self) -> &[Skipped] {
        &self.skipped
    }

    /// The sample order of `epoch`: 0..n, shuffled from (seed, epoch) when `shuffle`.
    pub fn order(&self, epoch: u64) -> Vec<usize> {
        let mut v: Vec<usize> = (0..self.dataset.len()).collect();
        if self.shuffle {
            let mut key = [0u8; 32];
            key[..8].copy_from_slice(&self.seed.to_le_bytes());
            key[8..16].copy_from_slice(&epoch.to_le_bytes());
            key[24..].copy_from_slice(b"shuffle!");
            v.shuffle(&mut ChaCha8Rng::from_seed(key));
        }
        v
    }

    fn order_of(&mut self, epoch: u64) -> Arc<Vec<usize>> {
        match &self.order {
            Some((e, o)) if *e == epoch => o.clone(),
            _ => {
                let o = Arc::new(self.order(epoch));
                self.order = Some((epoch, o.clone()));
                o
            }
        }
    }

    /// The sample at `pos` of `epoch`'s order, from the workers (in order) or loaded here.
    fn fetch(&mut self, epoch: u64, pos: usize, order: &[usize]) -> Result<Sample> {
        if self.workers == 0 {
            return self.dataset.get_seeded(order[pos], self.seed, epoch);
        }
        let pool = self.pool.get_or_insert_with(|| {
            spawn_pool(self.dataset.clone(), self.seed, self.workers, epoch, pos)
        });
        if pool.epoch != epoch || pool.next != pos {
            // A jump (resume or a new epoch): let the loads in flight finish and forget them.
            while pool.in_flight > 0 {
                let _ = pool.results.recv();
                pool.in_flight -= 1;
            }
            pool.ready.clear();
            pool.epoch = epoch;
            pool.submitted = pos;
            pool.next = pos;
        }
        loop {
            while pool.in_flight + pool.ready.len() < self.prefetch && pool.submitted < order.len()
            {
                let job = (epoch, pool.submitted, order[pool.submitted]);
                if let Some(tx) = &pool.jobs {
                    if tx.send(job).is_err() {
                        return Err(Error::Msg("data loader workers stopped".into()));
                    }
                }
                pool.submitted += 1;
                pool.in_flight += 1;
            }
            if let Some(r) = pool.ready.remove(&pos) {
                pool.next = pos + 1;
                return r;
            }
            match pool.results.recv() {
                Ok((p, r)) => {
                    pool.in_flight -= 1;
                    pool.ready.insert(p, r);
                }
                Err(_) => return Err(Error::Msg("data loader workers stopped".into())),
            }
        }
    }

    fn skip(&mut self, epoch: u64, index: usize, e: &Error) {
        let it = self.dataset.items()[index];
        let s = Skipped {
            epoch,
            scene: self.dataset.scenes()[it.scene].name.clone(),
            ref_id: it.ref_id,
            error: e.to_string(),
        };
        (self.on_skip)(&s);
        self.skipped.push(s);
    }
}

fn spawn_pool(dataset: Arc<MvsDataset>, seed: u64, workers: usize, epoch: u64, pos: usize) -> Pool {
    let (job_tx, job_rx) = mpsc::channel::<Job>();
    let (done_tx, done_rx) = mpsc::channel::<Done>();
    let job_rx = Arc::new(Mutex::new(job_rx));
    let handles = (0..workers)
        .map(|_| {
            let (ds, jobs, done) = (dataset.clone(), job_rx.clone(), done_tx.clone());
            std::thread::spawn(move || loop {
                let job = match jobs.lock() {
                    Ok(rx) => rx.recv(),
                    Err(_) => return,
                };
                let Ok((epoch, p, index)) = job else { return };
                // A panic in a tensor op must not leave the consumer waiting forever.
                let r = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
                    ds.get_seeded(index, seed, epoch)
                }))
                .unwrap_or_else(|_| {
                    Err(Error::Msg(format!(
                        "loading sample {index} panicked (see the message above)"
                    )))
                });
                if done.send((p, r)).is_err() {
                    return;
                }
            })
        })
        .collect();
    Pool {
        jobs: Some(job_tx),
        results: done_rx,
        handles,
        in_flight: 0,
        epoch,
        submitted: pos,
        next: pos,
        ready: BTreeMap::new(),
    }
}

impl Iterator for Loader {
    type Item = Result<Batch>;

    fn next(&mut self) -> Option<Result<Batch>> {
        if self.failed {
            return None;
        }
        let skip_invalid = self.dataset.config().skip_invalid;
        loop {
            if self.end_epoch.is_some_and(|end| self.pos.epoch >= end) {
                return None;
            }
            let epoch = self.pos.epoch;
            let order = self.order_of(epoch);
            let mut samples = Vec::with_capacity(self.batch_size);
            while samples.len() < self.batch_size && self.pos.index < order.len() {
                let at = self.pos.index;
                let r = self.fetch(epoch, at, &order);
                self.pos.index += 1;
                match r {
                    Ok(s) => samples.push(s),
                    Err(e) if skip_invalid => self.skip(epoch, order[at], &e),
                    Err(e) => return Some(Err(e)),
                }
            }
            if samples.len() == self.batch_size || (!self.drop_last && !samples.is_empty()) {
                self.emitted_this_epoch = true;
                return Some(Batch::from_samples(samples));
            }
            // The epoch is over.
            if order.is_empty() {
                return None;
            }
            if !self.emitted_this_epoch {
                self.failed = true;
                return Some(Err(Error::Msg(format!(
                    "epoch {epoch} gave no batch: {} samples, batch size {}, drop_last {}, \
                     {} skipped so far",
                    order.len(),
                    self.batch_size,
                    self.drop_last,
                    self.skipped.len()
                ))));
            }
            self.pos = Position {
                epoch: epoch + 1,
                index: 0,
            };
            self.emitted_this_epoch = false;
        }
    }
}
