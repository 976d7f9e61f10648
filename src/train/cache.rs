//! The frozen backbone's feature maps, computed once through the query side's extraction
//! and kept as f16 (half the memory of f32; descriptors are computed from them in f32).

use anyhow::{bail, ensure, Result};
use half::f16;
use std::path::PathBuf;

use crate::model::{Backbone, BackboneOutput, FeatureMap};
use crate::query::extract::{for_each_output, ExtractOptions};

/// Feature maps of a list of images, stored as f16.
#[derive(Debug, Clone, Default)]
pub struct MapCache {
    channels: usize,
    shapes: Vec<(usize, usize)>,
    data: Vec<Vec<f16>>,
    /// Whether a map came with a class token, which the cache does not keep.
    tokens_dropped: bool,
}

impl MapCache {
    /// Whether the backbone gave class tokens, which were not kept (SALAD's global token).
    pub fn tokens_dropped(&self) -> bool {
        self.tokens_dropped
    }

    /// Adds a map; all maps must have the same channel count.
    pub fn push(&mut self, map: &FeatureMap) -> Result<()> {
        ensure!(
            map.data.len() == map.channels * map.locations() && map.locations() > 0,
            "feature map is empty or inconsistent ({}×{}×{}, {} values)",
            map.channels,
            map.height,
            map.width,
            map.data.len()
        );
        if self.data.is_empty() {
            self.channels = map.channels;
        }
        ensure!(
            map.channels == self.channels,
            "feature maps disagree on channels: {} vs {}",
            map.channels,
            self.channels
        );
        self.tokens_dropped |= map.token.is_some();
        self.shapes.push((map.height, map.width));
        self.data
            .push(map.data.iter().map(|&v| f16::from_f32(v)).collect());
        Ok(())
    }

    /// Number of maps.
    pub fn len(&self) -> usize {
        self.data.len()
    }

    /// Whether there is none.
    pub fn is_empty(&self) -> bool {
        self.data.is_empty()
    }

    /// Channels of every map.
    pub fn channels(&self) -> usize {
        self.channels
    }

    /// Bytes held by the f16 values.
    pub fn bytes(&self) -> usize {
        self.data.iter().map(|d| d.len() * 2).sum()
    }

    /// Map `i` in f32.
    pub fn get(&self, i: usize) -> FeatureMap {
        let (height, width) = self.shapes[i];
        FeatureMap {
            channels: self.channels,
            height,
            width,
            data: self.data[i].iter().map(|v| v.to_f32()).collect(),
            // Not stored: the class token (see FeatureMap).
            token: None,
        }
    }
}

/// Runs the backbone over `paths` and caches their maps. `budget` is the bytes the whole
/// training cache may still use; exceeding it is an error that says what to change.
pub fn extract(
    backbone: &dyn Backbone,
    paths: &[PathBuf],
    label: &str,
    budget: usize,
) -> Result<MapCache> {
    let mut cache = MapCache::default();
    let opts = ExtractOptions {
        progress: label.into(),
        ..Default::default()
    };
    for_each_output(backbone, paths, &opts, |i, out| {
        let BackboneOutput::FeatureMap(fm) = out else {
            bail!("training needs a model that outputs feature maps (this one outputs descriptors)")
        };
        cache.push(&fm)?;
        let projected = cache.bytes() / cache.len() * paths.len();
        ensure!(
            projected <= budget,
            "the feature-map cache would need {:.0} MB for the {label} images ({} of {}×{}×{} as f16) \
             but only {:.0} MB of --cache-mb is left: lower --resize or raise --cache-mb",
            projected as f64 / 1e6,
            paths.len(),
            fm.channels,
            fm.height,
            fm.width,
            budget as f64 / 1e6
        );
        let _ = i;
        Ok(())
    })?;
    Ok(cache)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn f16_round_trip_and_channel_check() {
        let map = FeatureMap::new(2, 1, 2, vec![0.5, -1.25, 3.0, 1e-3]).unwrap();
        let mut c = MapCache::default();
        c.push(&map).unwrap();
        let back = c.get(0);
        assert_eq!((back.channels, back.height, back.width), (2, 1, 2));
        for (a, b) in back.data.iter().zip(&map.data) {
            assert!((a - b).abs() <= 1e-3 * b.abs().max(1.0), "{a} vs {b}");
        }
        assert_eq!(c.bytes(), 8);
        let other = FeatureMap::new(3, 1, 1, vec![0.0; 3]).unwrap();
        let e = c.push(&other).unwrap_err().to_string();
        assert!(e.contains("disagree on channels: 3 vs 2"), "{e}");
    }
}
