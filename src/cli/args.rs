//! Argument structs that more than one subcommand reads: the model's preprocessing, the
//! aggregator, the dataset, `vgloc index`'s arguments (also read by the sequence build of
//! [`super::seq`]) and the sequence flags of `index` and `eval`. Each subcommand file
//! imports them from here; none imports another for its arguments.

use super::runtime::RuntimeArgs;
use crate::aggregate::{AggregatorKind, AggregatorSpec, L2Mode};
use crate::dataset::LoadOptions;
use crate::index::Metric;
use crate::model::{ChannelOrder, ModelCard, OutputKind, Preprocess};
use crate::query::extract::ExtractOptions;
use crate::sequence::{EvalMode, FrameOrder, Reorder, SeqAggregator, WindowOptions};
use anyhow::{bail, Context, Result};
use clap::Args;
use std::path::{Path, PathBuf};

/// Preprocessing flags; each overrides the model's sidecar (`M.json` next to `M.onnx`).
#[derive(Debug, Clone, Args, Default)]
pub struct PreprocessArgs {
    /// Network input size, height then width.
    #[arg(long, num_args = 2, value_names = ["H", "W"])]
    pub resize: Option<Vec<usize>>,
    /// Per-channel mean of the normalisation (pixels in [0, 1]).
    #[arg(long, num_args = 3, value_names = ["R", "G", "B"], allow_negative_numbers = true)]
    pub mean: Option<Vec<f32>>,
    /// Per-channel standard deviation of the normalisation.
    #[arg(long, num_args = 3, value_names = ["R", "G", "B"])]
    pub std: Option<Vec<f32>>,
    /// Channel order the model expects.
    #[arg(long, value_enum)]
    pub channel_order: Option<ChannelOrder>,
    /// What the model outputs, when there is no sidecar.
    #[arg(long, value_enum)]
    pub model_output: Option<OutputKind>,
}

impl PreprocessArgs {
    /// The model card: the sidecar if present (else ImageNet defaults at 480×640), with flags applied.
    pub fn card_for(&self, model: &Path) -> Result<ModelCard> {
        if !model.is_file() {
            anyhow::bail!(
                "model {} does not exist (see `vgloc models import|build`)",
                model.display()
            );
        }
        let mut card = match ModelCard::load_for(model)? {
            Some(c) => c,
            None => {
                tracing::warn!(
                    "no sidecar {} : using ImageNet mean/std at 480×640 unless flags say otherwise",
                    ModelCard::sidecar_path(model).display()
                );
                ModelCard {
                    name: model
                        .file_stem()
                        .and_then(|s| s.to_str())
                        .unwrap_or("model")
                        .to_string(),
                    preprocess: Preprocess::default(),
                    output: OutputKind::FeatureMap,
                    channels: None,
                    stride: None,
                    provenance: None,
                    weights_sha256: None,
                    transformer: None,
                }
            }
        };
        let p = &mut card.preprocess;
        if let Some(r) = &self.resize {
            (p.height, p.width) = (r[0], r[1]);
        }
        if let Some(m) = &self.mean {
            p.mean = [m[0], m[1], m[2]];
        }
        if let Some(s) = &self.std {
            p.std = [s[0], s[1], s[2]];
        }
        if let Some(o) = self.channel_order {
            p.channel_order = o;
        }
        if let Some(o) = self.model_output {
            card.output = o;
        }
        card.preprocess.validate()?;
        Ok(card)
    }
}

/// Aggregation flags.
#[derive(Debug, Clone, Args)]
pub struct AggregatorArgs {
    /// Aggregation of the feature map into a global descriptor (required unless `index`
    /// gets a trained --head).
    #[arg(long, value_enum)]
    pub aggregator: Option<AggregatorKind>,
    /// NetVLAD's (and CRN's, SALAD's) clusters.
    #[arg(long, default_value_t = 64)]
    pub clusters: usize,
    /// GeM power.
    #[arg(long, default_value_t = 3.0)]
    pub gem_p: f32,
    /// L2 normalisation of local features for the pooling aggregators.
    #[arg(long, value_enum, default_value_t = L2Mode::BeforePool)]
    pub l2: L2Mode,
    /// Reduce descriptors to D dimensions with whitened PCA fitted on the database.
    #[arg(long, value_name = "D")]
    pub pca: Option<usize>,
    /// Local features sampled to fit NetVLAD's k-means.
    #[arg(long, default_value_t = 50_000)]
    pub netvlad_sample: usize,
    /// k-means iterations for NetVLAD.
    #[arg(long, default_value_t = 100)]
    pub kmeans_iters: usize,
    /// Seed of the NetVLAD sampling and k-means.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// NetVLAD's initial assignment weights are S·α·ĉ: 1 is the benchmark's (vladv2=False),
    /// 2 the 2α·ĉ vgloc used before.
    #[arg(long, value_name = "S", default_value_t = crate::aggregate::DEFAULT_ASSIGNMENT_SCALE)]
    pub netvlad_alpha_scale: f32,
    /// Conv-AP's and MixVPR's output channels [default: Conv-AP 512, MixVPR 1024].
    #[arg(long, value_name = "N")]
    pub out_channels: Option<usize>,
    /// Conv-AP's pooled grid, rows and columns.
    #[arg(long, num_args = 2, value_names = ["S1", "S2"], default_values_t = [2, 2])]
    pub convap_cells: Vec<usize>,
    /// MixVPR's row projection size (its descriptor is out-channels × rows).
    #[arg(long, value_name = "N", default_value_t = 4)]
    pub mixvpr_rows: usize,
    /// MixVPR's feature mixers.
    #[arg(long, value_name = "N", default_value_t = 4)]
    pub mixvpr_depth: usize,
    /// SALAD's cluster feature dimension (its clusters are --clusters).
    #[arg(long, value_name = "L", default_value_t = 128)]
    pub salad_cluster_dim: usize,
    /// SALAD's global token dimension.
    #[arg(long, value_name = "G", default_value_t = 256)]
    pub salad_token_dim: usize,
    /// SALAD's hidden width of its three MLPs.
    #[arg(long, value_name = "N", default_value_t = 512)]
    pub salad_hidden: usize,
    /// SALAD with a final Linear to D dimensions and L2: MegaLoc's head is
    /// `--salad-cluster-dim 256 --salad-out-dim 8448`.
    #[arg(long, value_name = "D")]
    pub salad_out_dim: Option<usize>,
    /// SALAD's training dropout after the cluster and score branches' first convolution.
    #[arg(long, value_name = "P", default_value_t = 0.3)]
    pub salad_dropout: f32,
    /// BoQ's projection channels (the tokens' width; attention heads are this / 64).
    #[arg(long, value_name = "P", default_value_t = 512)]
    pub boq_proj_channels: usize,
    /// BoQ's learned queries per block.
    #[arg(long, value_name = "Q", default_value_t = 64)]
    pub boq_queries: usize,
    /// BoQ's blocks.
    #[arg(long, value_name = "N", default_value_t = 2)]
    pub boq_layers: usize,
    /// BoQ's output rows per channel (the descriptor has P × rows dimensions).
    #[arg(long, value_name = "R", default_value_t = 32)]
    pub boq_rows: usize,
    /// MixVPR's mixer hidden size as a multiple of the map's locations.
    #[arg(long, value_name = "R", default_value_t = 1.0)]
    pub mixvpr_ratio: f32,
}

impl AggregatorArgs {
    /// The aggregator specification these flags describe.
    pub fn spec(&self) -> Result<AggregatorSpec> {
        let kind = self.aggregator.with_context(|| {
            format!(
                "--aggregator is required ({})",
                crate::names::or_list(AggregatorKind::ALL, AggregatorKind::as_str)
            )
        })?;
        Ok(AggregatorSpec {
            kind,
            gem_p: self.gem_p,
            l2: self.l2,
            clusters: self.clusters,
            kmeans_iters: self.kmeans_iters,
            sample_size: self.netvlad_sample,
            seed: self.seed,
            assignment_scale: self.netvlad_alpha_scale,
            out_channels: self.out_channels,
            cells: [self.convap_cells[0], self.convap_cells[1]],
            mixvpr: crate::aggregate::MixVprShape {
                out_channels: crate::aggregate::MixVprShape::default().out_channels,
                out_rows: self.mixvpr_rows,
                depth: self.mixvpr_depth,
                mlp_ratio: self.mixvpr_ratio,
            },
            salad: crate::aggregate::SaladShape {
                clusters: self.clusters,
                cluster_dim: self.salad_cluster_dim,
                token_dim: self.salad_token_dim,
                hidden: self.salad_hidden,
                out_dim: self.salad_out_dim,
                dropout: self.salad_dropout,
            },
            boq: crate::aggregate::BoqShape {
                proj_channels: self.boq_proj_channels,
                queries: self.boq_queries,
                layers: self.boq_layers,
                rows: self.boq_rows,
            },
            trained: None,
        })
    }
}

/// Dataset reading flags.
#[derive(Debug, Clone, Args)]
pub struct DatasetArgs {
    /// Split used when a dataset root (ROOT/images/SPLIT/...) is given.
    #[arg(long, default_value = "test")]
    pub split: String,
    /// Skip files whose names are not @east@north@... geotags (with a warning).
    #[arg(long)]
    pub skip_bad_names: bool,
    /// Images per backbone call (tract is fastest per image at 1).
    #[arg(long, default_value_t = crate::query::extract::DEFAULT_BATCH_SIZE)]
    pub batch_size: usize,
    #[command(flatten)]
    pub runtime: RuntimeArgs,
}

impl DatasetArgs {
    /// Loading options.
    pub fn load(&self) -> LoadOptions {
        LoadOptions {
            split: self.split.clone(),
            skip_bad_names: self.skip_bad_names,
        }
    }
    /// Extraction options with a progress label.
    pub fn extract(&self, label: &str) -> Result<ExtractOptions> {
        Ok(ExtractOptions {
            batch_size: self.batch_size,
            progress: label.into(),
            runtime: self.runtime.batch()?,
            ..Default::default()
        })
    }
}

/// `vgloc index` arguments.
#[derive(Debug, Clone, Args)]
pub struct IndexArgs {
    /// ONNX backbone.
    #[arg(long)]
    pub model: PathBuf,
    #[command(flatten)]
    pub preprocess: PreprocessArgs,
    #[command(flatten)]
    pub aggregator: AggregatorArgs,
    /// A trained head (`vgloc train --out HEAD`, or imported by `models build --weights`)
    /// instead of --aggregator: the database describes images with it.
    #[arg(long, value_name = "HEAD", conflicts_with = "aggregator")]
    pub head: Option<PathBuf>,
    /// Database images: a dataset root, a split folder or a bare folder.
    #[arg(long)]
    pub database: PathBuf,
    #[command(flatten)]
    pub dataset: DatasetArgs,
    /// Similarity: inner product (ip) or L2.
    #[arg(long, value_enum, default_value_t = Metric::InnerProduct)]
    pub metric: Metric,
    /// Output database: a file, or a Milvus collection `milvus://HOST:PORT/COLLECTION`
    /// (rewritten when it exists).
    #[arg(long)]
    pub out: PathBuf,
    /// Index type, as a FAISS factory string: Flat, IVF{nlist},Flat, PQ{M}, IVF{nlist},PQ{M},
    /// IMI2x{bits},PQ{M} or HNSW{M}.
    #[arg(long = "index", default_value = "Flat", value_name = "SPEC")]
    pub index: String,
    /// Split the database into S shards searched in parallel.
    #[arg(long, default_value_t = 1, value_name = "S")]
    pub shards: usize,
    #[command(flatten)]
    pub seq: SeqIndexArgs,
}

/// The aggregator of `index`: the flags', or a trained head checked against the model.
pub fn aggregator_spec(
    args: &AggregatorArgs,
    head: Option<&Path>,
    model: &Path,
    card: &ModelCard,
) -> Result<AggregatorSpec> {
    let Some(path) = head else {
        return args.spec();
    };
    let file = crate::train::file::HeadFile::load(path)?;
    let sha = crate::model::zoo::sha256_file(model)?;
    let channels = (card.output == OutputKind::FeatureMap)
        .then_some(card.channels)
        .flatten();
    file.check_model(&sha, channels)
        .with_context(|| format!("--head {}", path.display()))?;
    anyhow::ensure!(
        card.output == OutputKind::FeatureMap,
        "--head needs a model that outputs feature maps"
    );
    Ok(AggregatorSpec {
        kind: file.aggregator.kind(),
        seed: args.seed,
        trained: Some(file.aggregator),
        ..Default::default()
    })
}

/// How frames are ordered and cut into sequences.
#[derive(Debug, Clone, Args, Default)]
pub struct SeqWindowArgs {
    /// Sequences of F frames (odd): centred windows over the ordered frames of each route.
    #[arg(long, value_name = "F")]
    pub seq_len: Option<usize>,
    /// Frames between the centres of consecutive windows [default: 1].
    #[arg(long, value_name = "S")]
    pub seq_stride: Option<usize>,
    /// Order frames by this 1-based field of the @...@ name (7 = first after lat/lon)
    /// instead of by file name.
    #[arg(long, value_name = "N", conflicts_with = "seq_list")]
    pub seq_order_field: Option<usize>,
    /// Order frames by a CSV list, one `path[,route]` per line (unlisted frames are left out).
    #[arg(long, value_name = "CSV")]
    pub seq_list: Option<PathBuf>,
    /// Routes (windows never cross one) by this 1-based name field [default: the folder,
    /// or the list's second column].
    #[arg(long, value_name = "N")]
    pub seq_group_field: Option<usize>,
    /// Also start a new route where consecutive frames are more than M metres apart.
    #[arg(long, value_name = "M")]
    pub seq_max_gap: Option<f64>,
}

impl SeqWindowArgs {
    /// Window options with F = `len`.
    pub fn window(&self, len: usize) -> WindowOptions {
        WindowOptions {
            len,
            stride: self.seq_stride.unwrap_or(1),
            order: match (&self.seq_list, self.seq_order_field) {
                (Some(p), _) => FrameOrder::List(p.clone()),
                (None, Some(f)) => FrameOrder::Field(f),
                (None, None) => FrameOrder::Name,
            },
            group_field: self.seq_group_field,
            max_gap_m: self.seq_max_gap,
        }
    }

    /// Whether a window flag other than --seq-len is given.
    pub fn any_set(&self) -> bool {
        self.seq_len.is_some()
            || self.seq_stride.is_some()
            || self.seq_order_field.is_some()
            || self.seq_list.is_some()
            || self.seq_group_field.is_some()
            || self.seq_max_gap.is_some()
    }
}

/// Sequence flags of `vgloc index`.
#[derive(Debug, Clone, Args, Default)]
pub struct SeqIndexArgs {
    #[command(flatten)]
    pub window: SeqWindowArgs,
    /// How a sequence's frames become one descriptor (with --seq-len) [default: the --head's
    /// when it was trained on sequences, clip for a whole-clip model (timesformer-b16), else
    /// seqvlad]. `fc` and `transformer` are trained layers: they need a --head from `vgloc
    /// train --seq-len F --seq-aggregator ...`; `clip` is the descriptor a whole-clip model
    /// gives for the whole window.
    #[arg(long, value_enum)]
    pub seq_aggregator: Option<SeqAggregator>,
    /// Describe each database sequence with its frames in this order instead of their own
    /// (thesis Table 6.11: order-free aggregators give the same database).
    #[arg(long, value_name = "ORDER", value_enum)]
    pub seq_db_order: Option<Reorder>,
}

impl SeqIndexArgs {
    /// Whether `vgloc index` should build a sequence database; refuses sequence flags
    /// without `--seq-len`.
    pub fn wanted(&self) -> Result<bool> {
        if self.window.seq_len.is_none()
            && (self.window.any_set()
                || self.seq_aggregator.is_some()
                || self.seq_db_order.is_some())
        {
            bail!("sequence flags (--seq-stride, --seq-aggregator, ...) need --seq-len F");
        }
        Ok(self.window.seq_len.is_some())
    }
}

/// Sequence flags of `vgloc eval`.
#[derive(Debug, Clone, Args, Default)]
pub struct SeqEvalArgs {
    /// Sequence matching: query sequences vs database sequences, single query images vs
    /// database sequences, or query sequences vs single database images [default: seq2seq
    /// for a sequence database].
    #[arg(long, value_enum)]
    pub mode: Option<EvalMode>,
    /// Frame order of the query sequences (same database): tests order sensitivity (the
    /// database's own: `index --seq-db-order`).
    #[arg(long, value_enum, default_value_t = Reorder::Normal)]
    pub order: Reorder,
    /// Seed of --order shuffle.
    #[arg(long, default_value_t = 0)]
    pub order_seed: u64,
    #[command(flatten)]
    pub window: SeqWindowArgs,
    /// Sequence aggregator of the queries (seq2im; a sequence database fixes its own)
    /// [default: seqvlad].
    #[arg(long, value_parser = crate::names::subset::<SeqAggregator>(|a| !a.needs_layer()))]
    pub seq_aggregator: Option<SeqAggregator>,
}
