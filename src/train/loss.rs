//! The training objectives: cIMLE's nearest-candidate assignment and squared error, and pi0.5's
//! flow-matching loss.

use candle_core::{Result, Tensor};

use crate::model::pi05::{joint_forward, ActionExpert, JointInputs, Pi05Backbone};
use crate::model::CimleOutput;

/// Squared L2 distance over the flattened chunk from each of the `m` candidates of sample `i`
/// (`cands` `[B*m, H, D]`, rows `i*m..(i+1)*m`) to `target` `[B, H, D]`: `[B][m]`.
pub fn candidate_distances(cands: &Tensor, target: &Tensor, m: usize) -> Result<Vec<Vec<f32>>> {
    let (b, h, d) = target.dims3()?;
    let c = cands.reshape((b, m, h * d))?;
    let t = target.reshape((b, 1, h * d))?;
    let dist = c.broadcast_sub(&t)?.sqr()?.sum(2)?;
    dist.to_dtype(candle_core::DType::F32)?.to_vec2::<f32>()
}

/// The winner of each sample: the nearest candidate, skipping candidates whose Euclidean
/// distance is below `epsilon` (RS-IMLE's rejection) unless all are; ties go to the first.
pub fn assign_nearest(dist: &[Vec<f32>], epsilon: Option<f32>) -> Vec<usize> {
    dist.iter()
        .map(|row| {
            let eps2 = epsilon.map(|e| e * e);
            let pick = |allow: &dyn Fn(f32) -> bool| {
                row.iter()
                    .enumerate()
                    .filter(|(_, &x)| allow(x))
                    .min_by(|a, b| a.1.total_cmp(b.1))
                    .map(|(j, _)| j)
            };
            match eps2 {
                Some(e2) => pick(&|x| x >= e2).or_else(|| pick(&|_| true)),
                None => pick(&|_| true),
            }
            .unwrap_or(0)
        })
        .collect()
}

/// Mean squared error over all elements.
pub fn mse(pred: &Tensor, target: &Tensor) -> Result<Tensor> {
    (pred - target)?.sqr()?.mean_all()
}

/// The cIMLE generator's output from the expert's velocity at t = 1.
pub fn generator_output(z: &Tensor, v: Tensor, output: CimleOutput) -> Result<Tensor> {
    output.apply(z, v)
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
                [[0f32], [0.0]], // dist 2
                [[1.1], [0.9]],  // dist 0.02 <- nearest for sample 0
                [[5.0], [5.0]],  // far
                [[-2.0], [3.0]], // dist 9
                [[0.0], [0.0]],  // dist 4
                [[-2.5], [0.5]], // dist 0.5 <- nearest for sample 1
            ],
            &dev,
        )
        .unwrap();
        let d = candidate_distances(&cands, &target, 3).unwrap();
        assert!((d[0][1] - 0.02).abs() < 1e-5 && (d[1][2] - 0.5).abs() < 1e-5);
        assert_eq!(assign_nearest(&d, None), vec![1, 2]);
        // epsilon 0.5 rejects sample 0's 0.14-away candidate, and sample 1's (0.707) stays.
        assert_eq!(assign_nearest(&d, Some(0.5)), vec![0, 2]);
        // When every candidate is too close the nearest is still used.
        assert_eq!(assign_nearest(&[vec![0.01, 0.001]], Some(1.0)), vec![1]);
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
