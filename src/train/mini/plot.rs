//! A PNG of sampled trajectories per head (one panel each), drawn with the `image` crate.

use std::path::Path;

use anyhow::Result;
use image::{Rgb, RgbImage};

use super::task;

const PANEL: u32 = 220;

/// One panel: sampled chunks and closed-loop paths, each a list of waypoints.
pub type Panel = (Vec<Vec<[f32; 2]>>, Vec<Vec<[f32; 2]>>);
const GAP: u32 = 6;

fn to_px(p: [f32; 2]) -> (f32, f32) {
    (p[0] * PANEL as f32, (1.0 - p[1]) * PANEL as f32)
}

fn blend(im: &mut RgbImage, x: i64, y: i64, ox: u32, col: [u8; 3], a: f32) {
    if x < 0 || y < 0 || x >= PANEL as i64 || y >= PANEL as i64 {
        return;
    }
    let p = im.get_pixel_mut(ox + x as u32, y as u32);
    for (c, &k) in p.0.iter_mut().zip(&col) {
        *c = (*c as f32 * (1.0 - a) + k as f32 * a) as u8;
    }
}

fn line(im: &mut RgbImage, ox: u32, a: [f32; 2], b: [f32; 2], col: [u8; 3], alpha: f32) {
    let (x0, y0) = to_px(a);
    let (x1, y1) = to_px(b);
    let n = ((x1 - x0).abs().max((y1 - y0).abs()).ceil() as usize).max(1);
    for i in 0..=n {
        let t = i as f32 / n as f32;
        blend(
            im,
            (x0 + t * (x1 - x0)) as i64,
            (y0 + t * (y1 - y0)) as i64,
            ox,
            col,
            alpha,
        );
    }
}

fn disc(im: &mut RgbImage, ox: u32, c: [f32; 2], r: f32, col: [u8; 3]) {
    let (cx, cy) = to_px(c);
    let rp = r * PANEL as f32;
    for y in 0..PANEL {
        for x in 0..PANEL {
            let d = ((x as f32 + 0.5 - cx).powi(2) + (y as f32 + 0.5 - cy).powi(2)).sqrt();
            if d < rp {
                blend(im, x as i64, y as i64, ox, col, 1.0);
            }
        }
    }
}

/// One panel per head: its sampled chunks from `start` (blue) and its closed-loop paths (grey),
/// over the obstacle (red) and goal (green).
pub fn trajectories(path: &Path, panels: &[Panel], start: [f32; 2]) -> Result<()> {
    let n = panels.len() as u32;
    let mut im = RgbImage::from_pixel(
        n * PANEL + (n.saturating_sub(1)) * GAP,
        PANEL,
        Rgb([255, 255, 255]),
    );
    for (k, (chunks, paths)) in panels.iter().enumerate() {
        let ox = k as u32 * (PANEL + GAP);
        for y in 0..PANEL {
            for x in 0..PANEL {
                im.put_pixel(ox + x, y, Rgb([245, 245, 245]));
            }
        }
        disc(&mut im, ox, task::OBSTACLE, task::OBSTACLE_R, [220, 90, 90]);
        disc(&mut im, ox, task::GOAL, task::GOAL_R, [90, 190, 110]);
        for p in paths {
            for w in p.windows(2) {
                line(&mut im, ox, w[0], w[1], [90, 90, 90], 0.35);
            }
        }
        for c in chunks {
            let mut prev = start;
            for &q in c {
                line(&mut im, ox, prev, q, [30, 60, 220], 0.15);
                prev = q;
            }
        }
        disc(&mut im, ox, start, 0.015, [0, 0, 0]);
    }
    im.save(path)?;
    Ok(())
}
