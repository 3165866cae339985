//! The training objectives: cIMLE's nearest-candidate assignment and squared error, and pi0.5's
//! flow-matching loss.

use candle_core::{Result, Tensor};

use serde::{Deserialize, Serialize};

use crate::model::pi05::{joint_forward, ActionExpert, JointInputs, Pi05Backbone};

/// How a candidate's distance to the ground-truth chunk is measured, and so which objective the
/// winner is trained on (the assignment's argmin is the same for all three on the same dims; the
/// loss is not).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum Distance {
    /// Mean squared error over the chunk and the robot's own action dims (the IMLE-VLA authors'
    /// LeRobot fork: padded dims neither chosen on nor trained).
    #[default]
    MseTrueDims,
    /// Mean squared error over all the model's action dims (the authors' JAX fork: padded dims
    /// are trained toward 0).
    MseAllDims,
    /// Unsquared Euclidean norm of the flattened chunk over the robot's dims (IMLE Policy). Its
    /// m = 2 optimum sits on the modes instead of filling between them (see cimle.md).
    Euclidean,
}

impl Distance {
    /// The action dims this distance reads: the first `true_dims` or all `model_dims`.
    pub fn dims(self, true_dims: usize, model_dims: usize) -> usize {
        match self {
            Distance::MseAllDims => model_dims,
            Distance::MseTrueDims | Distance::Euclidean => true_dims,
        }
    }

    /// The distance from a sum of squares over `n` elements.
    pub fn from_sq_sum(self, sq: f32, n: usize) -> f32 {
        match self {
            Distance::Euclidean => sq.sqrt(),
            Distance::MseTrueDims | Distance::MseAllDims => sq / n as f32,
        }
    }

    /// The training loss from the per-element squared error `[B, H, D]` of the kept winners:
    /// the mean of the per-example distance, differentiable.
    pub fn loss(self, sq_err: &Tensor, true_dims: usize) -> Result<Tensor> {
        let d = sq_err.dim(2)?;
        let used = sq_err.narrow(2, 0, self.dims(true_dims, d))?;
        match self {
            Distance::MseTrueDims | Distance::MseAllDims => used.mean_all(),
            Distance::Euclidean => used.sum((1, 2))?.sqrt()?.mean_all(),
        }
    }
}

/// Sum of squared differences over the chunk and the first `dims` action dims from each of the
/// `m` candidates of sample `i` (`cands` `[B*m, H, D]`, rows `i*m..(i+1)*m`) to `target`
/// `[B, H, D]`: `[B][m]`.
pub fn candidate_sq_sums(
    cands: &Tensor,
    target: &Tensor,
    m: usize,
    dims: usize,
) -> Result<Vec<Vec<f32>>> {
    let (b, h, d) = target.dims3()?;
    let c = cands.reshape((b, m, h, d))?.narrow(3, 0, dims)?;
    let t = target.reshape((b, 1, h, d))?.narrow(3, 0, dims)?;
    let sq = c.broadcast_sub(&t)?.sqr()?.sum((2, 3))?;
    sq.to_dtype(candle_core::DType::F32)?.to_vec2::<f32>()
}

/// The winner of each sample from its candidates' sums of squares: the nearest, ties to the
/// first. With `epsilon` (a Euclidean radius over the same elements, RS-IMLE's rejection),
/// candidates closer than it are skipped, and a sample whose candidates are all inside it is
/// dropped (`None`), as IMLE Policy drops it: falling back to the nearest would train exactly
/// the candidates the rejection is there to keep away from.
pub fn assign_nearest(sq: &[Vec<f32>], epsilon: Option<f32>) -> Vec<Option<usize>> {
    let eps2 = epsilon.map(|e| e * e);
    sq.iter()
        .map(|row| {
            row.iter()
                .enumerate()
                .filter(|(_, &x)| eps2.is_none_or(|e2| x >= e2))
                .min_by(|a, b| a.1.total_cmp(b.1))
                .map(|(j, _)| j)
        })
        .collect()
}

/// Mean squared error over all elements.
pub fn mse(pred: &Tensor, target: &Tensor) -> Result<Tensor> {
    (pred - target)?.sqr()?.mean_all()
}

/// pi0.5's flow-matching point: `x_t = t * noise + (1 - t) * actions` and the target velocity
/// `u = noise - actions`, with `t` one value per row.
pub fn flow_point(noise: &Tensor, actions: &Tensor, t: &[f32]) -> Result<(Tensor, Tensor)> {
    let tt = Tensor::from_slice(t, (t.len(), 1, 1), noise.device())?;
    let x_t = (noise.broadcast_mul(&tt)? + actions.broadcast_mul(&(1.0 - &tt)?)?)?;
    Ok((x_t, (noise - actions)?))
}

/// The per-element flow-matching loss `(u - v)^2` `[B, H, D]` through the reference-style joint
/// pass (backbone and expert together, so gradients reach both when both are variables). This is
/// what `--objective flow --train-backbone` minimises (its mean) and what the pi05-tiny
/// fixture's `forward_loss` holds.
pub fn flow_loss_joint(
    backbone: &Pi05Backbone,
    expert: &ActionExpert,
    inp: &JointInputs,
    noise: &Tensor,
    actions: &Tensor,
    t: &[f32],
) -> Result<Tensor> {
    let (x_t, u) = flow_point(noise, actions, t)?;
    let (_, v) = joint_forward(backbone, expert, inp, &x_t, &expert.condition(t)?)?;
    (u - v)?.sqr()
}

/// `t ~ Beta(1.5, 1) * 0.999 + 0.001`, pi0.5's training distribution of the flow time.
pub fn sample_flow_times(rng: &mut impl rand::Rng, n: usize) -> Vec<f32> {
    use rand_distr::{Beta, Distribution};
    let beta = Beta::new(1.5f64, 1.0).expect("valid Beta parameters");
    (0..n)
        .map(|_| (beta.sample(rng) * 0.999 + 0.001) as f32)
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    #[test]
    fn assignment_picks_nearest_candidate() {
        let dev = Device::Cpu;
        // Two samples, three candidates each, chunk [2, 1].
        let target = Tensor::new(&[[[1f32], [1.0]], [[-2.0], [0.0]]], &dev).unwrap();
        let cands = Tensor::new(
            &[
                [[0f32], [0.0]], // sq 2
                [[1.1], [0.9]],  // sq 0.02 <- nearest for sample 0
                [[5.0], [5.0]],  // far
                [[-2.0], [3.0]], // sq 9
                [[0.0], [0.0]],  // sq 4
                [[-2.5], [0.5]], // sq 0.5 <- nearest for sample 1
            ],
            &dev,
        )
        .unwrap();
        let sq = candidate_sq_sums(&cands, &target, 3, 1).unwrap();
        assert!((sq[0][1] - 0.02).abs() < 1e-5 && (sq[1][2] - 0.5).abs() < 1e-5);
        assert_eq!(assign_nearest(&sq, None), vec![Some(1), Some(2)]);
        // epsilon 0.5 rejects sample 0's 0.14-away candidate, and sample 1's (0.707) stays.
        assert_eq!(assign_nearest(&sq, Some(0.5)), vec![Some(0), Some(2)]);
        // When every candidate is inside epsilon the sample is dropped, not given the nearest.
        assert_eq!(assign_nearest(&[vec![0.01, 0.001]], Some(1.0)), vec![None]);
        // The three distances on the same sums: mean over the 2 elements, or the norm.
        assert_eq!(Distance::MseTrueDims.from_sq_sum(0.5, 2), 0.25);
        assert_eq!(Distance::Euclidean.from_sq_sum(0.25, 2), 0.5);
    }

    #[test]
    fn distances_read_the_dims_they_name() {
        let dev = Device::Cpu;
        // One sample, chunk [1 step, 3 dims]: the robot has 2 dims, the third is padding.
        let target = Tensor::new(&[[[0f32, 0.0, 0.0]]], &dev).unwrap();
        let cands = Tensor::new(&[[[3f32, 0.0, 10.0]], [[1.0, 1.0, 0.0]]], &dev).unwrap();
        // On the robot's dims candidate 1 is nearer (2 < 9); with the padding it is not.
        assert_eq!(
            candidate_sq_sums(&cands, &target, 2, 2).unwrap(),
            vec![vec![9.0, 2.0]]
        );
        assert_eq!(
            candidate_sq_sums(&cands, &target, 2, 3).unwrap(),
            vec![vec![109.0, 2.0]]
        );
        let sq_err = Tensor::new(&[[[9f32, 16.0, 100.0]], [[1.0, 0.0, 0.0]]], &dev).unwrap();
        let l = |d: Distance| d.loss(&sq_err, 2).unwrap().to_scalar::<f32>().unwrap();
        assert_eq!(l(Distance::MseTrueDims), (9.0 + 16.0 + 1.0) / 4.0);
        assert_eq!(l(Distance::MseAllDims), (9.0 + 16.0 + 100.0 + 1.0) / 6.0);
        // Per example: sqrt(9 + 16) = 5 and sqrt(1) = 1.
        assert_eq!(l(Distance::Euclidean), 3.0);
    }

    #[test]
    fn flow_times_lie_in_range_and_favour_late_times() {
        let mut rng = rand::rngs::StdRng::seed_from_u64(1);
        use rand::SeedableRng;
        let t = sample_flow_times(&mut rng, 4000);
        assert!(t.iter().all(|&x| (0.001..=1.0).contains(&x)));
        // Beta(1.5, 1) has mean 0.6.
        let mean = t.iter().sum::<f32>() / t.len() as f32;
        assert!((mean - (0.6 * 0.999 + 0.001)).abs() < 0.02, "mean {mean}");
    }
}
