//! The miniature task: a point robot in the unit square must reach a goal behind a round
//! obstacle, passing it on the left or on the right with equal probability. The straight line
//! between the two demonstrated modes (what an L2 regressor converges to) runs into it.

use rand::Rng;
use rand_distr::{Distribution, Normal};

use crate::preprocess::image::RgbImage;

/// Centre of the round obstacle, `[x, y]` in the unit square.
pub const OBSTACLE: [f32; 2] = [0.5, 0.5];
/// Radius of the obstacle: closer to its centre is a collision.
pub const OBSTACLE_R: f32 = 0.12;
/// Centre of the goal, `[x, y]`.
pub const GOAL: [f32; 2] = [0.5, 0.9];
/// Radius of the goal: closer to its centre counts as arrived.
pub const GOAL_R: f32 = 0.06;
/// Steps of a demonstration.
pub const EPISODE_STEPS: usize = 32;
/// Nominal sideways amplitude of a demonstration and its spread across demonstrations.
pub const AMPLITUDE: f32 = 0.28;
/// Standard deviation of a demonstration's amplitude around [`AMPLITUDE`].
pub const AMPLITUDE_STD: f32 = 0.02;
/// Largest displacement the robot makes in one step.
pub const MAX_SPEED: f32 = 0.08;
/// Side in pixels of the square camera image.
pub const IMAGE_SIZE: u32 = 32;
/// The task text of every episode.
pub const TASK: &str = "go around the obstacle to the green goal";
/// The dataset key of the one camera.
pub const CAMERA_KEY: &str = "observation.images.base_0_rgb";

/// A start position drawn as the demonstrations draw it.
pub fn random_start(rng: &mut impl Rng) -> [f32; 2] {
    [rng.random_range(0.4..0.6), rng.random_range(0.05..0.15)]
}

/// The demonstrated path: from `start` to the goal, bulging sideways by `side * amplitude *
/// sin(pi u)` at progress `u`.
pub fn path_point(start: [f32; 2], side: f32, amplitude: f32, u: f32) -> [f32; 2] {
    let x = start[0] + u * (GOAL[0] - start[0]);
    let y = start[1] + u * (GOAL[1] - start[1]);
    [x + side * amplitude * (std::f32::consts::PI * u).sin(), y]
}

/// One demonstration: states `p(k/T)` and actions `p((k+1)/T)` (absolute target positions).
pub struct Demo {
    /// The robot's position `[x, y]` at each of the [`EPISODE_STEPS`] steps.
    pub states: Vec<[f32; 2]>,
    /// The position commanded at each step: the next state.
    pub actions: Vec<[f32; 2]>,
    /// The side the obstacle is passed on: -1 left, +1 right.
    pub side: f32,
}

/// Draw one demonstration: a random start, a fair coin for the side, an amplitude around
/// [`AMPLITUDE`].
pub fn demonstration(rng: &mut impl Rng) -> Demo {
    let start = random_start(rng);
    let side = if rng.random_bool(0.5) { 1.0 } else { -1.0 };
    let amp = Normal::new(AMPLITUDE, AMPLITUDE_STD)
        .expect("valid normal")
        .sample(rng);
    let t = EPISODE_STEPS as f32;
    let states = (0..EPISODE_STEPS)
        .map(|k| path_point(start, side, amp, k as f32 / t))
        .collect();
    let actions = (0..EPISODE_STEPS)
        .map(|k| path_point(start, side, amp, (k + 1) as f32 / t))
        .collect();
    Demo {
        states,
        actions,
        side,
    }
}

/// The two reference chunks (left = -1, right = +1) of `h` waypoints from a start position.
pub fn reference_chunks(start: [f32; 2], h: usize) -> [Vec<[f32; 2]>; 2] {
    let t = EPISODE_STEPS as f32;
    let chunk = |side: f32| {
        (1..=h)
            .map(|k| path_point(start, side, AMPLITUDE, (k.min(EPISODE_STEPS)) as f32 / t))
            .collect()
    };
    [chunk(-1.0), chunk(1.0)]
}

/// The sideways excursion of a chunk from `start`, signed (right positive): the least-squares
/// amplitude `a` of `x_k - line_k = a * sin(pi u_k)`, where `line` is the straight path to the
/// goal. A demonstration has `|a|` = its amplitude (about `AMPLITUDE`); the L2 mean has 0.
pub fn excursion(start: [f32; 2], chunk: &[[f32; 2]]) -> f32 {
    let t = EPISODE_STEPS as f32;
    let (mut num, mut den) = (0.0f32, 0.0f32);
    for (k, p) in chunk.iter().enumerate() {
        let u = ((k + 1).min(EPISODE_STEPS)) as f32 / t;
        let line = path_point(start, 0.0, 0.0, u);
        let s = (std::f32::consts::PI * u).sin();
        num += (p[0] - line[0]) * s;
        den += s * s;
    }
    if den > 0.0 {
        num / den
    } else {
        0.0
    }
}

fn dist(a: [f32; 2], b: [f32; 2]) -> f32 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2)).sqrt()
}

/// Largest per-waypoint distance between two chunks.
pub fn max_deviation(a: &[[f32; 2]], b: &[[f32; 2]]) -> f32 {
    a.iter()
        .zip(b)
        .map(|(p, q)| dist(*p, *q))
        .fold(0.0, f32::max)
}

/// Render the scene as the robot's camera sees it (y up, so row 0 is y = 1).
pub fn render(pos: [f32; 2]) -> RgbImage {
    let s = IMAGE_SIZE;
    let mut im = RgbImage::new(s, s);
    for (px, py, p) in im.enumerate_pixels_mut() {
        let x = (px as f32 + 0.5) / s as f32;
        let y = 1.0 - (py as f32 + 0.5) / s as f32;
        let q = [x, y];
        // Soft edges over about one pixel, so sub-pixel positions change the picture.
        let cover = |c: [f32; 2], r: f32| ((r - dist(q, c)) * s as f32 + 0.5).clamp(0.0, 1.0);
        let mut rgb = [235.0f32, 235.0, 235.0];
        let mut paint = |a: f32, col: [f32; 3]| {
            for i in 0..3 {
                rgb[i] = rgb[i] * (1.0 - a) + col[i] * a;
            }
        };
        paint(cover(OBSTACLE, OBSTACLE_R), [200.0, 40.0, 40.0]);
        paint(cover(GOAL, GOAL_R), [40.0, 180.0, 60.0]);
        paint(cover(pos, 0.05), [30.0, 60.0, 220.0]);
        *p = image::Rgb([rgb[0] as u8, rgb[1] as u8, rgb[2] as u8]);
    }
    im
}

/// The simulator: the robot moves toward each commanded position, at most `MAX_SPEED` a step.
pub struct Sim {
    /// The robot's position `[x, y]`, kept inside the unit square.
    pub pos: [f32; 2],
    /// Every position so far, the start first.
    pub path: Vec<[f32; 2]>,
    /// Whether any step so far passed through the obstacle.
    pub collided: bool,
}

impl Sim {
    /// A robot standing at `start`.
    pub fn new(start: [f32; 2]) -> Self {
        Self {
            pos: start,
            path: vec![start],
            collided: false,
        }
    }

    /// Move toward `target` by at most [`MAX_SPEED`], noting a collision on the way.
    pub fn step(&mut self, target: [f32; 2]) {
        let d = [target[0] - self.pos[0], target[1] - self.pos[1]];
        let n = (d[0] * d[0] + d[1] * d[1]).sqrt();
        let k = if n > MAX_SPEED { MAX_SPEED / n } else { 1.0 };
        let next = [
            (self.pos[0] + d[0] * k).clamp(0.0, 1.0),
            (self.pos[1] + d[1] * k).clamp(0.0, 1.0),
        ];
        // The segment, sampled finely, must stay outside the obstacle.
        for i in 1..=8 {
            let a = i as f32 / 8.0;
            let p = [
                self.pos[0] + a * (next[0] - self.pos[0]),
                self.pos[1] + a * (next[1] - self.pos[1]),
            ];
            if dist(p, OBSTACLE) < OBSTACLE_R {
                self.collided = true;
            }
        }
        self.pos = next;
        self.path.push(next);
    }

    /// Whether the robot is now inside the goal.
    pub fn at_goal(&self) -> bool {
        dist(self.pos, GOAL) < GOAL_R
    }

    /// Whether the robot is at the goal without ever having hit the obstacle.
    pub fn success(&self) -> bool {
        !self.collided && self.at_goal()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    #[test]
    fn demonstrations_succeed_and_their_mean_collides() {
        let mut rng = rand::rngs::StdRng::seed_from_u64(3);
        let mut sides = 0.0;
        for _ in 0..50 {
            let d = demonstration(&mut rng);
            let mut sim = Sim::new(d.states[0]);
            for a in &d.actions {
                sim.step(*a);
            }
            assert!(sim.success(), "a demonstration must solve the task");
            sides += d.side;
            // The average of the two modes from the same start goes through the obstacle.
            let [l, r] = reference_chunks(d.states[0], EPISODE_STEPS);
            let mut mean = Sim::new(d.states[0]);
            for (a, b) in l.iter().zip(&r) {
                mean.step([(a[0] + b[0]) / 2.0, (a[1] + b[1]) / 2.0]);
            }
            assert!(mean.collided);
        }
        assert!(sides.abs() < 20.0, "both sides are demonstrated");
    }

    #[test]
    fn excursion_reads_back_the_amplitude() {
        let start = [0.47, 0.12];
        let [l, r] = reference_chunks(start, 16);
        assert!((excursion(start, &l) + AMPLITUDE).abs() < 1e-5);
        assert!((excursion(start, &r) - AMPLITUDE).abs() < 1e-5);
        let mean: Vec<[f32; 2]> = l
            .iter()
            .zip(&r)
            .map(|(a, b)| [(a[0] + b[0]) / 2.0, (a[1] + b[1]) / 2.0])
            .collect();
        assert!(excursion(start, &mean).abs() < 1e-5);
    }

    #[test]
    fn rendering_shows_the_robot_where_it_is() {
        let a = render([0.2, 0.1]);
        let b = render([0.8, 0.1]);
        // Bottom-left pixel region is blue only when the robot is there.
        let px = |im: &RgbImage| im.get_pixel(6, 28).0;
        assert!(px(&a)[2] > 150 && px(&a)[0] < 100);
        assert!(px(&b)[0] > 200);
    }
}
