//! Vectors back out of an [`Index`]: moved out of a single Flat shard, copied from the
//! shards that keep them, or decoded from PQ codes (plus the list's centroid for IVF-PQ).

use super::ann::{Index, Shard};

impl Index {
    /// The vectors in id order, moved out when the index is a single Flat shard.
    pub fn into_vectors(mut self) -> Vec<f32> {
        if let [Shard::Flat { data, .. }] = &mut self.shards[..] {
            return std::mem::take(data);
        }
        self.reconstruct_all()
    }

    /// All vectors in id order: exact for Flat/IVF-Flat/HNSW, PQ reconstructions otherwise.
    pub fn reconstruct_all(&self) -> Vec<f32> {
        self.reconstruct_where(self.ntotal, Some)
    }

    /// The vectors of `rows` (ids below `len()`, in that order), reconstructed as
    /// [`Index::reconstruct_all`] does; for a PQ code that is the vector whose inner product
    /// (or L2 distance) with a query is the asymmetric distance the index ranks by.
    pub fn reconstruct_rows(&self, rows: &[usize]) -> Vec<f32> {
        let mut slot = vec![u32::MAX; self.ntotal];
        for (j, &g) in rows.iter().enumerate() {
            slot[g] = j as u32;
        }
        self.reconstruct_where(rows.len(), |g| {
            Some(slot[g]).filter(|&j| j != u32::MAX).map(|j| j as usize)
        })
    }

    /// `out_rows` vectors: global row `g` goes to output row `slot(g)`, when it has one.
    fn reconstruct_where(
        &self,
        out_rows: usize,
        slot: impl Fn(usize) -> Option<usize>,
    ) -> Vec<f32> {
        let (dim, s) = (self.dim, self.shards.len());
        let mut out = vec![0f32; out_rows * dim];
        let mut put = |si: usize, local: usize, v: &[f32]| {
            if let Some(j) = slot(local * s + si) {
                out[j * dim..(j + 1) * dim].copy_from_slice(v);
            }
        };
        let mut cent = vec![0f32; dim];
        for (si, shard) in self.shards.iter().enumerate() {
            match shard {
                Shard::Flat { data, .. } | Shard::Hnsw { data, .. } => data
                    .chunks_exact(dim)
                    .enumerate()
                    .for_each(|(i, r)| put(si, i, r)),
                Shard::Pq { codes } => {
                    let pq = self.pq.as_ref().expect("PQ");
                    for (i, c) in codes.chunks_exact(pq.m).enumerate() {
                        if slot(i * s + si).is_some() {
                            put(si, i, &pq.decode(c));
                        }
                    }
                }
                Shard::IvfFlat(ls) => ls.iter().for_each(|l| {
                    l.data
                        .chunks_exact(dim)
                        .zip(&l.ids)
                        .for_each(|(r, &i)| put(si, i as usize, r))
                }),
                Shard::IvfPq(ls) => {
                    let (pq, c) = (
                        self.pq.as_ref().expect("PQ"),
                        self.coarse.as_ref().expect("coarse"),
                    );
                    for (li, l) in ls.iter().enumerate() {
                        c.centroid(li, &mut cent);
                        for (code, &i) in l.data.chunks_exact(pq.m).zip(&l.ids) {
                            if slot(i as usize * s + si).is_none() {
                                continue;
                            }
                            let v: Vec<f32> = pq
                                .decode(code)
                                .iter()
                                .zip(&cent)
                                .map(|(a, b)| a + b)
                                .collect();
                            put(si, i as usize, &v);
                        }
                    }
                }
            }
        }
        out
    }
}
