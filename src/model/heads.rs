//! Action heads over one shared prefix: the flow-matching head (N Euler steps) and the cIMLE
//! one-step generator, behind one trait so the engine can run either per request.

use std::collections::HashMap;
use std::sync::{Arc, Mutex};

use candle_core::{Result, Tensor};
use serde::{Deserialize, Serialize};

use super::pi05::{ActionExpert, SuffixContext, TimeConditioning};

pub trait ActionHead: Send + Sync {
    fn name(&self) -> &str;
    /// Steps used when a request names none.
    fn default_steps(&self) -> u32;
    /// Largest number of steps a request may ask for.
    fn max_steps(&self) -> u32;
    fn expert(&self) -> &ActionExpert;
    /// Actions in the model's normalised space, `[R, H, D]`, from the initial noise `[R, H, D]`.
    fn sample(&self, ctx: &SuffixContext, noise: &Tensor, steps: Option<u32>) -> Result<Tensor>;
}

/// The Euler schedule of the reference: `t` from 1 down by `dt = -1/N` in f32, while
/// `t >= -dt/2` (so rounding in `t` never adds or drops a step compared with it).
pub fn euler_times(steps: u32) -> (f32, Vec<f32>) {
    let dt = (-1.0f64 / steps as f64) as f32;
    let mut t = 1.0f32;
    let mut out = Vec::with_capacity(steps as usize);
    while t >= -dt / 2.0 {
        out.push(t);
        t += dt;
    }
    (dt, out)
}

/// A cached schedule: `dt` and the time conditioning of every step.
struct Schedule {
    dt: f32,
    steps: Vec<TimeConditioning>,
}

/// Flow matching: `x <- x + dt * v(x, t)` from noise at t = 1 to actions at t = 0.
pub struct FlowHead {
    name: String,
    expert: ActionExpert,
    default_steps: u32,
    max_steps: u32,
    /// Conditioning per step count. The default is computed at load; other counts on first use,
    /// a few of them kept (each holds every layer's modulation for every step).
    schedules: Mutex<HashMap<u32, Arc<Schedule>>>,
}

const EXTRA_SCHEDULES: usize = 4;

impl FlowHead {
    pub fn new(
        name: &str,
        expert: ActionExpert,
        default_steps: u32,
        max_steps: u32,
    ) -> Result<Self> {
        if default_steps == 0 || default_steps > max_steps {
            candle_core::bail!(
                "flow head: need 1 <= default_steps ({default_steps}) <= max_steps ({max_steps})"
            );
        }
        let head = Self {
            name: name.to_string(),
            expert,
            default_steps,
            max_steps,
            schedules: Mutex::new(HashMap::new()),
        };
        let s = head.build_schedule(default_steps)?;
        head.schedules
            .lock()
            .expect("fresh mutex")
            .insert(default_steps, Arc::new(s));
        Ok(head)
    }

    fn build_schedule(&self, steps: u32) -> Result<Schedule> {
        let (dt, times) = euler_times(steps);
        let steps = times
            .iter()
            .map(|&t| self.expert.condition(&[t]))
            .collect::<Result<_>>()?;
        Ok(Schedule { dt, steps })
    }

    fn schedule(&self, steps: u32) -> Result<Arc<Schedule>> {
        if let Some(s) = self.schedules.lock().map_err(|_| poisoned())?.get(&steps) {
            return Ok(s.clone());
        }
        let s = Arc::new(self.build_schedule(steps)?);
        let mut map = self.schedules.lock().map_err(|_| poisoned())?;
        if map.len() <= EXTRA_SCHEDULES {
            map.insert(steps, s.clone());
        }
        Ok(s)
    }
}

fn poisoned() -> candle_core::Error {
    candle_core::Error::Msg("schedule cache poisoned".into())
}

impl ActionHead for FlowHead {
    fn name(&self) -> &str {
        &self.name
    }
    fn default_steps(&self) -> u32 {
        self.default_steps
    }
    fn max_steps(&self) -> u32 {
        self.max_steps
    }
    fn expert(&self) -> &ActionExpert {
        &self.expert
    }

    fn sample(&self, ctx: &SuffixContext, noise: &Tensor, steps: Option<u32>) -> Result<Tensor> {
        let n = steps.unwrap_or(self.default_steps);
        if n == 0 || n > self.max_steps {
            candle_core::bail!("flow steps {n} outside 1..={}", self.max_steps);
        }
        let schedule = self.schedule(n)?;
        let mut x = noise.clone();
        for cond in &schedule.steps {
            let v = self.expert.velocity(ctx, &x, cond)?;
            x = (x + (v * schedule.dt as f64)?)?;
        }
        Ok(x)
    }
}

/// How the one-step generator's output is read.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum CimleOutput {
    /// `z - v(z, 1)`: one Euler step from the flow head's start (the public pi0.5 port).
    #[default]
    Residual,
    /// `action_out_proj` read as the action directly (t still fixed at 1).
    Direct,
}

/// The cIMLE generator: one expert pass at t = 1.
pub struct CimleHead {
    name: String,
    expert: ActionExpert,
    output: CimleOutput,
    /// The t = 1 conditioning, computed once at load.
    cond: TimeConditioning,
}

impl CimleHead {
    pub fn new(name: &str, expert: ActionExpert, output: CimleOutput) -> Result<Self> {
        let cond = expert.condition(&[1.0])?;
        Ok(Self {
            name: name.to_string(),
            expert,
            output,
            cond,
        })
    }

    pub fn output(&self) -> CimleOutput {
        self.output
    }

    /// The generator `G(prefix, z)` in the model's normalised space.
    pub fn generate(&self, ctx: &SuffixContext, z: &Tensor) -> Result<Tensor> {
        let v = self.expert.velocity(ctx, z, &self.cond)?;
        match self.output {
            CimleOutput::Residual => z - v,
            CimleOutput::Direct => Ok(v),
        }
    }
}

impl ActionHead for CimleHead {
    fn name(&self) -> &str {
        &self.name
    }
    fn default_steps(&self) -> u32 {
        1
    }
    fn max_steps(&self) -> u32 {
        1
    }
    fn expert(&self) -> &ActionExpert {
        &self.expert
    }

    fn sample(&self, ctx: &SuffixContext, noise: &Tensor, steps: Option<u32>) -> Result<Tensor> {
        if let Some(s) = steps {
            if s != 1 {
                candle_core::bail!("the cimle head takes exactly one step, not {s}");
            }
        }
        self.generate(ctx, noise)
    }
}
