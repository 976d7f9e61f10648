//! The descriptor database and its search: [`exact`] k-nearest-neighbour search on a faer
//! matrix product, [`store`] the persistent database file.

pub mod exact;
pub mod store;

pub use exact::{search, Neighbor};
pub use store::{Database, DbMeta};

use serde::{Deserialize, Serialize};

/// Similarity used to rank database images.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum Metric {
    /// Inner product (cosine for unit descriptors); higher is closer.
    #[default]
    InnerProduct,
    /// Squared Euclidean distance; lower is closer.
    L2,
}

impl std::str::FromStr for Metric {
    type Err = anyhow::Error;
    fn from_str(s: &str) -> anyhow::Result<Self> {
        match s {
            "ip" | "inner_product" | "cosine" => Ok(Metric::InnerProduct),
            "l2" => Ok(Metric::L2),
            other => anyhow::bail!("unknown metric {other:?}: expected ip or l2"),
        }
    }
}
