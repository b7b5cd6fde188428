//! The frozen depthwise convolution (each channel alone, batch norm folded, NHWC), forward only: candle's grouped
//! conv runs one convolution per channel; this runs blocks of 16 channels x 4 output pixels in AVX-512 registers
//! (the CPU's features detected at run time), or otherwise a per-pixel loop over the channels compiled for AVX2
//! where the CPU has it.

use super::arch::Act;
use super::folded::{FConv, Shape};

/// `out = act(depthwise(x) + b)` over the group; returns the output's shape. `out` grows to fit.
pub(crate) fn depthwise_conv(
    c: &FConv,
    x: &[f32],
    sh: Shape,
    out: &mut Vec<f32>,
    act: Act,
) -> Shape {
    let (oh, ow) = (c.out_side(sh.h), c.out_side(sh.w));
    let n = sh.g * oh * ow * c.cout;
    if out.len() < n {
        out.resize(n, 0.0);
    }
    assert!(
        x.len() >= sh.g * sh.h * sh.w * c.cin
            && c.w.len() == c.k * c.k * c.cout
            && c.b.len() == c.cout
    );
    let hi = match act {
        Act::Relu => f32::INFINITY,
        Act::Relu6 => 6.0,
    };
    #[cfg(target_arch = "x86_64")]
    {
        if std::arch::is_x86_feature_detected!("avx512f") {
            // SAFETY: the CPU has AVX-512F (checked just above); the buffers' sizes are asserted above.
            unsafe { avx512::run(c, x, sh, (oh, ow), out, hi) };
            return Shape {
                g: sh.g,
                h: oh,
                w: ow,
            };
        }
        if std::arch::is_x86_feature_detected!("avx2") {
            // SAFETY: the CPU has AVX2 (checked just above).
            unsafe { per_pixel_avx2(c, x, sh, (oh, ow), out, hi) };
            return Shape {
                g: sh.g,
                h: oh,
                w: ow,
            };
        }
    }
    per_pixel(c, x, sh, (oh, ow), out, hi);
    Shape {
        g: sh.g,
        h: oh,
        w: ow,
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn per_pixel_avx2(
    c: &FConv,
    x: &[f32],
    sh: Shape,
    o: (usize, usize),
    out: &mut [f32],
    hi: f32,
) {
    per_pixel(c, x, sh, o, out, hi)
}

/// Per output pixel, the taps' rows of channels multiplied into the pixel's row (vectorised across channels).
#[inline(always)]
fn per_pixel(c: &FConv, x: &[f32], sh: Shape, (oh, ow): (usize, usize), out: &mut [f32], hi: f32) {
    let ch = c.cout;
    let (h, w) = (sh.h as isize, sh.w as isize);
    for img in 0..sh.g {
        let xi = &x[img * sh.h * sh.w * ch..(img + 1) * sh.h * sh.w * ch];
        let oi = &mut out[img * oh * ow * ch..(img + 1) * oh * ow * ch];
        for oy in 0..oh {
            let iy0 = (oy * c.stride) as isize - c.pad as isize;
            for ox in 0..ow {
                let ix0 = (ox * c.stride) as isize - c.pad as isize;
                let o = &mut oi[(oy * ow + ox) * ch..(oy * ow + ox + 1) * ch];
                o.copy_from_slice(&c.b);
                for ky in 0..c.k {
                    let iy = iy0 + ky as isize;
                    if iy < 0 || iy >= h {
                        continue;
                    }
                    for kx in 0..c.k {
                        let ix = ix0 + kx as isize;
                        if ix < 0 || ix >= w {
                            continue;
                        }
                        let src = (iy as usize * sh.w + ix as usize) * ch;
                        let wt = &c.w[(ky * c.k + kx) * ch..(ky * c.k + kx + 1) * ch];
                        for ((ov, xv), wv) in o.iter_mut().zip(&xi[src..src + ch]).zip(wt) {
                            *ov += xv * wv;
                        }
                    }
                }
                for v in o.iter_mut() {
                    *v = v.max(0.0).min(hi);
                }
            }
        }
    }
}

#[cfg(target_arch = "x86_64")]
mod avx512 {
    use super::{FConv, Shape};
    use std::arch::x86_64::*;

    /// Output pixels per block along a row.
    const P: usize = 4;

    /// Blocks of 16 channels (a masked register for the last, partial one) x `P` output pixels, accumulated in
    /// registers over every tap.
    ///
    /// # Safety
    /// The CPU has AVX-512F; `x` holds the group's input, `out` its output, `c.w` and `c.b` the conv's
    /// `k * k * c` weights and `c` biases.
    #[target_feature(enable = "avx512f")]
    pub(super) unsafe fn run(
        c: &FConv,
        x: &[f32],
        sh: Shape,
        (oh, ow): (usize, usize),
        out: &mut [f32],
        hi: f32,
    ) {
        // SAFETY: the caller's contract; every offset below stays inside the buffers it names (the input's
        // columns and rows are checked against the map, the channels masked past the last)
        unsafe { run_in(c, x, sh, (oh, ow), out, hi) }
    }

    #[target_feature(enable = "avx512f")]
    #[allow(unsafe_op_in_unsafe_fn)]
    unsafe fn run_in(
        c: &FConv,
        x: &[f32],
        sh: Shape,
        (oh, ow): (usize, usize),
        out: &mut [f32],
        hi: f32,
    ) {
        let ch = c.cout;
        let (k, s) = (c.k, c.stride);
        let (h, w) = (sh.h as isize, sh.w as isize);
        let (vlo, vhi) = (_mm512_setzero_ps(), _mm512_set1_ps(hi));
        let (xp, wp, op) = (x.as_ptr(), c.w.as_ptr(), out.as_mut_ptr());
        for img in 0..sh.g {
            let xi = xp.add(img * sh.h * sh.w * ch);
            let oi = op.add(img * oh * ow * ch);
            for c0 in (0..ch).step_by(16) {
                let m: __mmask16 = if ch - c0 >= 16 {
                    0xffff
                } else {
                    (1u16 << (ch - c0)) - 1
                };
                let bias = _mm512_maskz_loadu_ps(m, c.b.as_ptr().add(c0));
                for oy in 0..oh {
                    let iy0 = (oy * s) as isize - c.pad as isize;
                    let mut ox = 0;
                    while ox < ow {
                        let p = P.min(ow - ox);
                        let ix0 = (ox * s) as isize - c.pad as isize;
                        let inside = p == P && ix0 >= 0 && ix0 + ((P - 1) * s + k) as isize <= w;
                        let mut acc = [bias; P];
                        for ky in 0..k {
                            let iy = iy0 + ky as isize;
                            if iy < 0 || iy >= h {
                                continue;
                            }
                            let row = xi.add(iy as usize * sh.w * ch + c0);
                            for kx in 0..k {
                                let wv = _mm512_maskz_loadu_ps(m, wp.add((ky * k + kx) * ch + c0));
                                if inside {
                                    let base = row.offset((ix0 + kx as isize) * ch as isize);
                                    for (q, a) in acc.iter_mut().enumerate() {
                                        let xv = _mm512_maskz_loadu_ps(m, base.add(q * s * ch));
                                        *a = _mm512_fmadd_ps(xv, wv, *a);
                                    }
                                } else {
                                    for (q, a) in acc.iter_mut().enumerate().take(p) {
                                        let ix = ix0 + (q * s + kx) as isize;
                                        if ix >= 0 && ix < w {
                                            let xv =
                                                _mm512_maskz_loadu_ps(m, row.add(ix as usize * ch));
                                            *a = _mm512_fmadd_ps(xv, wv, *a);
                                        }
                                    }
                                }
                            }
                        }
                        for (q, a) in acc.iter().enumerate().take(p) {
                            let v = _mm512_min_ps(_mm512_max_ps(*a, vlo), vhi);
                            _mm512_mask_storeu_ps(oi.add((oy * ow + ox + q) * ch + c0), m, v);
                        }
                        ox += p;
                    }
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::encoder::arch::ConvKind;

    /// The depthwise kernel (the path this CPU takes, and the portable one) against candle's grouped conv (`groups = c`, one conv per channel), 3x3 and 5x5,
    /// strides 1 and 2, TensorFlow's asymmetric "same" padding (candle's padding is symmetric: the input is
    /// padded first), square and non-square maps, with the bias and ReLU6 after it.
    #[test]
    fn depthwise_matches_candles_grouped_conv() {
        use candle_core::{Device, Tensor};
        let mut st = 0x9e37_79b9u64;
        let mut rnd = || {
            st = st
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((st >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
        };
        let ch = 24;
        for (k, stride, (pad, pad_end), (h, w)) in [
            (3, 1, (1, 1), (9, 9)),
            (3, 2, (0, 1), (8, 12)),
            (5, 2, (1, 2), (16, 10)),
            (5, 1, (2, 2), (7, 11)),
        ] {
            let g = 2;
            let wt: Vec<f32> = (0..ch * k * k).map(|_| rnd() * 0.5).collect();
            let b: Vec<f32> = (0..ch).map(|_| rnd()).collect();
            let x: Vec<f32> = (0..g * h * w * ch).map(|_| rnd() * 3.0).collect();
            // ours: weights [(ky, kx), c]
            let mut fw = vec![0.0; k * k * ch];
            for c in 0..ch {
                for t in 0..k * k {
                    fw[t * ch + c] = wt[c * k * k + t];
                }
            }
            let conv = FConv {
                kind: ConvKind::Depthwise,
                k,
                stride,
                pad,
                pad_end,
                cin: ch,
                cout: ch,
                w: fw,
                b: b.clone(),
                wino: false,
                wino2: std::sync::OnceLock::new(),
                wino4: std::sync::OnceLock::new(),
            };
            let mut out = Vec::new();
            let sh = depthwise_conv(&conv, &x, Shape { g, h, w }, &mut out, Act::Relu6);
            // candle: NCHW, padded input, groups = ch
            let dev = Device::Cpu;
            let xt = Tensor::from_slice(&x, (g, h, w, ch), &dev)
                .unwrap()
                .permute((0, 3, 1, 2))
                .unwrap()
                .pad_with_zeros(2, pad, pad_end)
                .unwrap()
                .pad_with_zeros(3, pad, pad_end)
                .unwrap()
                .contiguous()
                .unwrap();
            let kt = Tensor::from_slice(&wt, (ch, 1, k, k), &dev).unwrap();
            let bt = Tensor::from_slice(&b, (1, ch, 1, 1), &dev).unwrap();
            let want = xt
                .conv2d(&kt, 0, stride, 1, ch)
                .unwrap()
                .broadcast_add(&bt)
                .unwrap()
                .clamp(0f32, 6f32)
                .unwrap()
                .permute((0, 2, 3, 1))
                .unwrap()
                .contiguous()
                .unwrap();
            let (_, oh, ow, _) = want.dims4().unwrap();
            assert_eq!((sh.h, sh.w), (oh, ow), "k {k} stride {stride} {h}x{w}");
            let want: Vec<f32> = want.flatten_all().unwrap().to_vec1().unwrap();
            let err = want
                .iter()
                .zip(&out[..want.len()])
                .map(|(a, b)| (a - b).abs())
                .fold(0.0f32, f32::max);
            assert!(
                err <= 1e-4,
                "k {k} stride {stride} {h}x{w}: max error {err}"
            );
            // the portable path (what a CPU without AVX-512 runs) agrees too
            let mut plain = vec![0.0; want.len()];
            per_pixel(&conv, &x, Shape { g, h, w }, (oh, ow), &mut plain, 6.0);
            let err = want
                .iter()
                .zip(&plain)
                .map(|(a, b)| (a - b).abs())
                .fold(0.0f32, f32::max);
            assert!(
                err <= 1e-4,
                "per-pixel path, k {k} stride {stride} {h}x{w}: max error {err}"
            );
        }
    }
}
