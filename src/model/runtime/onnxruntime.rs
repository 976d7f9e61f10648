//! The onnxruntime runtime: the same ONNX file run by the onnxruntime library (opened at
//! run time, see [`super::library`]) through the `ort` crate, with the settings a Python
//! user gets by default (all graph optimisations, sequential execution, one inter-op
//! thread) and `Threads` intra-op threads. A session runs one call at a time, so runs take
//! sessions from a [`super::Stock`] keyed by batch and threads and give them back.

use super::library::OrtLibrary;
use super::{check_input, transformer_io, Backbone, BackboneOutput, InFlight, RuntimeKind};
use super::{Stock, Threads};
use crate::model::zoo::dinov2::CLS_OUTPUT;
use crate::model::{ModelCard, Preprocess};
use anyhow::{bail, Context, Result};
use ort::session::builder::GraphOptimizationLevel;
use ort::session::Session;
use ort::value::TensorRef;
use prost::Message;
use std::path::{Path, PathBuf};
use tract_onnx::pb::tensor_shape_proto::{dimension, Dimension};
use tract_onnx::pb::{type_proto, ModelProto};

/// An ONNX model run by onnxruntime.
pub struct OrtBackbone {
    card: ModelCard,
    path: PathBuf,
    model: ModelProto,
    lib: &'static OrtLibrary,
    threads: Threads,
    in_flight: InFlight,
    /// Sessions by (batch, intra-op threads).
    sessions: Stock<(usize, usize), Session>,
}

fn ort_err(e: impl std::fmt::Display) -> anyhow::Error {
    anyhow::anyhow!("{e}")
}

impl OrtBackbone {
    /// Loads `path` with `card`, then runs one zero image to check that onnxruntime accepts
    /// the model at the card's input size and returns an output vgloc can use.
    pub fn load(
        path: &Path,
        card: ModelCard,
        threads: Threads,
        lib: &'static OrtLibrary,
    ) -> Result<Self> {
        card.preprocess.validate()?;
        let model = crate::model::onnx_build::load_model(path)?;
        let inputs = model.graph.as_ref().map_or(0, |g| {
            let init: Vec<&str> = g.initializer.iter().map(|t| t.name.as_str()).collect();
            g.input
                .iter()
                .filter(|i| !init.contains(&i.name.as_str()))
                .count()
        });
        if inputs != 1 {
            bail!(
                "model {} has {inputs} inputs; vgloc needs exactly one image input",
                path.display()
            );
        }
        let backbone = OrtBackbone {
            card,
            path: path.to_path_buf(),
            model,
            lib,
            threads,
            in_flight: InFlight::default(),
            sessions: Stock::new(),
        };
        backbone
            .warm_up(transformer_io::min_batch(&backbone.card))
            .with_context(|| format!("model {} in onnxruntime", path.display()))?;
        Ok(backbone)
    }

    /// The library this backbone runs on.
    pub fn library(&self) -> &OrtLibrary {
        self.lib
    }

    fn session(&self, batch: usize, threads: usize) -> Result<Session> {
        let p = &self.card.preprocess;
        let (shape, _) = transformer_io::input_shape(&self.card, batch)?;
        let mut model = self.model.clone();
        declare_input_shape(&mut model, &shape)?;
        Session::builder(&self.lib.env)
            .map_err(ort_err)?
            .with_optimization_level(GraphOptimizationLevel::All)
            .map_err(ort_err)?
            .with_intra_threads(threads)
            .map_err(ort_err)?
            .with_inter_threads(1)
            .map_err(ort_err)?
            // Where runs of different thread counts share the cores (a server), idle pool
            // threads must not spin on cores another run needs.
            .with_intra_op_spinning(self.threads.per_run == self.threads.solo)
            .map_err(ort_err)?
            .commit_from_memory(&model.encode_to_vec())
            .map_err(ort_err)
            .with_context(|| {
                format!(
                    "onnxruntime cannot load {} at input {batch}×3×{}×{} (check --resize or the sidecar)",
                    self.path.display(),
                    p.height,
                    p.width
                )
            })
    }

    fn run_session(
        &self,
        session: &mut Session,
        input: &[f32],
        batch: usize,
    ) -> Result<Vec<BackboneOutput>> {
        let (in_shape, n_out) = transformer_io::input_shape(&self.card, batch)?;
        let tensor = TensorRef::from_array_view((in_shape, input)).map_err(ort_err)?;
        let outputs = session
            .run(ort::inputs![tensor])
            .map_err(ort_err)
            .context("running the model in onnxruntime")?;
        let (shape, data) = outputs[0]
            .try_extract_tensor::<f32>()
            .map_err(ort_err)
            .context("the model's first output is not a float32 tensor")?;
        let shape: Vec<usize> = shape.iter().map(|&d| d.max(0) as usize).collect();
        let maps = transformer_io::split(&self.card, &shape, data, n_out)
            .with_context(|| format!("model {}", self.path.display()))?;
        let Some(cls) = outputs.get(CLS_OUTPUT) else {
            return Ok(maps);
        };
        let (shape, data) = cls
            .try_extract_tensor::<f32>()
            .map_err(ort_err)
            .context("the model's class-token output is not a float32 tensor")?;
        let shape: Vec<usize> = shape.iter().map(|&d| d.max(0) as usize).collect();
        super::attach_tokens(maps, &shape, data)
    }
}

impl Backbone for OrtBackbone {
    fn preprocess(&self) -> &Preprocess {
        &self.card.preprocess
    }

    fn name(&self) -> &str {
        &self.card.name
    }

    fn runtime(&self) -> RuntimeKind {
        RuntimeKind::Onnxruntime
    }

    fn threads(&self) -> Threads {
        self.threads
    }

    /// Makes the sessions of both thread counts for `batch` and runs each once.
    fn warm_up(&self, batch: usize) -> Result<()> {
        let zeros = vec![0f32; batch * self.card.preprocess.input_len()];
        let mut counts = vec![self.threads.per_run, self.threads.solo];
        counts.dedup();
        for threads in counts {
            let key = (batch, threads);
            let mut s = self.sessions.take(key, || self.session(batch, threads))?;
            let out = self.run_session(&mut s, &zeros, batch);
            self.sessions.give(key, s);
            out?;
        }
        Ok(())
    }

    fn run(&self, input: &[f32], batch: usize) -> Result<Vec<BackboneOutput>> {
        check_input(&self.card.preprocess, input, batch)?;
        let (_slot, threads) = self.in_flight.enter(self.threads);
        let key = (batch, threads);
        let mut s = self.sessions.take(key, || self.session(batch, threads))?;
        let out = self.run_session(&mut s, input, batch);
        self.sessions.give(key, s);
        out
    }
}

/// Re-declares the model's input as `shape` unless its declared shape already fits (or is
/// symbolic); returns whether it changed. onnxruntime refuses an input of another size than
/// a fixed declared one, where tract takes the size as an input fact: this gives both the
/// same graph at the same size. Fixed output and intermediate shapes are dropped, as they
/// would contradict the new input size.
pub fn declare_input_shape(m: &mut ModelProto, shape: &[usize]) -> Result<bool> {
    let graph = m.graph.as_mut().context("ONNX model has no graph")?;
    let input = graph.input.first_mut().context("ONNX model has no input")?;
    let Some(type_proto::Value::TensorType(t)) =
        input.r#type.as_mut().and_then(|t| t.value.as_mut())
    else {
        bail!("the ONNX input is not a tensor");
    };
    let dims = &mut t.shape.get_or_insert_with(Default::default).dim;
    let fits = dims.len() == shape.len()
        && dims.iter().zip(shape).all(|(d, &s)| match d.value {
            Some(dimension::Value::DimValue(v)) => v as usize == s,
            _ => true,
        });
    if fits {
        return Ok(false);
    }
    *dims = shape
        .iter()
        .map(|&s| Dimension {
            value: Some(dimension::Value::DimValue(s as i64)),
            ..Default::default()
        })
        .collect();
    for o in &mut graph.output {
        if let Some(type_proto::Value::TensorType(t)) =
            o.r#type.as_mut().and_then(|t| t.value.as_mut())
        {
            t.shape = None;
        }
    }
    graph.value_info.clear();
    Ok(true)
}
