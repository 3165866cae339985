//! The IMLE-VLA authors' training recipes as presets (`--recipe libero|droid`), and how a
//! recipe, explicit flags and the trainer's defaults combine into one `TrainConfig`.
//!
//! Values from the authors' released configs (see shared/reference/imle-vla-authors.md): LIBERO
//! starts from pi05_libero, chunk 50, batch 140, peak lr 1.25e-5 cosine, AdamW weight decay 1e-2,
//! EMA 0.999, 10k steps; DROID starts from pi05_droid, chunk 16, batch 96, peak lr 1.75e-5, EMA
//! 0.99; both m = 2, mean-squared distance, no epsilon. Warm-up and the final learning-rate
//! fraction are not part of what the reference records, so they stay the trainer's own unless
//! given.

use anyhow::{bail, Result};
use serde::{Deserialize, Serialize};

use super::trainer::TrainConfig;

/// A training preset of the IMLE-VLA authors (the value of `--recipe`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum Recipe {
    /// LIBERO from pi05_libero: chunk 50, batch 140, lr 1.25e-5, EMA 0.999, 10k steps.
    Libero,
    /// DROID from pi05_droid: chunk 16, batch 96, lr 1.75e-5, EMA 0.99.
    Droid,
}

/// What a recipe fixes.
#[derive(Clone, Debug, PartialEq)]
pub struct RecipeValues {
    /// Peak learning rate.
    pub lr: f64,
    /// AdamW's decoupled weight decay.
    pub weight_decay: f64,
    /// EMA decay of the published head weights.
    pub ema: f64,
    /// The action chunk the recipe trains (the checkpoint's horizon must be this).
    pub chunk: usize,
    /// Candidates per sample.
    pub m: usize,
    /// Samples per step.
    pub batch_size: usize,
    /// Total steps; `None`: the recipe records none, so the trainer's default applies.
    pub steps: Option<u64>,
}

impl Recipe {
    /// The values this recipe fixes.
    pub fn values(self) -> RecipeValues {
        match self {
            Recipe::Libero => RecipeValues {
                lr: 1.25e-5,
                weight_decay: 1e-2,
                ema: 0.999,
                chunk: 50,
                m: 2,
                batch_size: 140,
                steps: Some(10_000),
            },
            // The reference gives no step count for DROID: the trainer's default (or --steps).
            Recipe::Droid => RecipeValues {
                lr: 1.75e-5,
                weight_decay: 1e-2,
                ema: 0.99,
                chunk: 16,
                m: 2,
                batch_size: 96,
                steps: None,
            },
        }
    }
}

/// Flags the user gave explicitly (`None`: not given); they win over the recipe.
#[derive(Clone, Debug, Default)]
pub struct Overrides {
    /// `--lr`: peak learning rate.
    pub lr: Option<f64>,
    /// `--weight-decay`.
    pub weight_decay: Option<f64>,
    /// `--ema`: EMA decay.
    pub ema: Option<f64>,
    /// `--m`: candidates per sample.
    pub m: Option<usize>,
    /// `--batch-size`.
    pub batch_size: Option<usize>,
    /// `--steps`: total steps.
    pub steps: Option<u64>,
}

/// `base` with the recipe's values, then the explicit flags, applied; `horizon` is the
/// checkpoint's action horizon, which must be the recipe's chunk.
pub fn apply(
    base: TrainConfig,
    recipe: Option<Recipe>,
    o: &Overrides,
    horizon: usize,
) -> Result<TrainConfig> {
    let mut tc = base;
    if let Some(r) = recipe {
        let v = r.values();
        if horizon != v.chunk {
            bail!(
                "--recipe {} trains chunks of {} actions, but the checkpoint's action horizon is \
                 {horizon}; use a checkpoint with horizon {} or set the flags without --recipe",
                serde_json::to_value(r)?.as_str().unwrap_or("?"),
                v.chunk,
                v.chunk
            );
        }
        tc.lr = v.lr;
        tc.weight_decay = v.weight_decay;
        tc.ema = Some(v.ema);
        tc.m = v.m;
        tc.batch_size = v.batch_size;
        if let Some(s) = v.steps {
            tc.steps = s;
        }
    }
    if let Some(x) = o.lr {
        tc.lr = x;
    }
    if let Some(x) = o.weight_decay {
        tc.weight_decay = x;
    }
    if let Some(x) = o.ema {
        tc.ema = Some(x);
    }
    if let Some(x) = o.m {
        tc.m = x;
    }
    if let Some(x) = o.batch_size {
        tc.batch_size = x;
    }
    if let Some(x) = o.steps {
        tc.steps = x;
    }
    Ok(tc)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn recipes_set_the_authors_values_and_flags_win() {
        let tc = apply(
            TrainConfig::default(),
            Some(Recipe::Libero),
            &Overrides::default(),
            50,
        )
        .unwrap();
        assert_eq!(
            (
                tc.lr,
                tc.weight_decay,
                tc.ema,
                tc.m,
                tc.batch_size,
                tc.steps
            ),
            (1.25e-5, 1e-2, Some(0.999), 2, 140, 10_000)
        );
        let tc = apply(
            TrainConfig::default(),
            Some(Recipe::Droid),
            &Overrides::default(),
            16,
        )
        .unwrap();
        assert_eq!(
            (tc.lr, tc.weight_decay, tc.ema, tc.m, tc.batch_size),
            (1.75e-5, 1e-2, Some(0.99), 2, 96)
        );
        assert_eq!(tc.steps, TrainConfig::default().steps);
        // An explicit flag beats the recipe.
        let o = Overrides {
            lr: Some(3e-5),
            ema: Some(0.9),
            batch_size: Some(8),
            ..Default::default()
        };
        let tc = apply(TrainConfig::default(), Some(Recipe::Droid), &o, 16).unwrap();
        assert_eq!(
            (tc.lr, tc.ema, tc.batch_size, tc.m),
            (3e-5, Some(0.9), 8, 2)
        );
        // Without a recipe the trainer's defaults stay (no EMA).
        let tc = apply(TrainConfig::default(), None, &Overrides::default(), 7).unwrap();
        assert_eq!((tc.lr, tc.ema), (1e-4, None));
        // The chunk must be the checkpoint's horizon.
        let e = apply(TrainConfig::default(), Some(Recipe::Libero), &o, 16).unwrap_err();
        assert!(e.to_string().contains("libero") && e.to_string().contains("horizon is 16"));
    }
}
