//! FAISS-style index factory strings, so that users' habits carry over.

use anyhow::{bail, Result};
use std::fmt;

/// The grammar, quoted in every parse error.
pub const GRAMMAR: &str =
    "Flat | IVF{nlist},Flat | PQ{M} | IVF{nlist},PQ{M} | IMI2x{bits},PQ{M} | HNSW{M} \
(e.g. IVF1024,PQ32; PQ codes are 8-bit, M must divide the dimension)";

/// An index type with its build-time sizes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum IndexSpec {
    /// Exact search over raw descriptors.
    Flat,
    /// Inverted file of `nlist` k-means cells holding raw descriptors.
    IvfFlat {
        /// Number of cells.
        nlist: usize,
    },
    /// Product quantization, `m` sub-quantizers of 256 centroids (one byte each).
    Pq {
        /// Sub-quantizers (bytes per vector).
        m: usize,
    },
    /// Inverted file whose cells hold PQ codes of the residuals to the cell centroid.
    IvfPq {
        /// Number of cells.
        nlist: usize,
        /// Sub-quantizers.
        m: usize,
    },
    /// Inverted multi-index: two k-means of `2^bits` centroids on the two halves of the
    /// vector give `4^bits` cells, holding PQ codes of residuals.
    ImiPq {
        /// Bits of each half's quantizer.
        bits: u32,
        /// Sub-quantizers.
        m: usize,
    },
    /// Hierarchical navigable small world graph over raw descriptors, `m` links per node
    /// (2·m on the bottom level).
    Hnsw {
        /// Links per node on the upper levels.
        m: usize,
    },
}

fn number(s: &str, whole: &str) -> Result<usize> {
    match s.parse::<usize>() {
        Ok(v) if v > 0 && s.bytes().all(|b| b.is_ascii_digit()) => Ok(v),
        _ => bail!("index spec {whole:?}: {s:?} is not a positive integer; expected {GRAMMAR}"),
    }
}

impl std::str::FromStr for IndexSpec {
    type Err = anyhow::Error;
    fn from_str(s: &str) -> Result<Self> {
        let whole = s;
        let parts: Vec<&str> = s.trim().split(',').map(str::trim).collect();
        let spec = match parts.as_slice() {
            ["Flat"] => IndexSpec::Flat,
            [pq] if pq.starts_with("PQ") => IndexSpec::Pq {
                m: pq_m(pq, whole)?,
            },
            [h] | [h, "Flat"] if h.starts_with("HNSW") => IndexSpec::Hnsw {
                m: number(&h[4..], whole)?,
            },
            [ivf, "Flat"] if ivf.starts_with("IVF") => IndexSpec::IvfFlat {
                nlist: number(&ivf[3..], whole)?,
            },
            [ivf, pq] if ivf.starts_with("IVF") && pq.starts_with("PQ") => IndexSpec::IvfPq {
                nlist: number(&ivf[3..], whole)?,
                m: pq_m(pq, whole)?,
            },
            [imi, pq] if imi.starts_with("IMI2x") && pq.starts_with("PQ") => {
                let bits = number(&imi[5..], whole)?;
                if bits > 12 {
                    bail!("index spec {whole:?}: IMI2x{bits} would make 4^{bits} cells; use at most 12 bits");
                }
                IndexSpec::ImiPq {
                    bits: bits as u32,
                    m: pq_m(pq, whole)?,
                }
            }
            _ => bail!("unknown index spec {whole:?}: expected {GRAMMAR}"),
        };
        if let IndexSpec::Hnsw { m } = spec {
            if !(2..=256).contains(&m) {
                bail!("index spec {whole:?}: HNSW needs 2 ≤ M ≤ 256 links per node");
            }
        }
        Ok(spec)
    }
}

/// `PQ{M}` or `PQ{M}x8` (8-bit codes are the only ones supported).
fn pq_m(s: &str, whole: &str) -> Result<usize> {
    let body = &s[2..];
    let (m, bits) = body.split_once('x').unwrap_or((body, "8"));
    if bits != "8" {
        bail!("index spec {whole:?}: only 8-bit PQ codes are supported (PQ{{M}} or PQ{{M}}x8); expected {GRAMMAR}");
    }
    number(m, whole)
}

impl fmt::Display for IndexSpec {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match *self {
            IndexSpec::Flat => write!(f, "Flat"),
            IndexSpec::IvfFlat { nlist } => write!(f, "IVF{nlist},Flat"),
            IndexSpec::Pq { m } => write!(f, "PQ{m}"),
            IndexSpec::IvfPq { nlist, m } => write!(f, "IVF{nlist},PQ{m}"),
            IndexSpec::ImiPq { bits, m } => write!(f, "IMI2x{bits},PQ{m}"),
            IndexSpec::Hnsw { m } => write!(f, "HNSW{m}"),
        }
    }
}

impl IndexSpec {
    /// Sub-quantizers of the PQ part, if any.
    pub fn pq_m(&self) -> Option<usize> {
        match *self {
            IndexSpec::Pq { m } | IndexSpec::IvfPq { m, .. } | IndexSpec::ImiPq { m, .. } => {
                Some(m)
            }
            _ => None,
        }
    }

    /// Number of inverted lists, if the index has a coarse quantizer.
    pub fn nlist(&self) -> Option<usize> {
        match *self {
            IndexSpec::IvfFlat { nlist } | IndexSpec::IvfPq { nlist, .. } => Some(nlist),
            IndexSpec::ImiPq { bits, .. } => Some(1 << (2 * bits)),
            _ => None,
        }
    }

    /// Whether the index stores raw descriptors (so search and export are exact per vector).
    pub fn stores_raw(&self) -> bool {
        matches!(
            self,
            IndexSpec::Flat | IndexSpec::IvfFlat { .. } | IndexSpec::Hnsw { .. }
        )
    }

    /// Checks the spec against a descriptor dimension and a training-set size.
    pub fn validate(&self, dim: usize, n_train: usize) -> Result<()> {
        if let Some(m) = self.pq_m() {
            if !dim.is_multiple_of(m) {
                bail!("{self}: M={m} does not divide the descriptor dimension {dim}");
            }
            if n_train < 256 {
                bail!("{self}: PQ needs at least 256 training descriptors (one per centroid), got {n_train}");
            }
        }
        if let IndexSpec::ImiPq { m, .. } = *self {
            if !dim.is_multiple_of(2) || !m.is_multiple_of(2) {
                bail!("{self}: the inverted multi-index splits vectors in two halves; it needs an even dimension and an even M (got dim {dim}, M {m})");
            }
        }
        let coarse = match *self {
            IndexSpec::IvfFlat { nlist } | IndexSpec::IvfPq { nlist, .. } => Some(nlist),
            IndexSpec::ImiPq { bits, .. } => Some(1 << bits),
            _ => None,
        };
        if let Some(k) = coarse {
            if n_train < k {
                bail!("{self}: k-means of {k} centroids needs at least {k} training descriptors, got {n_train}");
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_and_prints_the_grammar() {
        for s in [
            "Flat",
            "IVF1024,Flat",
            "PQ32",
            "IVF256,PQ16",
            "IMI2x8,PQ16",
            "HNSW32",
        ] {
            let spec: IndexSpec = s.parse().unwrap();
            assert_eq!(spec.to_string(), s);
        }
        assert_eq!(
            "PQ8x8".parse::<IndexSpec>().unwrap(),
            IndexSpec::Pq { m: 8 }
        );
        assert_eq!(
            "HNSW16,Flat".parse::<IndexSpec>().unwrap(),
            IndexSpec::Hnsw { m: 16 }
        );
        assert_eq!(
            "IMI2x4,PQ8".parse::<IndexSpec>().unwrap().nlist(),
            Some(256)
        );
    }

    #[test]
    fn refuses_bad_specs_with_the_grammar() {
        for bad in [
            "",
            "flat",
            "IVF,Flat",
            "IVF0,Flat",
            "IVF-3,Flat",
            "PQ8x4",
            "IVF10,PQ",
            "HNSW1",
            "IMI2x20,PQ8",
            "LSH",
            "IVF64,Flat,Flat",
        ] {
            let e = bad.parse::<IndexSpec>().unwrap_err().to_string();
            assert!(e.contains(bad), "{e}");
            assert!(
                e.contains("IVF{nlist}")
                    || e.contains("M ≤ 256")
                    || e.contains("12 bits")
                    || e.contains("8-bit"),
                "{e}"
            );
        }
        let s: IndexSpec = "IVF100,PQ7".parse().unwrap();
        assert!(s
            .validate(64, 1000)
            .unwrap_err()
            .to_string()
            .contains("divide"));
        assert!(s.validate(63, 50).is_err());
        assert!("IMI2x4,PQ3"
            .parse::<IndexSpec>()
            .unwrap()
            .validate(6, 300)
            .is_err());
        assert!("IVF16,Flat"
            .parse::<IndexSpec>()
            .unwrap()
            .validate(6, 10)
            .is_err());
    }
}
