//! Depth maps between passes: spilled to raw files in a scratch folder and read back through a
//! small LRU cache, so memory holds only the views in flight, never the whole scene.
use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};

use crate::io::Map;
use crate::{Error, Result};

/// Per-pass depth maps of every view, on disk, with an in-memory LRU cache.
pub struct DepthStore {
    dir: PathBuf,
    capacity: usize,
    cache: Mutex<Lru>,
}

/// `(pass, view)` -> (last use, depth).
type Entries = HashMap<(usize, usize), (u64, Arc<Map>)>;

struct Lru {
    tick: u64,
    entries: Entries,
}

impl DepthStore {
    /// A store in `dir` (which must exist) caching up to `capacity` maps.
    pub fn new(dir: &Path, capacity: usize) -> Self {
        DepthStore {
            dir: dir.to_path_buf(),
            capacity: capacity.max(1),
            cache: Mutex::new(Lru {
                tick: 0,
                entries: HashMap::new(),
            }),
        }
    }

    fn path(&self, pass: usize, view: usize) -> PathBuf {
        self.dir.join(format!("pass{pass}_{view:08}.f32"))
    }

    /// Stores the depth of `view` after `pass`: width and height (u64), then the row-major
    /// values, little-endian. Scratch files need no atomic rename: they are private to this run
    /// and read only after the pass that writes them has finished. Not cached: the cache serves
    /// the pass being read, which writes would only evict.
    pub fn put(&self, pass: usize, view: usize, depth: &Map) -> Result<()> {
        let path = self.path(pass, view);
        let mut bytes = vec![0u8; 16 + 4 * depth.len()];
        bytes[..8].copy_from_slice(&(depth.width() as u64).to_le_bytes());
        bytes[8..16].copy_from_slice(&(depth.height() as u64).to_le_bytes());
        // Fixed-size chunks: a vectorised copy instead of a growing Vec per value.
        for (b, v) in bytes[16..].chunks_exact_mut(4).zip(depth.as_slice()) {
            b.copy_from_slice(&v.to_le_bytes());
        }
        std::fs::write(&path, bytes).map_err(|e| Error::io(&path, e))
    }

    /// The depth of `view` after `pass`.
    pub fn get(&self, pass: usize, view: usize) -> Result<Arc<Map>> {
        {
            let mut lru = self.lock();
            lru.tick += 1;
            let tick = lru.tick;
            if let Some(entry) = lru.entries.get_mut(&(pass, view)) {
                entry.0 = tick;
                return Ok(entry.1.clone());
            }
        }
        let path = self.path(pass, view);
        let bytes = std::fs::read(&path).map_err(|e| Error::io(&path, e))?;
        let size = |k: usize| {
            let b = bytes.get(8 * k..8 * k + 8)?;
            usize::try_from(u64::from_le_bytes(b.try_into().ok()?)).ok()
        };
        let (Some(width), Some(height)) = (size(0), size(1)) else {
            return Err(Error::format(
                &path,
                0,
                "a scratch depth map without its size",
            ));
        };
        let values = &bytes[16..];
        if Some(values.len()) != width.checked_mul(height).and_then(|n| n.checked_mul(4)) {
            return Err(Error::format(&path, 16, "a truncated scratch depth map"));
        }
        let depth: Vec<f32> = values
            .chunks_exact(4)
            .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
            .collect();
        let depth = Arc::new(Map::from_vec(width, height, depth));
        self.insert((pass, view), depth.clone());
        Ok(depth)
    }

    /// Drops the files and cache entries of `pass` (no longer needed once the next pass is done).
    pub fn drop_pass(&self, pass: usize, views: impl Iterator<Item = usize>) {
        self.lock().entries.retain(|k, _| k.0 != pass);
        for v in views {
            let _ = std::fs::remove_file(self.path(pass, v));
        }
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, Lru> {
        // A poisoned lock only means another worker panicked; the cache itself stays valid.
        self.cache.lock().unwrap_or_else(|p| p.into_inner())
    }

    fn insert(&self, key: (usize, usize), value: Arc<Map>) {
        let mut lru = self.lock();
        lru.tick += 1;
        let tick = lru.tick;
        lru.entries.insert(key, (tick, value));
        while lru.entries.len() > self.capacity {
            let oldest = lru
                .entries
                .iter()
                .min_by_key(|(_, (t, _))| *t)
                .map(|(k, _)| *k);
            match oldest {
                Some(k) => lru.entries.remove(&k),
                None => break,
            };
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trip_and_eviction() {
        let dir = tempfile::tempdir().unwrap();
        let store = DepthStore::new(dir.path(), 2);
        let map = |v: usize| Map::from_vec(3, 2, vec![v as f32, 0.5, -1.0, 0.0, 1.0, 2.0]);
        for v in 0..4 {
            store.put(0, v, &map(v)).unwrap();
        }
        for v in 0..4 {
            assert_eq!(*store.get(0, v).unwrap(), map(v));
        }
        assert_eq!(store.lock().entries.len(), 2);
        store.drop_pass(0, 0..4);
        assert!(store.get(0, 1).is_err());
    }
}
