//! Hierarchical navigable small world graph (Malkov & Yashunin 2018), built as FAISS's
//! `IndexHNSWFlat` builds it: levels drawn with `mL = 1/ln M`, `M` links on upper levels and
//! `2M` on level 0, neighbours chosen with the diversity heuristic, `efConstruction = 40`,
//! nodes inserted highest level first and in parallel within a level under node locks.
//!
//! Written here rather than taken from a crate so that the graph lives in our file format,
//! shares the SIMD distances and the metric handling of the other indexes, and supports
//! adding nodes to a loaded graph. Links are `AtomicU32` so that concurrent insertions read
//! lists other threads are editing without undefined behaviour; on x86 a relaxed load is a
//! plain load, so search pays nothing for it.

use super::coarse::OrdF32;
use super::simd::{dot, dot4, l2sq, l2sq4};
use super::Metric;
use crate::rng::Rng;
use rayon::prelude::*;
use std::cell::RefCell;
use std::cmp::Reverse;
use std::collections::BinaryHeap;
use std::sync::atomic::{AtomicU32, Ordering::Relaxed};
use std::sync::Mutex;

/// Empty link slot / no entry point.
const NONE: u32 = u32::MAX;
/// FAISS's default `efConstruction`.
pub const EF_CONSTRUCTION: usize = 40;
/// Number of striped node locks used while inserting.
const LOCK_STRIPES: usize = 1 << 14;
/// Levels are capped (a level above this has probability < M^-16).
const MAX_LEVEL: u8 = 16;

/// The graph over the rows of a vector array held by its owner.
#[derive(Debug)]
pub struct Hnsw {
    /// Links per node on upper levels (2·m on level 0).
    pub m: usize,
    /// Candidate list size while inserting.
    pub ef_construction: usize,
    /// Top level of each node.
    pub(crate) levels: Vec<u8>,
    /// `n × 2m` level-0 links.
    pub(crate) links0: Vec<AtomicU32>,
    /// Per node, start of its `level × m` upper-level slots in `upper` (NONE if level 0).
    pub(crate) upper_off: Vec<u32>,
    /// Upper-level links.
    pub(crate) upper: Vec<AtomicU32>,
    /// Entry node (NONE when empty) and its level.
    pub(crate) entry: u32,
    pub(crate) max_level: u8,
}

impl Clone for Hnsw {
    fn clone(&self) -> Self {
        let copy = |v: &[AtomicU32]| v.iter().map(|a| AtomicU32::new(a.load(Relaxed))).collect();
        Hnsw {
            m: self.m,
            ef_construction: self.ef_construction,
            levels: self.levels.clone(),
            links0: copy(&self.links0),
            upper_off: self.upper_off.clone(),
            upper: copy(&self.upper),
            entry: self.entry,
            max_level: self.max_level,
        }
    }
}

/// Distance as the graph sees it: smaller is better (IP negated).
#[inline]
fn dist(metric: Metric, a: &[f32], b: &[f32]) -> f32 {
    match metric {
        Metric::InnerProduct => -dot(a, b),
        Metric::L2 => l2sq(a, b),
    }
}

/// Generation-stamped visited marks, one table per thread (as FAISS's `VisitedTable`),
/// with the search heaps, kept so that a query allocates nothing.
struct Visited {
    marks: Vec<u8>,
    gen: u8,
    cand: BinaryHeap<Reverse<(OrdF32, u32)>>,
    best: BinaryHeap<(OrdF32, u32)>,
    fresh: Vec<u32>,
}

impl Visited {
    fn reset(&mut self, n: usize) {
        if self.marks.len() < n {
            self.marks.resize(n, 0);
        }
        self.gen = self.gen.wrapping_add(1);
        if self.gen == 0 {
            self.marks.fill(0);
            self.gen = 1;
        }
    }
}

/// The marks of a [`Visited`] borrowed apart from its heaps.
struct Marks<'a> {
    marks: &'a mut [u8],
    gen: u8,
}

impl Marks<'_> {
    /// Marks `i`; true when it was not marked yet.
    #[inline]
    fn insert(&mut self, i: u32) -> bool {
        let m = &mut self.marks[i as usize];
        let fresh = *m != self.gen;
        *m = self.gen;
        fresh
    }
}

thread_local! {
    static VISITED: RefCell<Visited> = const {
        RefCell::new(Visited {
            marks: Vec::new(),
            gen: 0,
            cand: BinaryHeap::new(),
            best: BinaryHeap::new(),
            fresh: Vec::new(),
        })
    };
}

/// Vectors and metric the graph measures with.
#[derive(Clone, Copy)]
pub(crate) struct Space<'a> {
    pub data: &'a [f32],
    pub dim: usize,
    pub metric: Metric,
}

impl Space<'_> {
    #[inline]
    fn row(&self, i: u32) -> &[f32] {
        &self.data[i as usize * self.dim..(i as usize + 1) * self.dim]
    }
    #[inline]
    fn to(&self, q: &[f32], i: u32) -> f32 {
        dist(self.metric, q, self.row(i))
    }
    /// Distances to a batch of nodes, four at a time (four memory streams in flight hide
    /// more latency than one; FAISS's `distances_batch_4`), calling `f(node, distance)`.
    #[inline]
    fn each(&self, q: &[f32], ids: &[u32], mut f: impl FnMut(u32, f32)) {
        let mut quads = ids.chunks_exact(4);
        for c in quads.by_ref() {
            let rows = [
                self.row(c[0]),
                self.row(c[1]),
                self.row(c[2]),
                self.row(c[3]),
            ];
            let d = match self.metric {
                Metric::InnerProduct => dot4(q, rows).map(|v| -v),
                Metric::L2 => l2sq4(q, rows),
            };
            for (&i, &d) in c.iter().zip(&d) {
                f(i, d);
            }
        }
        for &i in quads.remainder() {
            f(i, self.to(q, i));
        }
    }
}

impl Hnsw {
    /// An empty graph.
    pub fn new(m: usize) -> Self {
        Hnsw {
            m,
            ef_construction: EF_CONSTRUCTION,
            levels: Vec::new(),
            links0: Vec::new(),
            upper_off: Vec::new(),
            upper: Vec::new(),
            entry: NONE,
            max_level: 0,
        }
    }

    /// Number of nodes.
    pub fn len(&self) -> usize {
        self.levels.len()
    }

    /// True when the graph has no node.
    pub fn is_empty(&self) -> bool {
        self.levels.is_empty()
    }

    /// Bytes of the graph (links, offsets, levels).
    pub fn memory_bytes(&self) -> usize {
        (self.links0.len() + self.upper.len() + self.upper_off.len()) * 4 + self.levels.len()
    }

    fn cap(&self, level: usize) -> usize {
        if level == 0 {
            2 * self.m
        } else {
            self.m
        }
    }

    fn slots(&self, node: u32, level: usize) -> &[AtomicU32] {
        if level == 0 {
            let c = 2 * self.m;
            &self.links0[node as usize * c..(node as usize + 1) * c]
        } else {
            let off = self.upper_off[node as usize] as usize + (level - 1) * self.m;
            &self.upper[off..off + self.m]
        }
    }

    #[inline]
    fn for_neighbors(&self, node: u32, level: usize, mut f: impl FnMut(u32)) {
        for s in self.slots(node, level) {
            let v = s.load(Relaxed);
            if v == NONE {
                break;
            }
            f(v);
        }
    }

    /// Adds nodes `len()..space.data.len()/dim` (their vectors already appended to `space`).
    pub(crate) fn add(&mut self, space: Space<'_>, seed: u64) {
        let (n0, n) = (self.len(), space.data.len() / space.dim);
        if n <= n0 {
            return;
        }
        // Level of each new node, drawn as FAISS does with mL = 1/ln M.
        let ml = 1.0 / (self.m.max(2) as f64).ln();
        let mut rng = Rng::derive(seed, n0 as u64);
        let new_levels: Vec<u8> = (n0..n)
            .map(|_| {
                let u = 1.0 - rng.f32() as f64; // (0, 1]
                ((-u.ln() * ml).floor() as u64).min(MAX_LEVEL as u64) as u8
            })
            .collect();
        for &l in &new_levels {
            self.upper_off.push(if l == 0 {
                NONE
            } else {
                u32::try_from(self.upper.len()).expect("HNSW upper links fit u32 offsets")
            });
            self.upper
                .extend((0..l as usize * self.m).map(|_| AtomicU32::new(NONE)));
        }
        self.levels.extend(&new_levels);
        self.links0
            .extend((0..(n - n0) * 2 * self.m).map(|_| AtomicU32::new(NONE)));
        // Highest level first, so that upper levels exist when lower nodes look for them.
        let mut order: Vec<u32> = (n0 as u32..n as u32).collect();
        order.sort_by_key(|&i| (Reverse(self.levels[i as usize]), i));
        // Striped node locks: one is held at a time, so stripes cannot deadlock, and adding
        // one image to a large graph does not allocate a lock per node.
        let locks: Vec<Mutex<()>> = (0..n.min(LOCK_STRIPES)).map(|_| Mutex::new(())).collect();
        let mut start = 0;
        while start < order.len() {
            let level = self.levels[order[start] as usize];
            let end = start
                + order[start..]
                    .iter()
                    .take_while(|&&i| self.levels[i as usize] == level)
                    .count();
            let mut bucket = &order[start..end];
            if self.entry == NONE || level > self.max_level {
                // A new top node becomes the entry point; it is linked into the old graph first.
                let first = bucket[0];
                self.insert(space, first, &locks);
                (self.entry, self.max_level) = (first, level);
                bucket = &bucket[1..];
            }
            let this = &*self;
            bucket
                .par_iter()
                .for_each(|&i| this.insert(space, i, &locks));
            start = end;
        }
    }

    /// Links node `pt` into the graph (no-op for the very first node).
    fn insert(&self, space: Space<'_>, pt: u32, locks: &[Mutex<()>]) {
        if self.entry == NONE {
            return;
        }
        let q = space.row(pt);
        let lvl = self.levels[pt as usize] as usize;
        let mut ep = self.entry;
        let mut d_ep = space.to(q, ep);
        for level in (lvl + 1..=self.max_level as usize).rev() {
            self.greedy(space, q, &mut ep, &mut d_ep, level);
        }
        for level in (0..=lvl.min(self.max_level as usize)).rev() {
            let cands = self.search_layer(space, q, &[(d_ep, ep)], self.ef_construction, level);
            let chosen = self.select(space, &cands, self.cap(level));
            // Appended one by one under the lock, as FAISS does, so that a link another
            // thread adds to `pt` meanwhile is kept.
            for &(_, nb) in &chosen {
                self.link(space, pt, nb, level, locks);
            }
            for &(_, nb) in &chosen {
                self.link(space, nb, pt, level, locks);
            }
            (d_ep, ep) = cands[0];
        }
    }

    /// Adds `dest` to `src`'s links, re-running the heuristic when the list is full.
    fn link(&self, space: Space<'_>, src: u32, dest: u32, level: usize, locks: &[Mutex<()>]) {
        let _g = locks[src as usize % locks.len()]
            .lock()
            .unwrap_or_else(|e| e.into_inner());
        let slots = self.slots(src, level);
        if let Some(free) = slots.iter().find(|s| s.load(Relaxed) == NONE) {
            free.store(dest, Relaxed);
            return;
        }
        let x = space.row(src);
        let mut cands: Vec<(f32, u32)> = slots
            .iter()
            .map(|s| s.load(Relaxed))
            .chain([dest])
            .map(|v| (space.to(x, v), v))
            .collect();
        cands.sort_by(super::topk::cmp);
        let kept = self.select(space, &cands, slots.len());
        for (s, c) in slots
            .iter()
            .zip(kept.iter().map(|c| c.1).chain(std::iter::repeat(NONE)))
        {
            s.store(c, Relaxed);
        }
    }

    /// FAISS's `shrink_neighbor_list`: from candidates sorted by distance to the new node,
    /// keep one only if it is closer to the node than to every neighbour kept so far.
    fn select(&self, space: Space<'_>, cands: &[(f32, u32)], max: usize) -> Vec<(f32, u32)> {
        if cands.len() <= max {
            return cands.to_vec();
        }
        let mut out: Vec<(f32, u32)> = Vec::with_capacity(max);
        for &(d, v) in cands {
            let x = space.row(v);
            if out.iter().all(|&(_, w)| space.to(x, w) >= d) {
                out.push((d, v));
                if out.len() >= max {
                    break;
                }
            }
        }
        out
    }

    fn greedy(&self, space: Space<'_>, q: &[f32], ep: &mut u32, d_ep: &mut f32, level: usize) {
        let mut nbs = Vec::with_capacity(self.m);
        loop {
            let before = *ep;
            nbs.clear();
            self.for_neighbors(before, level, |nb| nbs.push(nb));
            space.each(q, &nbs, |nb, d| {
                if d < *d_ep {
                    (*d_ep, *ep) = (d, nb);
                }
            });
            if *ep == before {
                return;
            }
        }
    }

    /// Best-first search of one level from `entries`; the `ef` nearest found, sorted.
    fn search_layer(
        &self,
        space: Space<'_>,
        q: &[f32],
        entries: &[(f32, u32)],
        ef: usize,
        level: usize,
    ) -> Vec<(f32, u32)> {
        VISITED.with(|v| {
            let mut guard = v.borrow_mut();
            let scratch = &mut *guard;
            scratch.reset(self.len());
            let Visited {
                marks,
                gen,
                cand,
                best,
                fresh,
            } = scratch;
            let mut vis = Marks { marks, gen: *gen };
            cand.clear();
            best.clear();
            for &(d, e) in entries {
                vis.insert(e);
                cand.push(Reverse((OrdF32(d), e)));
                best.push((OrdF32(d), e));
            }
            while let Some(Reverse((OrdF32(d), c))) = cand.pop() {
                if best.len() >= ef && d > best.peek().map_or(f32::INFINITY, |b| b.0 .0) {
                    break;
                }
                fresh.clear();
                self.for_neighbors(c, level, |nb| {
                    if vis.insert(nb) {
                        fresh.push(nb);
                    }
                });
                space.each(q, fresh, |nb, dn| {
                    if best.len() < ef || dn < best.peek().map_or(f32::INFINITY, |b| b.0 .0) {
                        cand.push(Reverse((OrdF32(dn), nb)));
                        best.push((OrdF32(dn), nb));
                        if best.len() > ef {
                            best.pop();
                        }
                    }
                });
            }
            let mut out: Vec<(f32, u32)> = best.drain().map(|(d, i)| (d.0, i)).collect();
            out.sort_by(super::topk::cmp);
            out
        })
    }

    /// The `k` nearest nodes of `q` (internal distances), searching level 0 with
    /// `max(ef, k)` candidates.
    pub(crate) fn search(
        &self,
        space: Space<'_>,
        q: &[f32],
        k: usize,
        ef: usize,
    ) -> Vec<(f32, u32)> {
        if self.entry == NONE || k == 0 {
            return Vec::new();
        }
        let mut ep = self.entry;
        let mut d = space.to(q, ep);
        for level in (1..=self.max_level as usize).rev() {
            self.greedy(space, q, &mut ep, &mut d, level);
        }
        let mut out = self.search_layer(space, q, &[(d, ep)], ef.max(k), 0);
        out.truncate(k);
        out
    }

    /// Rebuilds a graph from stored parts, checking that they fit together.
    pub(crate) fn from_parts(
        m: usize,
        ef_construction: usize,
        levels: Vec<u8>,
        links0: Vec<u32>,
        upper: Vec<u32>,
        entry: u32,
    ) -> anyhow::Result<Self> {
        let n = levels.len();
        anyhow::ensure!(
            m >= 2 && n.checked_mul(2 * m) == Some(links0.len()),
            "HNSW graph: level-0 links do not fit {n} nodes"
        );
        let mut upper_off = Vec::with_capacity(n);
        let mut total = 0usize;
        for &l in &levels {
            upper_off.push(if l == 0 { NONE } else { total as u32 });
            total = total.saturating_add((l as usize).saturating_mul(m));
        }
        anyhow::ensure!(
            upper.len() == total && total < NONE as usize,
            "HNSW graph: upper links do not fit the levels"
        );
        let ok = |v: u32| v == NONE || (v as usize) < n;
        anyhow::ensure!(
            links0.iter().chain(&upper).all(|&v| ok(v)),
            "HNSW graph: a link points past the last node"
        );
        // A level-k link must lead to a node that has level k: a search follows it there
        // (a loaded file that broke this made every search panic).
        for (u, &l) in levels.iter().enumerate() {
            for k in 1..=l as usize {
                let off = upper_off[u] as usize + (k - 1) * m;
                anyhow::ensure!(
                    upper[off..off + m]
                        .iter()
                        .all(|&v| v == NONE || levels[v as usize] as usize >= k),
                    "HNSW graph: node {u} has a level-{k} link to a node below level {k}"
                );
            }
        }
        anyhow::ensure!(
            (entry == NONE) == (n == 0) && (entry == NONE || (entry as usize) < n),
            "HNSW graph: bad entry point"
        );
        let max_level = if n == 0 { 0 } else { levels[entry as usize] };
        let atoms = |v: Vec<u32>| v.into_iter().map(AtomicU32::new).collect();
        Ok(Hnsw {
            m,
            ef_construction,
            levels,
            links0: atoms(links0),
            upper_off,
            upper: atoms(upper),
            entry,
            max_level,
        })
    }

    /// Links as plain integers, for writing.
    pub(crate) fn raw_links(&self) -> (Vec<u32>, Vec<u32>) {
        let plain = |v: &[AtomicU32]| v.iter().map(|a| a.load(Relaxed)).collect();
        (plain(&self.links0), plain(&self.upper))
    }
}
