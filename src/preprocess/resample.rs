//! Antialiased bilinear (triangle-filter) resampling of RGB8 images, separable, with the weights
//! computed once per output row and column.
//!
//! It produces exactly what `image::imageops::resize(.., FilterType::Triangle)` produces (the
//! test compares every byte): the same weights (triangle kernel, support widened by the scale
//! factor when downscaling, centres at `(i + 0.5) * scale`, window clipped and renormalised), the
//! vertical pass first into f32, each output value summed in the same order, then clamped and
//! rounded once. The generic version walks pixels through trait objects one channel tuple at a
//! time; this one runs over contiguous rows, which the compiler vectorises. On small models that
//! resize was the largest single cost of a served request.

use image::RgbImage;

/// For each output index: the first input index and the normalised weights from it on.
struct Taps {
    left: Vec<usize>,
    weights: Vec<Vec<f32>>,
}

fn triangle(x: f32) -> f32 {
    if x.abs() < 1.0 {
        1.0 - x.abs()
    } else {
        0.0
    }
}

fn taps(src: usize, dst: usize) -> Taps {
    let ratio = src as f32 / dst as f32;
    let sratio = if ratio < 1.0 { 1.0 } else { ratio };
    let support = sratio; // the triangle's support (1) widened by the scale
    let mut out = Taps {
        left: Vec::with_capacity(dst),
        weights: Vec::with_capacity(dst),
    };
    for o in 0..dst {
        let centre = (o as f32 + 0.5) * ratio;
        let left = ((centre - support).floor() as i64).clamp(0, src as i64 - 1);
        let right = ((centre + support).ceil() as i64).clamp(left + 1, src as i64);
        // The kernel puts a pixel's centre at 0: compare against the pixel's left edge.
        let centre = centre - 0.5;
        let mut ws: Vec<f32> = (left..right)
            .map(|i| triangle((i as f32 - centre) / sratio))
            .collect();
        let mut sum = 0.0f32;
        for &w in &ws {
            sum += w;
        }
        for w in ws.iter_mut() {
            *w /= sum;
        }
        out.left.push(left as usize);
        out.weights.push(ws);
    }
    out
}

/// `img` resampled to `width x height` (an empty image, or a zero target, gives a black one).
pub fn resize_triangle(img: &RgbImage, width: u32, height: u32) -> RgbImage {
    let (sw, sh) = (img.width() as usize, img.height() as usize);
    let (dw, dh) = (width as usize, height as usize);
    if sw == 0 || sh == 0 || dw == 0 || dh == 0 {
        return RgbImage::new(width, height);
    }
    if (sw, sh) == (dw, dh) {
        return img.clone();
    }
    let out = resize_dispatch(img.as_raw(), (sw, sh), (dw, dh));
    RgbImage::from_raw(width, height, out).expect("buffer sized for the image")
}

/// Values of an output row the vertical pass sums at a time: four AVX2 registers.
const V_BLOCK: usize = 32;

/// The passes compiled for AVX2 where the CPU has it (twice the lanes of the x86-64 baseline's
/// SSE2 for the vertical pass and its u8 -> f32 conversions). Only multiplies and adds, never
/// fused, so both builds give the same bytes.
fn resize_dispatch(src: &[u8], (sw, sh): (usize, usize), (dw, dh): (usize, usize)) -> Vec<u8> {
    #[cfg(target_arch = "x86_64")]
    {
        if is_x86_feature_detected!("avx2") {
            // SAFETY: the CPU supports the feature the function was compiled for.
            return unsafe { resize_avx2(src, (sw, sh), (dw, dh)) };
        }
    }
    resize_passes(src, (sw, sh), (dw, dh))
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn resize_avx2(src: &[u8], sw_sh: (usize, usize), dw_dh: (usize, usize)) -> Vec<u8> {
    resize_passes(src, sw_sh, dw_dh)
}

#[inline(always)]
fn resize_passes(src: &[u8], (sw, sh): (usize, usize), (dw, dh): (usize, usize)) -> Vec<u8> {
    let row = sw * 3;
    // Vertical pass: `[dh, sw, 3]` in f32.
    let vt = taps(sh, dh);
    let mut tmp = vec![0f32; dh * row];
    for (oy, acc) in tmp.chunks_exact_mut(row).enumerate() {
        let first = vt.left[oy];
        let window = &src[first * row..][..vt.weights[oy].len() * row];
        // A block of the output row stays in registers over all taps (each value still summed
        // tap by tap in order); the row as a whole would go through memory once per tap.
        for (b, block) in acc.chunks_mut(V_BLOCK).enumerate() {
            let x0 = b * V_BLOCK;
            for (line, &w) in window.chunks_exact(row).zip(&vt.weights[oy]) {
                for (a, &p) in block.iter_mut().zip(&line[x0..]) {
                    *a += p as f32 * w;
                }
            }
        }
    }
    // Horizontal pass, rounded to u8.
    let ht = taps(sw, dw);
    let mut out = vec![0u8; dh * dw * 3];
    for (line, dst) in tmp.chunks_exact(row).zip(out.chunks_exact_mut(dw * 3)) {
        for (ox, px) in dst.chunks_exact_mut(3).enumerate() {
            let first = ht.left[ox];
            let mut t = [0f32; 3];
            for (i, &w) in ht.weights[ox].iter().enumerate() {
                let s = &line[(first + i) * 3..][..3];
                for c in 0..3 {
                    t[c] += s[c] * w;
                }
            }
            for c in 0..3 {
                px[c] = t[c].clamp(0.0, 255.0).round() as u8;
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use image::imageops::FilterType;

    fn noisy(width: u32, height: u32, seed: u32) -> RgbImage {
        let mut s = seed.wrapping_mul(2_654_435_761).max(1);
        RgbImage::from_fn(width, height, |_, _| {
            let mut px = [0u8; 3];
            for c in &mut px {
                s ^= s << 13;
                s ^= s >> 17;
                s ^= s << 5;
                *c = (s >> 24) as u8;
            }
            image::Rgb(px)
        })
    }

    #[test]
    fn equals_the_image_crates_triangle_resize_byte_for_byte() {
        let cases = [
            ((224, 224), (28, 28)),
            ((224, 224), (224, 224)),
            ((640, 480), (224, 168)),
            ((480, 640), (168, 224)),
            ((320, 180), (224, 126)),
            ((100, 100), (224, 224)), // upscaling
            ((57, 31), (13, 40)),     // down one way, up the other
            ((1, 4096), (1, 224)),
            ((3, 3), (1, 1)),
        ];
        for (k, &((sw, sh), (dw, dh))) in cases.iter().enumerate() {
            let img = noisy(sw, sh, k as u32 + 1);
            let ours = resize_triangle(&img, dw, dh);
            let theirs = image::imageops::resize(&img, dw, dh, FilterType::Triangle);
            assert_eq!(ours.dimensions(), theirs.dimensions(), "case {k}");
            let differ = ours
                .as_raw()
                .iter()
                .zip(theirs.as_raw())
                .filter(|(a, b)| a != b)
                .count();
            assert_eq!(
                differ, 0,
                "case {k}: {sw}x{sh} -> {dw}x{dh}: {differ} bytes differ"
            );
        }
    }

    #[test]
    fn empty_inputs_and_targets_give_black_images() {
        assert_eq!(
            resize_triangle(&RgbImage::new(0, 5), 4, 4),
            RgbImage::new(4, 4)
        );
        assert_eq!(resize_triangle(&noisy(5, 5, 3), 0, 4).dimensions(), (0, 4));
    }
}
