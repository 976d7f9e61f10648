//! The `[search]` section of the configuration: the search knobs of approximate indexes.

use serde::{Deserialize, Serialize};

/// `nprobe` (IVF, IMI) and `ef_search` (HNSW) of the served database; a request may set
/// its own (`/localize?nprobe=N&ef_search=N`) up to the maxima, which bound its CPU time.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Search {
    /// Inverted lists visited per query when the request names none.
    pub nprobe: usize,
    /// HNSW candidate list size when the request names none.
    pub ef_search: usize,
    /// Largest `nprobe` a request may ask for.
    pub max_nprobe: usize,
    /// Largest `ef_search` a request may ask for.
    pub max_ef_search: usize,
}

impl Default for Search {
    fn default() -> Self {
        let p = crate::index::SearchParams::default();
        Search {
            nprobe: p.nprobe,
            ef_search: p.ef_search,
            max_nprobe: 4096,
            max_ef_search: 4096,
        }
    }
}
