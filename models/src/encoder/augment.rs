//! MoCo v2's augmentations on u8 RGB frames, in f32: random resized crop, horizontal flip, colour jitter
//! (brightness, contrast, saturation, hue in a random order) with probability, grayscale, Gaussian blur; then
//! ImageNet normalisation into a CHW view.

use super::infer::{MEAN, STD};
use crate::rng::Rng;

#[derive(Clone, Debug)]
pub(crate) struct AugParams {
    pub res: usize,
    pub crop_scale: [f64; 2],
    pub jitter: [f64; 4],
    pub jitter_p: f64,
    pub grayscale_p: f64,
    pub blur_p: f64,
    pub flip_p: f64,
}

/// Writes one augmented view of `src` (`[h, w, 3]` u8) into `out` (`[3, res, res]`, normalised).
pub(crate) fn augment(
    src: &[u8],
    h: usize,
    w: usize,
    p: &AugParams,
    rng: &mut Rng,
    out: &mut [f32],
    tmp: &mut Vec<f32>,
) {
    let res = p.res;
    let (x0, y0, cw, ch) = random_crop(rng, h, w, (p.crop_scale[0], p.crop_scale[1]));
    let flip = rng.uniform() < p.flip_p;
    let npx = res * res;
    tmp.clear();
    tmp.resize(npx * 3, 0.0);
    for oy in 0..res {
        let sy = (y0 + (oy as f64 + 0.5) * ch / res as f64 - 0.5).clamp(0.0, (h - 1) as f64);
        let yi = sy.floor() as usize;
        let y1 = (yi + 1).min(h - 1);
        let fy = (sy - yi as f64) as f32;
        for ox in 0..res {
            let oxm = if flip { res - 1 - ox } else { ox };
            let sx = (x0 + (oxm as f64 + 0.5) * cw / res as f64 - 0.5).clamp(0.0, (w - 1) as f64);
            let xi = sx.floor() as usize;
            let x1 = (xi + 1).min(w - 1);
            let fx = (sx - xi as f64) as f32;
            for c in 0..3 {
                let g = |y: usize, x: usize| src[(y * w + x) * 3 + c] as f32;
                let v = g(yi, xi) * (1.0 - fx) * (1.0 - fy)
                    + g(yi, x1) * fx * (1.0 - fy)
                    + g(y1, xi) * (1.0 - fx) * fy
                    + g(y1, x1) * fx * fy;
                tmp[(oy * res + ox) * 3 + c] = v * (1.0 / 255.0);
            }
        }
    }
    if rng.uniform() < p.jitter_p {
        let [jb, jc, js, jh] = p.jitter;
        let b = rng.range((1.0 - jb).max(0.0), 1.0 + jb) as f32;
        let c = rng.range((1.0 - jc).max(0.0), 1.0 + jc) as f32;
        let s = rng.range((1.0 - js).max(0.0), 1.0 + js) as f32;
        let hue = rng.range(-jh, jh) as f32;
        let mut order = [0usize, 1, 2, 3];
        for i in (1..4).rev() {
            let j = (rng.next_u64() % (i as u64 + 1)) as usize;
            order.swap(i, j);
        }
        for op in order {
            match op {
                0 => {
                    for v in tmp.iter_mut() {
                        *v = (*v * b).clamp(0.0, 1.0);
                    }
                }
                1 => {
                    let m = tmp.chunks_exact(3).map(gray).sum::<f32>() / npx as f32;
                    for v in tmp.iter_mut() {
                        *v = ((*v - m) * c + m).clamp(0.0, 1.0);
                    }
                }
                2 => {
                    for px in tmp.chunks_exact_mut(3) {
                        let g = gray(px);
                        for v in px.iter_mut() {
                            *v = ((*v - g) * s + g).clamp(0.0, 1.0);
                        }
                    }
                }
                _ => {
                    if hue != 0.0 {
                        for px in tmp.chunks_exact_mut(3) {
                            shift_hue(px, hue);
                        }
                    }
                }
            }
        }
    }
    if rng.uniform() < p.grayscale_p {
        for px in tmp.chunks_exact_mut(3) {
            let g = gray(px);
            px.fill(g);
        }
    }
    if rng.uniform() < p.blur_p {
        // MoCo v2: sigma in [0.1, 2.0] at 224 px; scaled to this resolution
        let sigma = rng.range(0.1, 2.0) * res as f64 / 224.0;
        blur(tmp, res, sigma as f32);
    }
    for c in 0..3 {
        let plane = &mut out[c * npx..(c + 1) * npx];
        for (o, px) in plane.iter_mut().zip(tmp.chunks_exact(3)) {
            *o = (px[c] - MEAN[c]) / STD[c];
        }
    }
}

fn gray(px: &[f32]) -> f32 {
    0.299 * px[0] + 0.587 * px[1] + 0.114 * px[2]
}

fn shift_hue(px: &mut [f32], dh: f32) {
    let (r, g, b) = (px[0], px[1], px[2]);
    let mx = r.max(g).max(b);
    let mn = r.min(g).min(b);
    let d = mx - mn;
    if d <= 0.0 {
        return;
    }
    let s = d / mx;
    let v = mx;
    let mut h = if mx == r {
        ((g - b) / d).rem_euclid(6.0)
    } else if mx == g {
        (b - r) / d + 2.0
    } else {
        (r - g) / d + 4.0
    } / 6.0;
    h = (h + dh).rem_euclid(1.0);
    let hh = h * 6.0;
    let i = hh.floor();
    let f = hh - i;
    let p = v * (1.0 - s);
    let q = v * (1.0 - s * f);
    let t = v * (1.0 - s * (1.0 - f));
    let (r2, g2, b2) = match i as i32 % 6 {
        0 => (v, t, p),
        1 => (q, v, p),
        2 => (p, v, t),
        3 => (p, q, v),
        4 => (t, p, v),
        _ => (v, p, q),
    };
    px[0] = r2;
    px[1] = g2;
    px[2] = b2;
}

/// Separable Gaussian blur of an HWC `[res, res, 3]` image, edges clamped.
fn blur(img: &mut [f32], res: usize, sigma: f32) {
    let r = ((3.0 * sigma).ceil() as usize).max(1);
    let mut k: Vec<f32> = (0..=2 * r)
        .map(|i| {
            let x = i as f32 - r as f32;
            (-x * x / (2.0 * sigma * sigma)).exp()
        })
        .collect();
    let sum: f32 = k.iter().sum();
    for v in k.iter_mut() {
        *v /= sum;
    }
    let mut tmp = vec![0.0f32; img.len()];
    let idx = |i: isize| i.clamp(0, res as isize - 1) as usize;
    for y in 0..res {
        for x in 0..res {
            let mut acc = [0.0f32; 3];
            for (t, kv) in k.iter().enumerate() {
                let xs = idx(x as isize + t as isize - r as isize);
                for c in 0..3 {
                    acc[c] += kv * img[(y * res + xs) * 3 + c];
                }
            }
            tmp[(y * res + x) * 3..(y * res + x) * 3 + 3].copy_from_slice(&acc);
        }
    }
    for y in 0..res {
        for x in 0..res {
            let mut acc = [0.0f32; 3];
            for (t, kv) in k.iter().enumerate() {
                let ys = idx(y as isize + t as isize - r as isize);
                for c in 0..3 {
                    acc[c] += kv * tmp[(ys * res + x) * 3 + c];
                }
            }
            img[(y * res + x) * 3..(y * res + x) * 3 + 3].copy_from_slice(&acc);
        }
    }
}

/// torchvision's RandomResizedCrop rectangle: area fraction in `scale`, log-uniform aspect in [3/4, 4/3],
/// ten tries, then the whole image.
pub(crate) fn random_crop(
    rng: &mut Rng,
    h: usize,
    w: usize,
    scale: (f64, f64),
) -> (f64, f64, f64, f64) {
    let area = (h * w) as f64;
    for _ in 0..10 {
        let a = area * rng.range(scale.0, scale.1);
        let r = rng.range((3.0f64 / 4.0).ln(), (4.0f64 / 3.0).ln()).exp();
        let cw = (a * r).sqrt();
        let ch = (a / r).sqrt();
        if cw <= w as f64 && ch <= h as f64 && cw >= 1.0 && ch >= 1.0 {
            let x0 = rng.range(0.0, w as f64 - cw + 1e-9);
            let y0 = rng.range(0.0, h as f64 - ch + 1e-9);
            return (x0, y0, cw, ch);
        }
    }
    (0.0, 0.0, w as f64, h as f64)
}

#[cfg(test)]
mod geometry_tests {
    use super::*;

    /// An encoder trains on crops resized to the side of the frames it is then applied to (the campaign
    /// compiler's rule): a view of the whole frame without colour changes is then exactly what `embed` feeds the
    /// encoder, the frame normalised pixel for pixel, so the objects' scale is the same in training and in use.
    #[test]
    fn a_whole_frame_view_at_the_frames_side_is_the_frame_the_encoder_embeds() {
        let (h, w) = (32, 32);
        let frame: Vec<u8> = (0..h * w * 3).map(|i| (i * 37 % 251) as u8).collect();
        let p = AugParams {
            res: w,
            crop_scale: [1.0, 1.0],
            jitter: [0.0; 4],
            jitter_p: 0.0,
            grayscale_p: 0.0,
            blur_p: 0.0,
            flip_p: 0.0,
        };
        let mut out = vec![0.0f32; 3 * h * w];
        augment(
            &frame,
            h,
            w,
            &p,
            &mut Rng::new(1),
            &mut out,
            &mut Vec::new(),
        );
        for y in 0..h {
            for x in 0..w {
                for c in 0..3 {
                    let want = (frame[(y * w + x) * 3 + c] as f32 / 255.0 - MEAN[c]) / STD[c];
                    let got = out[c * h * w + y * w + x];
                    assert!(
                        (got - want).abs() < 1e-5,
                        "({y}, {x}, {c}): {got} vs {want}"
                    );
                }
            }
        }
    }
}
