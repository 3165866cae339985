//! Initial noise of the action chunk. Drawn per request at validation time, so a seeded request
//! gets the same noise whichever batch it later runs in.

use rand::rngs::StdRng;
use rand::SeedableRng;
use rand_distr::{Distribution, StandardNormal};

use super::types::{EngineError, NoiseSource};

/// `n` standard normal f32 values for `source`.
pub fn draw(source: &NoiseSource, n: usize) -> Result<Vec<f32>, EngineError> {
    match source {
        NoiseSource::Random => Ok(normals(&mut StdRng::from_os_rng(), n)),
        // StdRng's stream for a given seed is fixed within a rand major version.
        NoiseSource::Seed(seed) => Ok(normals(&mut StdRng::seed_from_u64(*seed), n)),
        NoiseSource::Explicit(v) => {
            if v.len() != n {
                return Err(EngineError::invalid(format!(
                    "initial noise has {} values, expected {n} (horizon x model action dim)",
                    v.len()
                )));
            }
            if let Some(i) = v.iter().position(|x| !x.is_finite()) {
                return Err(EngineError::invalid(format!(
                    "initial noise value {i} is not finite ({})",
                    v[i]
                )));
            }
            Ok(v.clone())
        }
    }
}

fn normals(rng: &mut StdRng, n: usize) -> Vec<f32> {
    (0..n).map(|_| StandardNormal.sample(rng)).collect()
}
