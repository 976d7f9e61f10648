//! The default runtime: ONNX models optimised and run by tract, multithreaded.

use super::{Backbone, BackboneOutput, FeatureMap, ModelCard, OutputKind, Preprocess};
use anyhow::{bail, Context, Result};
use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex, Once};
use tract_onnx::prelude::*;

type Plan = Arc<TypedRunnableModel>;

/// An ONNX model loaded with tract. Plans are compiled per batch size on first use
/// (a fixed input shape lets tract pick its fastest kernels).
pub struct TractBackbone {
    card: ModelCard,
    path: PathBuf,
    model: InferenceModel,
    plans: Mutex<HashMap<usize, Plan>>,
}

static EXECUTOR: Once = Once::new();

/// Sets tract's matrix-multiply thread pool once per process (`threads == 0`: all cores).
pub fn init_threads(threads: usize) {
    EXECUTOR.call_once(|| {
        let n = if threads == 0 {
            std::thread::available_parallelism()
                .map(|n| n.get())
                .unwrap_or(1)
        } else {
            threads
        };
        tract_linalg::multithread::set_default_executor(
            tract_linalg::multithread::Executor::multithread(n),
        );
    });
}

impl TractBackbone {
    /// Loads `path` with the preprocessing and output kind of `card`, checking at once that
    /// the model accepts a `1×3×H×W` input and returns something vgloc can use.
    pub fn load(path: &Path, card: ModelCard) -> Result<Self> {
        init_threads(0);
        card.preprocess.validate()?;
        let model = tract_onnx::onnx()
            .model_for_path(path)
            .map_err(|e| anyhow::anyhow!("{e:?}"))
            .with_context(|| format!("loading ONNX model {}", path.display()))?;
        let inputs = model.input_outlets()?.len();
        if inputs != 1 {
            bail!(
                "model {} has {inputs} inputs; vgloc needs exactly one image input",
                path.display()
            );
        }
        let backbone = TractBackbone {
            card,
            path: path.to_path_buf(),
            model,
            plans: Mutex::new(HashMap::new()),
        };
        backbone.plan(1)?;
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
        let p = &self.card.preprocess;
        let shape = [batch, 3, p.height, p.width];
        let typed = self
            .model
            .clone()
            .with_input_fact(0, f32::fact(shape).into())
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
        check_output_shape(&dims, batch, self.card.output)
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
}

/// Checks that an output shape matches the declared output kind for `batch` images.
fn check_output_shape(dims: &[Option<usize>], batch: usize, kind: OutputKind) -> Result<()> {
    let expected = match kind {
        OutputKind::FeatureMap => 4,
        OutputKind::Descriptor => 2,
    };
    let shown: Vec<String> = dims
        .iter()
        .map(|d| d.map_or("?".into(), |v| v.to_string()))
        .collect();
    if dims.len() != expected || dims.iter().any(|d| d.is_none()) || dims[0] != Some(batch) {
        bail!(
            "output shape [{}] does not fit: expected {} for a batch of {batch}",
            shown.join(","),
            match kind {
                OutputKind::FeatureMap => "N×C×H×W (a feature map)",
                OutputKind::Descriptor => "N×D (a descriptor)",
            }
        );
    }
    if dims.contains(&Some(0)) {
        bail!("output shape [{}] is empty", shown.join(","));
    }
    Ok(())
}

impl Backbone for TractBackbone {
    fn preprocess(&self) -> &Preprocess {
        &self.card.preprocess
    }

    fn name(&self) -> &str {
        &self.card.name
    }

    fn warm_up(&self, batch: usize) -> Result<()> {
        self.plan(batch).map(|_| ())
    }

    fn run(&self, input: &[f32], batch: usize) -> Result<Vec<BackboneOutput>> {
        let p = &self.card.preprocess;
        if batch == 0 || input.len() != batch * p.input_len() {
            bail!(
                "input has {} values, expected {batch}×3×{}×{}",
                input.len(),
                p.height,
                p.width
            );
        }
        let plan = self.plan(batch)?;
        let tensor = Tensor::from_shape(&[batch, 3, p.height, p.width], input)
            .map_err(|e| anyhow::anyhow!("{e}"))?;
        let outputs = plan
            .run(tvec![tensor.into_tvalue()])
            .map_err(|e| anyhow::anyhow!("{e:?}"))
            .context("running the model")?;
        let out = outputs[0]
            .to_plain_array_view::<f32>()
            .map_err(|e| anyhow::anyhow!("{e}"))?;
        let shape = out.shape().to_vec();
        let data: Vec<f32> = out.iter().copied().collect();
        if data.iter().any(|v| !v.is_finite()) {
            bail!("model produced non-finite values (NaN or inf)");
        }
        let per = data.len() / batch;
        Ok(data
            .chunks(per)
            .map(|chunk| match self.card.output {
                OutputKind::FeatureMap => BackboneOutput::FeatureMap(FeatureMap {
                    channels: shape[1],
                    height: shape[2],
                    width: shape[3],
                    data: chunk.to_vec(),
                }),
                OutputKind::Descriptor => BackboneOutput::Descriptor(chunk.to_vec()),
            })
            .collect())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn output_shapes_are_checked_against_the_declared_kind() {
        assert!(check_output_shape(
            &[Some(2), Some(8), Some(3), Some(4)],
            2,
            OutputKind::FeatureMap
        )
        .is_ok());
        let e = check_output_shape(&[Some(2), Some(8)], 2, OutputKind::FeatureMap).unwrap_err();
        assert!(e.to_string().contains("N×C×H×W"), "{e}");
        assert!(check_output_shape(&[Some(1), Some(8)], 2, OutputKind::Descriptor).is_err());
        assert!(check_output_shape(&[Some(2), None], 2, OutputKind::Descriptor).is_err());
        assert!(check_output_shape(&[Some(2), Some(0)], 2, OutputKind::Descriptor).is_err());
    }
}
