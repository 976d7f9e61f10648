//! A layer's graph side: its parameters as candle variables looked up by name ([`Vars`]),
//! and the small differentiable operations graphs are made of ([`ops`]).

pub mod ops;

use anyhow::{Context, Result};
use candle_core::{Device, Tensor, Var};

use super::{Layout, Param};

/// One layer's parameters as variables (or constants), by name.
pub struct Vars {
    /// Whose they are, for messages.
    owner: String,
    /// Name, variable, in the layer's parameter order.
    vars: Vec<(String, Var)>,
    /// The random stream of a training step's dropout masks; none outside training steps,
    /// where [`Vars::dropout`] is the identity (as `model.eval()`).
    dropout: Option<std::cell::RefCell<crate::rng::Rng>>,
}

impl Vars {
    /// Variables holding `params`' current values (`owner` names the layer in errors).
    pub fn new(owner: &str, params: &[Param]) -> Result<Vars> {
        let vars = params
            .iter()
            .map(|p| {
                let v = Var::from_slice(p.values, p.shape.as_slice(), &Device::Cpu)
                    .with_context(|| format!("the engine's copy of {owner}'s {}", p.name))?;
                Ok((p.name.clone(), v))
            })
            .collect::<Result<_>>()?;
        Ok(Vars {
            owner: owner.to_string(),
            vars,
            dropout: None,
        })
    }

    /// The same variables in training mode: [`dropout`](Self::dropout) draws its masks
    /// from `seed`.
    pub fn training(mut self, seed: u64) -> Vars {
        self.dropout = Some(std::cell::RefCell::new(crate::rng::Rng::new(seed)));
        self
    }

    /// `nn.Dropout(p)` on `x`: in training mode each value is zeroed with probability `p`
    /// and the others scaled by `1 / (1 − p)`; otherwise `x` itself.
    pub fn dropout(&self, x: &Tensor, p: f32) -> Result<Tensor> {
        let Some(rng) = self.dropout.as_ref().filter(|_| p > 0.0) else {
            return Ok(x.clone());
        };
        anyhow::ensure!(p < 1.0, "dropout {p} zeroes everything");
        let keep = 1.0 / (1.0 - p);
        let mut rng = rng.borrow_mut();
        let mask: Vec<f32> = (0..x.elem_count())
            .map(|_| if rng.f32() < p { 0.0 } else { keep })
            .collect();
        let mask = Tensor::from_vec(mask, x.dims(), x.device())?;
        Ok((x * mask)?)
    }

    /// Variables for `values` laid out as `layout` (a tail's values, kept apart from it).
    pub fn from_layout(owner: &str, layout: &Layout, values: &[f32]) -> Result<Vars> {
        layout.check_len(values, owner)?;
        let params: Vec<Param> = layout
            .slots()
            .iter()
            .map(|s| Param::new(s.name.clone(), &s.shape, &values[s.range()]))
            .collect();
        Vars::new(owner, &params)
    }

    /// Variables holding `tensors` (name, value; of any float type), in that order.
    pub fn of_tensors(owner: &str, tensors: Vec<(String, Tensor)>) -> Result<Vars> {
        let vars = tensors
            .into_iter()
            .map(|(name, t)| Ok((name, Var::from_tensor(&t)?)))
            .collect::<Result<_>>()?;
        Ok(Vars {
            owner: owner.to_string(),
            vars,
            dropout: None,
        })
    }

    /// The parameter named `name`.
    pub fn get(&self, name: &str) -> Result<&Tensor> {
        match self.vars.iter().find(|(n, _)| n == name) {
            Some((_, v)) => Ok(v.as_tensor()),
            None => {
                let names: Vec<&str> = self.vars.iter().map(|(n, _)| n.as_str()).collect();
                anyhow::bail!(
                    "{}'s graph reads a parameter {name} it does not have (it has {names:?})",
                    self.owner
                )
            }
        }
    }

    /// `x · wᵀ + b` over the last dimension of `x` (…×in) with `name.weight` (out×in) and
    /// `name.bias`: an `nn.Linear` by its name.
    pub fn linear(&self, x: &Tensor, name: &str) -> Result<Tensor> {
        let w = self.get(&format!("{name}.weight"))?;
        let b = self.get(&format!("{name}.bias"))?;
        Ok(x.broadcast_matmul(&w.t()?)?.broadcast_add(b)?)
    }

    /// A 1×1 convolution `name` (weight out×in×1×1, bias out) of `x` (B×in×L): B×out×L.
    pub fn conv1x1(&self, x: &Tensor, name: &str) -> Result<Tensor> {
        let w = self.get(&format!("{name}.weight"))?;
        let out = w.dims()[0];
        let b = self.get(&format!("{name}.bias"))?.reshape((1, out, 1))?;
        let w = w.reshape((out, w.elem_count() / out))?;
        Ok(w.broadcast_matmul(x)?.broadcast_add(&b)?)
    }

    /// `nn.LayerNorm` `name` (weight and bias, PyTorch's ε) over the last dimension of `x`.
    pub fn layer_norm(&self, x: &Tensor, name: &str) -> Result<Tensor> {
        let w = self.get(&format!("{name}.weight"))?;
        let b = self.get(&format!("{name}.bias"))?;
        let eps = f64::from(super::LAYER_NORM_EPS);
        Ok(ops::layer_norm(x, w, b, eps)?)
    }

    /// Every variable with its name, in the layer's parameter order.
    pub fn named(&self) -> &[(String, Var)] {
        &self.vars
    }
}
