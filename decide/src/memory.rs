//! Bin memory: what each bin of a cell holds, so that bins keep their meaning from one session to
//! the next (a shift, not a session).
//!
//! [`BinMemory`] keeps, per bin, a bounded sample of the feature vectors placed there (one vector
//! per object: the mean of its views), a count of everything placed since the bin was last
//! emptied, and the ids of its most recent sessions; every change makes a new version (one more).
//! The sample is a reservoir (Algorithm R) of at most [`BinMemory::capacity`] items whose random
//! slot is a pure function of the bin, the count and the memory's seed ([`slot`]), so the
//! memory after a sequence of sessions is the same bit for bit wherever it is recomputed.
//!
//! [`assign_with_memory`] decides a session's objects together with the memory
//! ([`urs_cluster::assign_to_bins`]: constrained agglomerative clustering, each bin's items
//! merged, two bins never merging, a distance threshold for a new kind). A session applied twice
//! ([`BinMemory::apply`] with an id it already holds) changes nothing.

use std::collections::{BTreeMap, BTreeSet, VecDeque};

use serde::{Deserialize, Serialize};
use urs_cluster::{assign_to_bins, Anchor, BinAssignment, ClusterError, ConstrainedConfig};

/// Default [`BinMemory::capacity`]: items remembered per bin.
pub const DEFAULT_MEMORY_SIZE: u32 = 64;
/// Session ids listed per bin (the most recent ones).
pub const SESSIONS_PER_BIN: usize = 64;
/// Session ids remembered as applied, so that a session decided twice is applied once.
pub const APPLIED_MEMORY: usize = 4096;

/// One remembered object.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MemoryItem {
    /// The session it was sorted in.
    pub session: String,
    /// Its object id in that session.
    pub object: u32,
    /// The mean of its views' feature vectors.
    pub values: Vec<f32>,
}

/// What one bin holds.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct BinContents {
    /// Objects placed since the bin was last emptied.
    pub placed: u64,
    /// A reservoir sample of them, at most the memory's capacity.
    pub items: Vec<MemoryItem>,
    /// The ids of the last [`SESSIONS_PER_BIN`] sessions that placed something here, oldest first.
    pub sessions: VecDeque<String>,
}

impl BinContents {
    /// Mean of the remembered items, `None` for an empty bin.
    pub fn centroid(&self) -> Option<Vec<f32>> {
        let first = self.items.first()?;
        let mut sum = vec![0.0f64; first.values.len()];
        for item in &self.items {
            for (s, v) in sum.iter_mut().zip(&item.values) {
                *s += f64::from(*v);
            }
        }
        let n = self.items.len() as f64;
        Some(sum.into_iter().map(|s| (s / n) as f32).collect())
    }
}

/// The bin memory of one cell, one version of it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct BinMemory {
    /// Version: 0 is the empty memory; every applied session and every emptied bin adds one.
    pub version: u64,
    /// Items remembered per bin at most.
    pub capacity: u32,
    /// Seed of the reservoir's slots.
    pub seed: u64,
    /// Model of the remembered features (empty until the first session): features of another
    /// model cannot be compared with them.
    pub model_sha256: String,
    /// One entry per bin.
    pub bins: Vec<BinContents>,
    /// The last [`APPLIED_MEMORY`] sessions applied, oldest first.
    pub applied: VecDeque<String>,
}

/// Why the memory cannot take a session.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum MemoryError {
    /// A placement names a bin the memory does not have.
    #[error("bin {bin} is not one of the memory's {bins} bins")]
    NoSuchBin {
        /// The bin.
        bin: u32,
        /// How many the memory has.
        bins: usize,
    },
    /// The features come from another model than the remembered ones.
    #[error("features of model {found} cannot join a memory of model {expected}")]
    OtherModel {
        /// The memory's model.
        expected: String,
        /// The session's.
        found: String,
    },
    /// The clustering refused its input.
    #[error("clustering: {0}")]
    Clustering(#[source] ClusterError),
}

/// What [`BinMemory::apply`] did.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Applied {
    /// A new version.
    Updated,
    /// The session was already in the memory; nothing changed.
    AlreadyApplied,
}

/// The reservoir slot for the `seen`-th item (0-based) of `bin`: `splitmix64(seed, bin, seen) mod
/// (seen + 1)`; the item replaces that slot when it is below the capacity.
pub fn slot(seed: u64, bin: usize, seen: u64) -> u64 {
    let mut z = seed
        ^ (bin as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15)
        ^ seen.wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^= z >> 31;
    z % (seen + 1)
}

impl BinMemory {
    /// The empty memory (version 0) of `bins` bins.
    pub fn new(bins: usize, capacity: u32, seed: u64) -> Self {
        BinMemory {
            version: 0,
            capacity: capacity.max(1),
            seed,
            model_sha256: String::new(),
            bins: vec![BinContents::default(); bins],
            applied: VecDeque::new(),
        }
    }

    /// Whether `session` was applied (among the last [`APPLIED_MEMORY`]).
    pub fn has_applied(&self, session: &str) -> bool {
        self.applied.iter().any(|s| s == session)
    }

    /// The anchors of the non-empty bins, for [`urs_cluster::assign_to_bins`].
    pub fn anchors(&self) -> Vec<Anchor> {
        self.bins
            .iter()
            .enumerate()
            .filter_map(|(bin, c)| {
                c.centroid().map(|centroid| Anchor {
                    bin,
                    centroid,
                    items: c.items.len(),
                })
            })
            .collect()
    }

    /// Remembers a decided session: `placed` is `(object, bin, views)` for each object. A session
    /// already applied changes nothing ([`Applied::AlreadyApplied`]); otherwise the version goes
    /// up by one.
    pub fn apply(
        &mut self,
        session: &str,
        model_sha256: &str,
        placed: &[(u32, u32, Vec<&[f32]>)],
    ) -> Result<Applied, MemoryError> {
        if self.has_applied(session) {
            return Ok(Applied::AlreadyApplied);
        }
        let empty = self.bins.iter().all(|b| b.items.is_empty());
        if !empty && !self.model_sha256.is_empty() && self.model_sha256 != model_sha256 {
            return Err(MemoryError::OtherModel {
                expected: self.model_sha256.clone(),
                found: model_sha256.to_string(),
            });
        }
        if let Some((_, bin, _)) = placed
            .iter()
            .find(|(_, bin, _)| *bin as usize >= self.bins.len())
        {
            return Err(MemoryError::NoSuchBin {
                bin: *bin,
                bins: self.bins.len(),
            });
        }
        self.model_sha256 = model_sha256.to_string();
        let capacity = self.capacity as usize;
        for (object, bin, views) in placed {
            let b = *bin as usize;
            let contents = &mut self.bins[b];
            let item = MemoryItem {
                session: session.to_string(),
                object: *object,
                values: mean(views),
            };
            let seen = contents.placed;
            if contents.items.len() < capacity {
                contents.items.push(item);
            } else {
                let j = slot(self.seed, b, seen) as usize;
                if j < capacity {
                    contents.items[j] = item;
                }
            }
            contents.placed += 1;
            if contents.sessions.back().map(String::as_str) != Some(session) {
                contents.sessions.push_back(session.to_string());
                while contents.sessions.len() > SESSIONS_PER_BIN {
                    contents.sessions.pop_front();
                }
            }
        }
        self.applied.push_back(session.to_string());
        while self.applied.len() > APPLIED_MEMORY {
            self.applied.pop_front();
        }
        self.version += 1;
        Ok(Applied::Updated)
    }

    /// Forgets what `bin` holds (the operator emptied it), or every bin with `None`: a new version.
    pub fn empty(&mut self, bin: Option<usize>) -> Result<(), MemoryError> {
        match bin {
            Some(b) if b >= self.bins.len() => {
                return Err(MemoryError::NoSuchBin {
                    bin: b as u32,
                    bins: self.bins.len(),
                });
            }
            Some(b) => self.bins[b] = BinContents::default(),
            None => self
                .bins
                .iter_mut()
                .for_each(|c| *c = BinContents::default()),
        }
        self.version += 1;
        Ok(())
    }

    /// Forgets objects of `session` that were remembered and never reached their bin (the arm
    /// rejected them, or gave the session up before them): `unplaced` is `(object, bin)` as the
    /// session's decision gave them. A bin emptied since the session (it no longer lists it)
    /// keeps its count; otherwise each object leaves the bin's count and, when the reservoir kept
    /// it, the reservoir. A new version when anything changed; `false` (no new version) when
    /// nothing did.
    pub fn forget_unplaced(&mut self, session: &str, unplaced: &[(u32, u32)]) -> bool {
        let mut by_bin: BTreeMap<u32, BTreeSet<u32>> = BTreeMap::new();
        for &(object, bin) in unplaced {
            by_bin.entry(bin).or_default().insert(object);
        }
        let mut changed = false;
        for (bin, objects) in by_bin {
            let Some(contents) = self.bins.get_mut(bin as usize) else {
                continue;
            };
            if !contents.sessions.iter().any(|s| s == session) {
                continue;
            }
            contents
                .items
                .retain(|item| !(item.session == session && objects.contains(&item.object)));
            contents.placed = contents.placed.saturating_sub(objects.len() as u64);
            changed = true;
        }
        if changed {
            self.version += 1;
        }
        changed
    }

    /// Remembered items over all bins (bounded by bins x capacity).
    pub fn items(&self) -> usize {
        self.bins.iter().map(|b| b.items.len()).sum()
    }
}

fn mean(views: &[&[f32]]) -> Vec<f32> {
    let Some(first) = views.first() else {
        return Vec::new();
    };
    let mut sum = vec![0.0f64; first.len()];
    for v in views {
        for (s, x) in sum.iter_mut().zip(v.iter()) {
            *s += f64::from(*x);
        }
    }
    let n = views.len() as f64;
    sum.into_iter().map(|s| (s / n) as f32).collect()
}

/// Decides a session's objects (each its views' features) together with `memory`: the bins of
/// [`urs_cluster::assign_to_bins`] over the memory's anchors, into the memory's bins.
pub fn assign_with_memory(
    objects: &[Vec<&[f32]>],
    memory: &BinMemory,
    cfg: &ConstrainedConfig,
) -> Result<BinAssignment, MemoryError> {
    assign_to_bins(objects, &memory.anchors(), memory.bins.len(), cfg)
        .map_err(MemoryError::Clustering)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn obj(x: f32, y: f32) -> Vec<f32> {
        vec![x, y]
    }

    const CFG: ConstrainedConfig = ConstrainedConfig {
        partitions: 1,
        seed: 0,
        new_kind_distance: 0.5,
    };

    fn sort(memory: &mut BinMemory, session: &str, objs: &[Vec<f32>]) -> Vec<usize> {
        let objects: Vec<Vec<&[f32]>> = objs.iter().map(|o| vec![o.as_slice()]).collect();
        let r = assign_with_memory(&objects, memory, &CFG).unwrap();
        let placed: Vec<(u32, u32, Vec<&[f32]>)> = objects
            .iter()
            .enumerate()
            .map(|(i, v)| (i as u32, r.bins[i] as u32, v.clone()))
            .collect();
        assert_eq!(
            memory.apply(session, "m", &placed).unwrap(),
            Applied::Updated
        );
        r.bins
    }

    #[test]
    fn bins_keep_their_meaning_across_sessions() {
        let mut m = BinMemory::new(3, 8, 1);
        let a = obj(0.0, 0.0);
        let b = obj(3.0, 0.0);
        let c = obj(0.0, 3.0);
        // First session: kinds a and b only; the third bin stays empty.
        let first = sort(&mut m, "s1", &[a.clone(), b.clone(), a.clone()]);
        assert_eq!(first, vec![0, 1, 0]);
        // Second: b first, then a new kind c, which takes the empty bin.
        let second = sort(&mut m, "s2", &[b.clone(), c.clone(), a.clone()]);
        assert_eq!(second, vec![1, 2, 0]);
        assert_eq!(m.version, 2);
        assert_eq!(m.bins[0].placed, 3);
        assert_eq!(
            m.bins[0].sessions,
            VecDeque::from(["s1".to_string(), "s2".into()])
        );
    }

    #[test]
    fn applied_once_bounded_and_deterministic() {
        let mut m = BinMemory::new(2, 4, 9);
        for s in 0..50 {
            let objs: Vec<Vec<f32>> = (0..6)
                .map(|i| obj((i % 2) as f32 * 4.0, i as f32 * 0.01))
                .collect();
            sort(&mut m, &format!("s{s}"), &objs);
        }
        assert_eq!(m.version, 50);
        assert!(m.bins.iter().all(|b| b.items.len() == 4 && b.placed == 150));
        assert!(m.bins.iter().all(|b| b.sessions.len() <= SESSIONS_PER_BIN));
        let before = m.clone();
        let v = obj(0.0, 0.0);
        assert_eq!(
            m.apply("s7", "m", &[(0, 0, vec![v.as_slice()])]).unwrap(),
            Applied::AlreadyApplied
        );
        assert_eq!(m, before);
        // The same sequence again gives the same memory, bit for bit.
        let mut again = BinMemory::new(2, 4, 9);
        for s in 0..50 {
            let objs: Vec<Vec<f32>> = (0..6)
                .map(|i| obj((i % 2) as f32 * 4.0, i as f32 * 0.01))
                .collect();
            sort(&mut again, &format!("s{s}"), &objs);
        }
        assert_eq!(again, m);
    }

    /// A shift of 1000 sessions: the memory stays within bins x capacity items, its version counts
    /// every session, each bin's count every object placed there.
    #[test]
    fn a_thousand_sessions_stay_bounded() {
        let k = 7;
        let mut m = BinMemory::new(k, 16, 3);
        let kinds: Vec<Vec<f32>> = (0..k)
            .map(|c| {
                (0..64)
                    .map(|d| if d % k == c { 1.0 } else { 0.0 })
                    .collect()
            })
            .collect();
        for s in 0..1000u32 {
            let objs: Vec<Vec<f32>> = (0..7)
                .map(|i| {
                    let mut v = kinds[((s * 7 + i * 3) % k as u32) as usize].clone();
                    v[(i as usize * 5) % 64] += 0.01 * (s % 10) as f32;
                    v
                })
                .collect();
            sort(&mut m, &format!("s{s}"), &objs);
        }
        assert_eq!(m.version, 1000);
        assert!(m.items() <= k * 16);
        assert_eq!(m.bins.iter().map(|b| b.placed).sum::<u64>(), 7000);
        assert!(m.applied.len() <= APPLIED_MEMORY);
        assert!(m.bins.iter().all(|b| b.sessions.len() <= SESSIONS_PER_BIN));
        // Every kind kept its own bin all shift long.
        assert!(m.bins.iter().all(|b| b.placed == 1000));
    }

    #[test]
    fn emptied_bin_is_forgotten_and_refilled_by_a_new_kind() {
        let mut m = BinMemory::new(2, 8, 0);
        sort(&mut m, "s1", &[obj(0.0, 0.0), obj(3.0, 3.0)]);
        m.empty(Some(1)).unwrap();
        assert_eq!(m.version, 2);
        assert!(m.bins[1].items.is_empty() && m.bins[1].placed == 0);
        assert!(m.empty(Some(2)).is_err());
        // A third kind now takes bin 1.
        assert_eq!(
            sort(&mut m, "s2", &[obj(-3.0, 3.0), obj(0.0, 0.1)]),
            vec![1, 0]
        );
        m.empty(None).unwrap();
        assert_eq!(m.items(), 0);
    }

    #[test]
    fn other_model_and_bad_bin_refused() {
        let mut m = BinMemory::new(2, 8, 0);
        sort(&mut m, "s1", &[obj(0.0, 0.0)]);
        let v = obj(0.0, 0.0);
        assert!(matches!(
            m.apply("s2", "other", &[(0, 0, vec![v.as_slice()])]),
            Err(MemoryError::OtherModel { .. })
        ));
        assert!(matches!(
            m.apply("s3", "m", &[(0, 5, vec![v.as_slice()])]),
            Err(MemoryError::NoSuchBin { bin: 5, .. })
        ));
        assert_eq!(m.version, 1);
    }
}
