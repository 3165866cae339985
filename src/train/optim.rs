//! AdamW with saveable state, the warm-up + cosine learning-rate schedule, global-norm gradient
//! clipping and an exponential moving average of the weights.
//!
//! candle-nn's `AdamW` keeps its moments private, so a run could not be resumed with them; this
//! one follows the same update (decoupled weight decay, bias-corrected moments) and exposes
//! its state as named tensors.

use std::collections::HashMap;

use candle_core::backprop::GradStore;
use candle_core::{Result, Tensor, Var};

/// AdamW's hyperparameters; the defaults are PyTorch's except a weight decay of 1e-6.
#[derive(Clone, Debug)]
pub struct AdamWConfig {
    /// Decay of the first moment (mean of gradients).
    pub beta1: f64,
    /// Decay of the second moment (mean of squared gradients).
    pub beta2: f64,
    /// Added to the root of the second moment, against division by zero.
    pub eps: f64,
    /// Decoupled weight decay: each step scales weights by `1 - lr * weight_decay`.
    pub weight_decay: f64,
}

impl Default for AdamWConfig {
    fn default() -> Self {
        Self {
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
            weight_decay: 1e-6,
        }
    }
}

/// AdamW over named variables.
pub struct AdamW {
    cfg: AdamWConfig,
    vars: Vec<(String, Var)>,
    m: Vec<Tensor>,
    v: Vec<Tensor>,
    /// Updates applied so far (the bias correction's exponent).
    pub t: u64,
}

impl AdamW {
    /// An optimiser over `vars` (name, variable) with zero moments.
    pub fn new(vars: Vec<(String, Var)>, cfg: AdamWConfig) -> Result<Self> {
        let m = vars
            .iter()
            .map(|(_, v)| v.as_tensor().zeros_like())
            .collect::<Result<Vec<_>>>()?;
        let v = m.clone();
        Ok(Self {
            cfg,
            vars,
            m,
            v,
            t: 0,
        })
    }

    /// The variables it updates, in the order given to [`AdamW::new`].
    pub fn vars(&self) -> &[(String, Var)] {
        &self.vars
    }

    /// One update with learning rate `lr`; every gradient is first multiplied by `grad_scale`
    /// (the clipping factor). Variables without a gradient are left untouched.
    pub fn step(&mut self, grads: &GradStore, lr: f64, grad_scale: f64) -> Result<()> {
        self.t += 1;
        let (b1, b2) = (self.cfg.beta1, self.cfg.beta2);
        let c1 = 1.0 - b1.powi(self.t as i32);
        let c2 = 1.0 - b2.powi(self.t as i32);
        for (i, (_, var)) in self.vars.iter().enumerate() {
            let Some(g) = grads.get(var.as_tensor()) else {
                continue;
            };
            let g = (g * grad_scale)?;
            let m = ((&self.m[i] * b1)? + (&g * (1.0 - b1))?)?;
            let v = ((&self.v[i] * b2)? + (g.sqr()? * (1.0 - b2))?)?;
            let update = ((&m / c1)? / ((&v / c2)?.sqrt()? + self.cfg.eps)?)?;
            let w = var.as_tensor();
            let decayed = (w * (1.0 - lr * self.cfg.weight_decay))?;
            var.set(&(decayed - (update * lr)?)?)?;
            self.m[i] = m;
            self.v[i] = v;
        }
        Ok(())
    }

    /// The moments as `m.<name>` / `v.<name>` tensors.
    pub fn state(&self) -> HashMap<String, Tensor> {
        let mut out = HashMap::new();
        for (i, (name, _)) in self.vars.iter().enumerate() {
            out.insert(format!("m.{name}"), self.m[i].clone());
            out.insert(format!("v.{name}"), self.v[i].clone());
        }
        out
    }

    /// Restore moments saved by [`AdamW::state`]; every variable must be present.
    pub fn load_state(&mut self, state: &HashMap<String, Tensor>, t: u64) -> Result<()> {
        for (i, (name, var)) in self.vars.iter().enumerate() {
            for (key, slot) in [("m", &mut self.m[i]), ("v", &mut self.v[i])] {
                let k = format!("{key}.{name}");
                let src = state
                    .get(&k)
                    .ok_or_else(|| candle_core::Error::Msg(format!("optimizer state lacks {k}")))?;
                if src.dims() != var.dims() {
                    candle_core::bail!("optimizer state {k} has shape {:?}", src.dims());
                }
                *slot = src.to_device(var.device())?.to_dtype(var.dtype())?;
            }
        }
        self.t = t;
        Ok(())
    }
}

/// Linear warm-up to `peak` over `warmup` steps, then cosine decay to `peak * final_frac` at
/// `total` steps.
pub fn lr_at(step: u64, peak: f64, warmup: u64, total: u64, final_frac: f64) -> f64 {
    if warmup > 0 && step < warmup {
        return peak * (step + 1) as f64 / warmup as f64;
    }
    let span = total.saturating_sub(warmup).max(1) as f64;
    let p = ((step.saturating_sub(warmup)) as f64 / span).min(1.0);
    let cos = 0.5 * (1.0 + (std::f64::consts::PI * p).cos());
    peak * (final_frac + (1.0 - final_frac) * cos)
}

/// The global L2 norm of all gradients of `vars`.
pub fn grad_norm(grads: &GradStore, vars: &[(String, Var)]) -> Result<f64> {
    let mut sq = 0f64;
    for (_, v) in vars {
        if let Some(g) = grads.get(v.as_tensor()) {
            sq += g
                .sqr()?
                .sum_all()?
                .to_dtype(candle_core::DType::F64)?
                .to_scalar::<f64>()?;
        }
    }
    Ok(sq.sqrt())
}

/// The factor that brings the global norm down to `max_norm` (1 when already below or off).
pub fn clip_scale(norm: f64, max_norm: f64) -> f64 {
    if max_norm > 0.0 && norm > max_norm && norm.is_finite() {
        max_norm / norm
    } else {
        1.0
    }
}

/// `ema <- decay * ema + (1 - decay) * w` per variable.
pub struct Ema {
    /// The weight kept of the average each update, in [0, 1] (e.g. 0.999).
    pub decay: f64,
    /// The averages, one per variable in the order of the vars given to [`Ema::new`].
    pub shadow: Vec<Tensor>,
}

impl Ema {
    /// An average starting at the current values of `vars`.
    pub fn new(vars: &[(String, Var)], decay: f64) -> Result<Self> {
        let shadow = vars
            .iter()
            .map(|(_, v)| v.as_tensor().detach().copy())
            .collect::<Result<_>>()?;
        Ok(Self { decay, shadow })
    }

    /// Fold the current values of `vars` (the same list as at [`Ema::new`]) into the average.
    pub fn update(&mut self, vars: &[(String, Var)]) -> Result<()> {
        for (s, (_, v)) in self.shadow.iter_mut().zip(vars) {
            *s = ((&*s * self.decay)? + (v.as_tensor().detach() * (1.0 - self.decay))?)?;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{DType, Device};

    #[test]
    fn schedule_warms_up_then_decays() {
        assert!((lr_at(0, 1.0, 10, 100, 0.0) - 0.1).abs() < 1e-12);
        assert!((lr_at(9, 1.0, 10, 100, 0.0) - 1.0).abs() < 1e-12);
        assert!((lr_at(10, 1.0, 10, 100, 0.0) - 1.0).abs() < 1e-12);
        assert!((lr_at(55, 1.0, 10, 100, 0.0) - 0.5).abs() < 1e-9);
        assert!(lr_at(100, 1.0, 10, 100, 0.1) - 0.1 < 1e-12);
    }

    #[test]
    fn clipping_scales_to_max_norm() {
        let dev = Device::Cpu;
        let w = Var::from_tensor(&Tensor::new(&[3f32, 4.0], &dev).unwrap()).unwrap();
        let loss = (w.as_tensor() * 1.0).unwrap().sum_all().unwrap();
        let grads = loss.backward().unwrap();
        let vars = vec![("w".to_string(), w)];
        let n = grad_norm(&grads, &vars).unwrap();
        assert!((n - 2f64.sqrt()).abs() < 1e-6, "norm {n}");
        assert!((clip_scale(n, 1.0) * n - 1.0).abs() < 1e-9);
        assert_eq!(clip_scale(n, 10.0), 1.0);
    }

    #[test]
    fn ema_update_is_decay_times_shadow_plus_the_rest_times_the_weights() {
        let dev = Device::Cpu;
        let w = Var::from_tensor(&Tensor::new(&[1f32, 2.0], &dev).unwrap()).unwrap();
        let vars = vec![("w".to_string(), w.clone())];
        // Decay 0.75 and dyadic values: every product and sum is exact in f32.
        let mut e = Ema::new(&vars, 0.75).unwrap();
        w.set(&Tensor::new(&[3f32, -2.0], &dev).unwrap()).unwrap();
        e.update(&vars).unwrap();
        // 0.75 * 1 + 0.25 * 3, 0.75 * 2 + 0.25 * -2
        assert_eq!(e.shadow[0].to_vec1::<f32>().unwrap(), vec![1.5, 1.0]);
        e.update(&vars).unwrap();
        // 0.75 * 1.5 + 0.25 * 3, 0.75 * 1 + 0.25 * -2
        assert_eq!(e.shadow[0].to_vec1::<f32>().unwrap(), vec![1.875, 0.25]);
        // The live weights are not touched.
        assert_eq!(w.as_tensor().to_vec1::<f32>().unwrap(), vec![3.0, -2.0]);
    }

    #[test]
    fn adamw_first_step_moves_by_lr_against_gradient_sign() {
        let dev = Device::Cpu;
        let w = Var::from_tensor(&Tensor::new(&[1f32, -1.0], &dev).unwrap()).unwrap();
        let loss = w.as_tensor().sqr().unwrap().sum_all().unwrap();
        let grads = loss.backward().unwrap();
        let cfg = AdamWConfig {
            weight_decay: 0.0,
            ..Default::default()
        };
        let mut opt = AdamW::new(vec![("w".into(), w.clone())], cfg).unwrap();
        opt.step(&grads, 0.1, 1.0).unwrap();
        let got = w
            .as_tensor()
            .to_dtype(DType::F32)
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        assert!(
            (got[0] - 0.9).abs() < 1e-5 && (got[1] + 0.9).abs() < 1e-5,
            "{got:?}"
        );
        assert_eq!(opt.t, 1);
    }
}
