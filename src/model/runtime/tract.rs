//! The built-in runtime: ONNX models optimised and run by tract. Plans are compiled per
//! batch size; a run takes `Threads` from [`super::InFlight`]: one thread runs on the
//! calling thread (the throughput layout: one plan per worker, batch-1 inputs in
//! parallel), more take a private thread pool of that size from a [`super::Stock`].

use super::{check_input, transformer_io, Backbone, BackboneOutput, InFlight, RuntimeKind};
use super::{Stock, Threads};
use crate::model::zoo::dinov2::CLS_OUTPUT;
use crate::model::{ModelCard, Preprocess};
use anyhow::{bail, Context, Result};
use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex, Once};
use tract_linalg::multithread::{multithread_tract_scope, Executor};
use tract_onnx::prelude::*;

type Plan = Arc<TypedRunnableModel>;

/// An ONNX model loaded with tract. Plans are compiled per batch size on first use
/// (a fixed input shape lets tract pick its fastest kernels).
pub struct TractBackbone {
    card: ModelCard,
    path: PathBuf,
    model: InferenceModel,
    /// The index of the class-token output, if the model has one.
    cls: Option<usize>,
    plans: Mutex<HashMap<usize, Plan>>,
    threads: Threads,
    in_flight: InFlight,
    pools: Stock<usize, Executor>,
}

static EXECUTOR: Once = Once::new();

/// Sets tract's default matrix-multiply thread pool once per process (`threads == 0`: all
/// cores), used by tract code that runs outside a [`TractBackbone`] (model analysis).
pub fn init_threads(threads: usize) {
    EXECUTOR.call_once(|| {
        tract_linalg::multithread::set_default_executor(Executor::multithread(super::resolve(
            threads,
        )));
    });
}

impl TractBackbone {
    /// Loads `path` with one thread per run (see [`TractBackbone::load_with`]).
    pub fn load(path: &Path, card: ModelCard) -> Result<Self> {
        Self::load_with(path, card, Threads::default())
    }

    /// Loads `path` with the preprocessing and output kind of `card`, checking at once that
    /// the model accepts a `1×3×H×W` input and returns something vgloc can use.
    pub fn load_with(path: &Path, card: ModelCard, threads: Threads) -> Result<Self> {
        card.preprocess.validate()?;
        let model = tract_onnx::onnx()
            .model_for_path(path)
            .map_err(|e| {
                // Bytes that are no protobuf at all: say so as onnxruntime's path does.
                let text = format!("{e:?}");
                if text.contains("decode Protobuf") {
                    anyhow::anyhow!("{} is not an ONNX model: {text}", path.display())
                } else {
                    anyhow::anyhow!("{text}")
                }
            })
            .with_context(|| format!("loading ONNX model {}", path.display()))?;
        let inputs = model.input_outlets()?.len();
        if inputs != 1 {
            bail!(
                "model {} has {inputs} inputs; vgloc needs exactly one image input",
                path.display()
            );
        }
        let outlets = model.output_outlets()?;
        let cls = (outlets.iter()).position(|o| model.outlet_label(*o) == Some(CLS_OUTPUT));
        let backbone = TractBackbone {
            card,
            path: path.to_path_buf(),
            cls: cls.filter(|&i| i > 0),
            model,
            plans: Mutex::new(HashMap::new()),
            threads,
            in_flight: InFlight::default(),
            pools: Stock::new(),
        };
        backbone.plan(transformer_io::min_batch(&backbone.card))?;
        Ok(backbone)
    }

    /// Path the model was loaded from.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// The sidecar this backbone runs with.
    pub fn card(&self) -> &ModelCard {
        &self.card
    }

    fn plan(&self, batch: usize) -> Result<Plan> {
        if let Some(p) = self.plans.lock().expect("plan cache poisoned").get(&batch) {
            return Ok(p.clone());
        }
        let (shape, outputs) = transformer_io::input_shape(&self.card, batch)?;
        let typed = self
            .model
            .clone()
            .with_input_fact(0, f32::fact(&shape).into())
            .and_then(|m| m.into_optimized())
            .map_err(|e| anyhow::anyhow!("{e:?}"))
            .with_context(|| {
                format!(
                    "model {} does not accept an input of shape {shape:?} (check --resize or the sidecar)",
                    self.path.display()
                )
            })?;
        let out = typed.output_fact(0).map_err(|e| anyhow::anyhow!("{e}"))?;
        let dims: Vec<Option<usize>> = out
            .shape
            .iter()
            .map(|d| d.as_i64().and_then(|v| usize::try_from(v).ok()))
            .collect();
        transformer_io::check_output(&self.card, &dims, outputs)
            .with_context(|| format!("model {}", self.path.display()))?;
        let plan = typed
            .into_runnable()
            .map_err(|e| anyhow::anyhow!("{e:?}"))?;
        self.plans
            .lock()
            .expect("plan cache poisoned")
            .insert(batch, plan.clone());
        Ok(plan)
    }

    /// Runs `plan` with `threads` intra-op threads.
    fn run_plan(&self, plan: &Plan, tensor: Tensor, threads: usize) -> Result<TVec<TValue>> {
        let run = |exec: Executor| {
            multithread_tract_scope(exec, || plan.run(tvec![tensor.into_tvalue()]))
                .map_err(|e| anyhow::anyhow!("{e:?}"))
                .context("running the model")
        };
        if threads <= 1 {
            return run(Executor::SingleThread);
        }
        let pool = self
            .pools
            .take(threads, || Ok(Executor::multithread(threads)))?;
        let out = run(pool.clone());
        self.pools.give(threads, pool);
        out
    }
}

impl Backbone for TractBackbone {
    fn preprocess(&self) -> &Preprocess {
        &self.card.preprocess
    }

    fn name(&self) -> &str {
        &self.card.name
    }

    fn runtime(&self) -> RuntimeKind {
        RuntimeKind::Tract
    }

    fn threads(&self) -> Threads {
        self.threads
    }

    fn warm_up(&self, batch: usize) -> Result<()> {
        self.plan(batch).map(|_| ())
    }

    fn run(&self, input: &[f32], batch: usize) -> Result<Vec<BackboneOutput>> {
        check_input(&self.card.preprocess, input, batch)?;
        let (shape, n_out) = transformer_io::input_shape(&self.card, batch)?;
        let plan = self.plan(batch)?;
        let tensor = Tensor::from_shape(&shape, input).map_err(|e| anyhow::anyhow!("{e}"))?;
        let (_slot, threads) = self.in_flight.enter(self.threads);
        let outputs = self.run_plan(&plan, tensor, threads)?;
        let out = outputs[0]
            .to_plain_array_view::<f32>()
            .map_err(|e| anyhow::anyhow!("{e}"))?;
        let shape = out.shape().to_vec();
        let data: Vec<f32> = out.iter().copied().collect();
        let maps = transformer_io::split(&self.card, &shape, &data, n_out)?;
        let Some(cls) = self.cls.and_then(|i| outputs.get(i)) else {
            return Ok(maps);
        };
        let cls = cls
            .to_plain_array_view::<f32>()
            .map_err(|e| anyhow::anyhow!("{e}"))?;
        let data: Vec<f32> = cls.iter().copied().collect();
        super::attach_tokens(maps, cls.shape(), &data)
    }
}
