//! `vgloc synth`: write the synthetic city.

use crate::synth::{generate, SynthConfig};
use anyhow::Result;
use clap::Args;
use std::path::PathBuf;

/// `vgloc synth` arguments.
#[derive(Debug, Clone, Args)]
pub struct SynthArgs {
    /// Output dataset root (images/SPLIT/{database,queries} are created inside).
    #[arg(long)]
    pub out: PathBuf,
    #[command(flatten)]
    pub city: CityArgs,
    /// Replace images already in the output folder.
    #[arg(long)]
    pub overwrite: bool,
}

/// Shape of the city (shared by `synth` and `demo`).
#[derive(Debug, Clone, Args)]
pub struct CityArgs {
    /// Seed: the same seed gives the same images, byte for byte.
    #[arg(long, default_value_t = SynthConfig::default().seed)]
    pub seed: u64,
    /// Places visited by queries (the database also gets distractor places).
    #[arg(long, default_value_t = SynthConfig::default().places)]
    pub places: usize,
    /// Image size, height then width.
    #[arg(long, num_args = 2, value_names = ["H", "W"])]
    pub size: Option<Vec<u32>>,
    /// Extra database places that no query visits, as a fraction of --places.
    #[arg(long, default_value_t = SynthConfig::default().distractor_fraction)]
    pub distractors: f32,
    /// Splits to write (each its own district with --places places): train, val, test.
    #[arg(long, value_delimiter = ',', default_value = "test")]
    pub splits: Vec<String>,
}

impl CityArgs {
    /// The generator configuration.
    pub fn config(&self) -> SynthConfig {
        let mut cfg = SynthConfig {
            seed: self.seed,
            places: self.places,
            distractor_fraction: self.distractors,
            splits: self.splits.clone(),
            ..Default::default()
        };
        if let Some(s) = &self.size {
            (cfg.height, cfg.width) = (s[0], s[1]);
        }
        cfg
    }
}

/// Runs `vgloc synth`.
pub fn run(a: SynthArgs) -> Result<()> {
    let s = generate(&a.city.config(), &a.out, a.overwrite)?;
    outln!(
        "{} database and {} query images under {}",
        s.database,
        s.queries,
        s.root.display()
    )?;
    Ok(())
}
