//! The building blocks shared by the models.

use ogd_checkpoints::weights::{Init, Weights};
use tch::{Kind, Tensor};

use crate::Result;

/// y = x W^T + b (+ a LoRA delta). `weight`: [out, in]; `bias`: [out].
pub struct Linear {
    pub weight: Tensor,
    /// The stored name `weight` was read from (empty for layers made in code): where a merged
    /// adapter is written back (`ogd export --merged`).
    pub key: String,
    pub bias: Option<Tensor>,
    /// An adapter on this layer (`crate::adapter`, put there by `crate::lora`), unless merged into `weight`.
    pub lora: Option<crate::adapter::Lora>,
}

impl Linear {
    /// `bias`: load `bias` [out] too.
    pub fn new(w: &Weights, in_dim: i64, out_dim: i64, bias: bool) -> Result<Linear> {
        let weight = w.get("weight", &[out_dim, in_dim], Init::Normal)?;
        let bias = if bias { Some(w.get("bias", &[out_dim], Init::Normal)?) } else { None };
        Ok(Linear { weight, key: w.key("weight"), bias, lora: None })
    }

    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let y = x.f_linear(&self.weight, self.bias.as_ref())?;
        match &self.lora {
            Some(l) if !l.merged => ogd_ops::phases::phase("lora", || l.add_to(&y, x)),
            _ => Ok(y),
        }
    }
}

/// RMSNorm as Qwen2 and InternViT compute it: w * (x_f32 * rsqrt(mean(x_f32^2) + eps)).to(x dtype).
pub struct RmsNorm {
    pub weight: Tensor,
    pub eps: f64,
}

impl RmsNorm {
    pub fn new(w: &Weights, dim: i64, eps: f64) -> Result<RmsNorm> {
        Ok(RmsNorm { weight: w.get("weight", &[dim], Init::Ones)?, eps })
    }

    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        ogd_ops::phases::phase("norm", || {
            let kind = x.kind();
            let xf = x.f_to_kind(Kind::Float)?;
            let var = xf.f_square()?.f_mean_dim([-1i64].as_slice(), true, Kind::Float)?;
            let normed = (xf * (var + self.eps).f_rsqrt()?).f_to_kind(kind)?;
            Ok(self.weight.f_mul(&normed)?)
        })
    }
}
