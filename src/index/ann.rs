//! [`Index`]: the structures an [`IndexSpec`] builds — trained parts (coarse quantizer, PQ
//! codebooks) shared by `S` shards. Row `g` of the database lives in shard `g % S` at local
//! position `g / S`, so ids need not be stored for Flat, PQ and HNSW, and adding rows keeps
//! the rule. Searching is in [`super::search`].

use super::coarse::{training_sample, Coarse};
use super::exact::row_norms;
use super::hnsw::{Hnsw, Space};
use super::pq::{ProductQuantizer, KSUB};
use super::search::Term2;
use super::simd::dot;
use super::{IndexOptions, IndexSpec, Metric};
use anyhow::{ensure, Result};
use rayon::prelude::*;

/// One inverted list: local ids and their codes (`f32` vectors or PQ bytes).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct List<T> {
    /// Local row of each entry.
    pub ids: Vec<u32>,
    /// Entry data, `ids.len() × width`.
    pub data: Vec<T>,
}

/// The rows of one shard.
#[derive(Debug, Clone)]
pub enum Shard {
    /// Raw vectors (local row order) and their squared norms.
    Flat {
        /// `rows × dim`.
        data: Vec<f32>,
        /// Squared norms (derived; L2 only).
        norms: Vec<f32>,
    },
    /// PQ codes in local row order.
    Pq {
        /// `rows × m`.
        codes: Vec<u8>,
    },
    /// Inverted lists of raw vectors.
    IvfFlat(Vec<List<f32>>),
    /// Inverted lists of residual PQ codes.
    IvfPq(Vec<List<u8>>),
    /// Raw vectors and the graph over them.
    Hnsw {
        /// `rows × dim`.
        data: Vec<f32>,
        /// The graph.
        graph: Hnsw,
    },
}

/// L2 residual-PQ term `2⟨c, p⟩ + ‖p‖²` precomputed per list (IVF) or per half centroid
/// A searchable index over `len()` descriptors.
#[derive(Debug, Clone)]
pub struct Index {
    pub(crate) spec: IndexSpec,
    pub(crate) metric: Metric,
    pub(crate) dim: usize,
    pub(crate) ntotal: usize,
    pub(crate) seed: u64,
    pub(crate) coarse: Option<Coarse>,
    pub(crate) pq: Option<ProductQuantizer>,
    pub(crate) shards: Vec<Shard>,
    pub(crate) term2: Term2,
}

impl Index {
    /// Trains (on `data`, `n × dim`) and fills an index with all rows of `data`.
    pub fn build(dim: usize, metric: Metric, data: Vec<f32>, opts: &IndexOptions) -> Result<Self> {
        ensure!(
            dim > 0 && data.len().is_multiple_of(dim),
            "{} values do not fit dimension {dim}",
            data.len()
        );
        let mut index = Self::train(dim, metric, &data, opts)?;
        if index.spec == IndexSpec::Flat && index.shards.len() == 1 {
            // Move the descriptors in rather than copying them.
            ensure!(
                data.iter().all(|v| v.is_finite()),
                "descriptors contain NaN or inf"
            );
            let norms = if metric == Metric::L2 {
                row_norms(&data, dim)
            } else {
                Vec::new()
            };
            index.ntotal = data.len() / dim;
            index.shards[0] = Shard::Flat { data, norms };
            return Ok(index);
        }
        index.add(&data)?;
        Ok(index)
    }

    /// An empty index whose quantizers are trained on `sample` (`n × dim`).
    pub fn train(dim: usize, metric: Metric, sample: &[f32], opts: &IndexOptions) -> Result<Self> {
        let n = sample.len() / dim.max(1);
        Self::train_picked(dim, metric, n, opts, &mut |k, seed| {
            Ok(training_sample(sample, dim, k, seed))
        })
    }

    /// [`Index::train`] on `n` rows that need not be in memory: `pick(k, seed)` returns the
    /// rows `training_sample(data, dim, k, seed)` would take (rows
    /// [`super::coarse::training_rows`] names), so that an index trained from a file is
    /// the one trained from the whole array.
    pub fn train_picked(
        dim: usize,
        metric: Metric,
        n: usize,
        opts: &IndexOptions,
        pick: &mut dyn FnMut(usize, u64) -> Result<Vec<f32>>,
    ) -> Result<Self> {
        ensure!(opts.shards >= 1, "--shards must be at least 1");
        opts.spec.validate(dim, n)?;
        let seed = opts.seed;
        let coarse = match opts.spec {
            IndexSpec::IvfFlat { nlist } | IndexSpec::IvfPq { nlist, .. } => Some(
                Coarse::train_ivf(&pick(nlist, seed)?, dim, nlist, metric, seed)?,
            ),
            IndexSpec::ImiPq { bits, .. } => {
                Some(Coarse::train_imi(&pick(1 << bits, seed)?, dim, bits, seed)?)
            }
            _ => None,
        };
        let pq = match opts.spec.pq_m() {
            None => None,
            Some(m) => {
                let mut s = pick(KSUB, seed ^ 0x5eed)?;
                if let Some(c) = &coarse {
                    residuals_in_place(c, metric, &mut s, dim)?;
                }
                Some(ProductQuantizer::train(&s, dim, m, seed.wrapping_add(7))?)
            }
        };
        Self::from_parts(opts.spec, metric, dim, seed, coarse, pq, opts.shards)
    }

    /// An empty index around trained parts (also used when reading a file).
    pub(crate) fn from_parts(
        spec: IndexSpec,
        metric: Metric,
        dim: usize,
        seed: u64,
        coarse: Option<Coarse>,
        pq: Option<ProductQuantizer>,
        shards: usize,
    ) -> Result<Self> {
        let nlist = coarse.as_ref().map_or(0, Coarse::nlist);
        let empty = || match spec {
            IndexSpec::Flat => Shard::Flat {
                data: Vec::new(),
                norms: Vec::new(),
            },
            IndexSpec::Pq { .. } => Shard::Pq { codes: Vec::new() },
            IndexSpec::IvfFlat { .. } => Shard::IvfFlat(vec![List::default(); nlist]),
            IndexSpec::IvfPq { .. } | IndexSpec::ImiPq { .. } => {
                Shard::IvfPq(vec![List::default(); nlist])
            }
            IndexSpec::Hnsw { m } => Shard::Hnsw {
                data: Vec::new(),
                graph: Hnsw::new(m),
            },
        };
        let mut index = Index {
            spec,
            metric,
            dim,
            ntotal: 0,
            seed,
            coarse,
            pq,
            shards: (0..shards).map(|_| empty()).collect(),
            term2: Term2::None,
        };
        index.term2 = index.make_term2();
        Ok(index)
    }

    /// Number of indexed vectors.
    pub fn len(&self) -> usize {
        self.ntotal
    }

    /// True when nothing is indexed.
    pub fn is_empty(&self) -> bool {
        self.ntotal == 0
    }

    /// The index spec, e.g. `IVF1024,PQ32`.
    pub fn spec(&self) -> IndexSpec {
        self.spec
    }

    /// Number of shards.
    pub fn num_shards(&self) -> usize {
        self.shards.len()
    }

    /// Descriptor dimension.
    pub fn dim(&self) -> usize {
        self.dim
    }

    /// The metric searched with.
    pub fn metric(&self) -> Metric {
        self.metric
    }

    /// Adds the rows of `x` (`n × dim`) as ids `len()..len()+n`, without retraining.
    pub fn add(&mut self, x: &[f32]) -> Result<()> {
        let dim = self.dim;
        ensure!(
            x.len().is_multiple_of(dim),
            "{} values do not fit dimension {dim}",
            x.len()
        );
        ensure!(
            x.iter().all(|v| v.is_finite()),
            "descriptors contain NaN or inf"
        );
        let n = x.len() / dim;
        ensure!(
            self.ntotal + n < u32::MAX as usize,
            "an index holds at most 2^32 − 1 vectors"
        );
        let (n0, s) = (self.ntotal, self.shards.len());
        let lists = match &self.coarse {
            Some(c) => c.assign(x, self.metric)?,
            None => Vec::new(),
        };
        let codes = match (&self.pq, &self.coarse) {
            (Some(pq), None) => pq.encode(x),
            (Some(pq), Some(c)) => {
                let mut r = x.to_vec();
                subtract_centroids(c, &mut r, &lists, dim);
                pq.encode(&r)
            }
            _ => Vec::new(),
        };
        let m = self.pq.as_ref().map_or(0, |p| p.m);
        let metric = self.metric;
        let seed = self.seed;
        self.shards
            .par_iter_mut()
            .enumerate()
            .for_each(|(si, shard)| {
                // Rows of this shard among the new ones, in id order.
                let first = (si + s - n0 % s) % s;
                let rows = (first..n).step_by(s);
                match shard {
                    Shard::Flat { data, norms } => {
                        for i in rows {
                            let r = &x[i * dim..(i + 1) * dim];
                            data.extend_from_slice(r);
                            if metric == Metric::L2 {
                                norms.push(dot(r, r));
                            }
                        }
                    }
                    Shard::Pq { codes: c } => {
                        rows.for_each(|i| c.extend_from_slice(&codes[i * m..(i + 1) * m]))
                    }
                    Shard::IvfFlat(ls) => rows.for_each(|i| {
                        let l = &mut ls[lists[i] as usize];
                        l.ids.push(((n0 + i) / s) as u32);
                        l.data.extend_from_slice(&x[i * dim..(i + 1) * dim]);
                    }),
                    Shard::IvfPq(ls) => rows.for_each(|i| {
                        let l = &mut ls[lists[i] as usize];
                        l.ids.push(((n0 + i) / s) as u32);
                        l.data.extend_from_slice(&codes[i * m..(i + 1) * m]);
                    }),
                    Shard::Hnsw { data, graph } => {
                        rows.for_each(|i| data.extend_from_slice(&x[i * dim..(i + 1) * dim]));
                        graph.add(Space { data, dim, metric }, seed.wrapping_add(si as u64));
                    }
                }
            });
        self.ntotal += n;
        Ok(())
    }

    /// Bytes of the stored vectors (N × d × 4) or PQ codes (N × M) alone: the part of
    /// [`Index::memory_bytes`] that grows with every image at the descriptor's own size;
    /// the rest is ids, norms, centroids, codebooks, graphs and tables.
    pub fn payload_bytes(&self) -> usize {
        self.shards
            .iter()
            .map(|s| match s {
                Shard::Flat { data, .. } | Shard::Hnsw { data, .. } => data.len() * 4,
                Shard::Pq { codes } => codes.len(),
                Shard::IvfFlat(ls) => ls.iter().map(|l| l.data.len() * 4).sum(),
                Shard::IvfPq(ls) => ls.iter().map(|l| l.data.len()).sum(),
            })
            .sum()
    }

    /// Bytes held by the index: vectors or codes, ids, quantizers, graphs, tables.
    pub fn memory_bytes(&self) -> usize {
        let lists = |n: usize, ids: usize, data: usize| n * 48 + ids * 4 + data;
        let shards: usize = self
            .shards
            .iter()
            .map(|s| match s {
                Shard::Flat { data, norms } => (data.len() + norms.len()) * 4,
                Shard::Pq { codes } => codes.len(),
                Shard::IvfFlat(ls) => ls
                    .iter()
                    .map(|l| lists(1, l.ids.len(), l.data.len() * 4))
                    .sum(),
                Shard::IvfPq(ls) => ls.iter().map(|l| lists(1, l.ids.len(), l.data.len())).sum(),
                Shard::Hnsw { data, graph } => data.len() * 4 + graph.memory_bytes(),
            })
            .sum();
        let term2 = match &self.term2 {
            Term2::None => 0,
            Term2::Ivf(t) => t.len() * 4,
            Term2::Imi([a, b]) => (a.len() + b.len()) * 4,
        };
        shards
            + term2
            + self.coarse.as_ref().map_or(0, Coarse::memory_bytes)
            + self.pq.as_ref().map_or(0, ProductQuantizer::memory_bytes)
    }
}

/// Replaces each row by its residual to the centroid of `lists[i]`.
fn subtract_centroids(c: &Coarse, x: &mut [f32], lists: &[u32], dim: usize) {
    x.par_chunks_mut(dim).zip(lists.par_iter()).for_each_init(
        || vec![0f32; dim],
        |cent, (r, &l)| {
            c.centroid(l as usize, cent);
            r.iter_mut().zip(cent.iter()).for_each(|(v, c)| *v -= c);
        },
    );
}

fn residuals_in_place(c: &Coarse, metric: Metric, x: &mut [f32], dim: usize) -> Result<()> {
    let lists = c.assign(x, metric)?;
    subtract_centroids(c, x, &lists, dim);
    Ok(())
}
