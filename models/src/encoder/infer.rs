//! Frozen inference: batch norm folded into the conv weights, NHWC activations, im2col (none for 1x1 stride-1)
//! + `gemm`, bias, residual and ReLU fused around the product, one image per rayon task with per-thread scratch
//! buffers that only grow.

use super::arch::{BN_EPS, ConvDesc, Topology, Unit};
use std::cell::RefCell;

/// ImageNet normalisation of 0-1 RGB.
pub const MEAN: [f32; 3] = [0.485, 0.456, 0.406];
pub const STD: [f32; 3] = [0.229, 0.224, 0.225];

/// A conv with its batch norm folded in: `w` is `[k, k, cin] x cout` row-major (the im2col order), `b` the bias.
#[derive(Clone, Debug)]
pub(crate) struct FConv {
    pub k: usize,
    pub stride: usize,
    pub pad: usize,
    pub cin: usize,
    pub cout: usize,
    pub w: Vec<f32>,
    pub b: Vec<f32>,
}

#[derive(Clone, Debug)]
pub(crate) enum FUnit {
    Plain(FConv),
    Residual {
        c1: FConv,
        c2: FConv,
        down: Option<FConv>,
    },
}

#[derive(Clone, Debug)]
pub(crate) struct FNet {
    pub stem: FConv,
    pub maxpool: bool,
    pub units: Vec<FUnit>,
    pub dim: usize,
}

fn fold(c: &ConvDesc, params: &[Vec<f32>]) -> FConv {
    let w = &params[c.first];
    let (gamma, beta, mean, var) = (
        &params[c.first + 1],
        &params[c.first + 2],
        &params[c.first + 3],
        &params[c.first + 4],
    );
    let kk = c.k * c.k;
    let rows = kk * c.cin;
    let mut fw = vec![0.0f32; rows * c.cout];
    let mut fb = vec![0.0f32; c.cout];
    for co in 0..c.cout {
        let scale = gamma[co] as f64 / (var[co] as f64 + BN_EPS as f64).sqrt();
        fb[co] = (beta[co] as f64 - mean[co] as f64 * scale) as f32;
        for ci in 0..c.cin {
            for t in 0..kk {
                // torch [co, ci, ky, kx] -> ours [(ky, kx, ci), co]
                let src = w[(co * c.cin + ci) * kk + t] as f64;
                fw[(t * c.cin + ci) * c.cout + co] = (src * scale) as f32;
            }
        }
    }
    FConv {
        k: c.k,
        stride: c.stride,
        pad: c.pad,
        cin: c.cin,
        cout: c.cout,
        w: fw,
        b: fb,
    }
}

impl FNet {
    pub fn build(topo: &Topology, params: &[Vec<f32>], dim: usize) -> FNet {
        let units = topo
            .units
            .iter()
            .map(|u| match u {
                Unit::Plain(c) => FUnit::Plain(fold(c, params)),
                Unit::Residual { c1, c2, down } => FUnit::Residual {
                    c1: fold(c1, params),
                    c2: fold(c2, params),
                    down: down.as_ref().map(|d| fold(d, params)),
                },
            })
            .collect();
        FNet {
            stem: fold(&topo.stem, params),
            maxpool: topo.maxpool,
            units,
            dim,
        }
    }

    /// Embeds one u8 RGB image `[h, w, 3]` into `out` (`dim` floats).
    pub fn run_image(
        &self,
        img: &[u8],
        h: usize,
        w: usize,
        out: &mut [f32],
        par: gemm::Parallelism,
        s: &mut Scratch,
    ) {
        let mut x = std::mem::take(&mut s.bufs[0]);
        let mut y = std::mem::take(&mut s.bufs[1]);
        let mut t = std::mem::take(&mut s.bufs[2]);
        let mut u = std::mem::take(&mut s.bufs[3]);
        x.clear();
        x.reserve(img.len());
        for px in img.chunks_exact(3) {
            for c in 0..3 {
                x.push((px[c] as f32 * (1.0 / 255.0) - MEAN[c]) / STD[c]);
            }
        }
        let (mut ch, mut cw) = (h, w);
        (ch, cw) = conv(&self.stem, &x, ch, cw, &mut y, None, true, &mut s.col, par);
        std::mem::swap(&mut x, &mut y);
        if self.maxpool {
            (ch, cw) = maxpool3s2(&x, ch, cw, self.stem.cout, &mut y);
            std::mem::swap(&mut x, &mut y);
        }
        let mut c = self.stem.cout;
        for unit in &self.units {
            match unit {
                FUnit::Plain(cv) => {
                    (ch, cw) = conv(cv, &x, ch, cw, &mut y, None, true, &mut s.col, par);
                    std::mem::swap(&mut x, &mut y);
                    c = cv.cout;
                }
                FUnit::Residual { c1, c2, down } => {
                    let (oh, ow) = conv(c1, &x, ch, cw, &mut y, None, true, &mut s.col, par);
                    let sc: &[f32] = match down {
                        Some(d) => {
                            conv(d, &x, ch, cw, &mut t, None, false, &mut s.col, par);
                            &t
                        }
                        None => &x,
                    };
                    conv(c2, &y, oh, ow, &mut u, Some(sc), true, &mut s.col, par);
                    std::mem::swap(&mut x, &mut u);
                    (ch, cw) = (oh, ow);
                    c = c2.cout;
                }
            }
        }
        debug_assert_eq!(c, self.dim);
        out.fill(0.0);
        for px in x[..ch * cw * c].chunks_exact(c) {
            for (o, v) in out.iter_mut().zip(px) {
                *o += v;
            }
        }
        let inv = 1.0 / (ch * cw) as f32;
        for o in out.iter_mut() {
            *o *= inv;
        }
        s.bufs = [x, y, t, u];
    }
}

/// Per-thread buffers of the forward pass; they grow to the largest activation seen and stay.
#[derive(Default)]
pub(crate) struct Scratch {
    bufs: [Vec<f32>; 4],
    col: Vec<f32>,
}

thread_local! {
    pub(crate) static SCRATCH: RefCell<Scratch> = RefCell::new(Scratch::default());
}

fn resize(v: &mut Vec<f32>, n: usize) {
    if v.len() < n {
        v.resize(n, 0.0);
    }
}

/// `out = act(conv(x) + b + residual)`, NHWC; returns the output's (h, w).
#[allow(clippy::too_many_arguments)]
fn conv(
    c: &FConv,
    x: &[f32],
    h: usize,
    w: usize,
    out: &mut Vec<f32>,
    residual: Option<&[f32]>,
    relu: bool,
    col: &mut Vec<f32>,
    par: gemm::Parallelism,
) -> (usize, usize) {
    let oh = (h + 2 * c.pad - c.k) / c.stride + 1;
    let ow = (w + 2 * c.pad - c.k) / c.stride + 1;
    let m = oh * ow;
    let kdim = c.k * c.k * c.cin;
    let lhs: &[f32] = if c.k == 1 && c.stride == 1 && c.pad == 0 {
        &x[..h * w * c.cin]
    } else {
        resize(col, m * kdim);
        im2col(c, x, h, w, oh, ow, &mut col[..m * kdim]);
        &col[..m * kdim]
    };
    resize(out, m * c.cout);
    let dst = &mut out[..m * c.cout];
    match residual {
        Some(r) => {
            for (row, rr) in dst.chunks_exact_mut(c.cout).zip(r.chunks_exact(c.cout)) {
                for ((d, b), rv) in row.iter_mut().zip(&c.b).zip(rr) {
                    *d = b + rv;
                }
            }
        }
        None => {
            for row in dst.chunks_exact_mut(c.cout) {
                row.copy_from_slice(&c.b);
            }
        }
    }
    // SAFETY: dst is m x cout row-major, lhs m x kdim row-major, w kdim x cout row-major; all lengths checked
    // by the slicing above.
    unsafe {
        gemm::gemm(
            m,
            c.cout,
            kdim,
            dst.as_mut_ptr(),
            1,
            c.cout as isize,
            true,
            lhs.as_ptr(),
            1,
            kdim as isize,
            c.w.as_ptr(),
            1,
            c.cout as isize,
            1.0,
            1.0,
            false,
            false,
            false,
            par,
        );
    }
    if relu {
        for v in dst.iter_mut() {
            *v = v.max(0.0);
        }
    }
    (oh, ow)
}

#[allow(clippy::too_many_arguments)]
fn im2col(c: &FConv, x: &[f32], h: usize, w: usize, oh: usize, ow: usize, col: &mut [f32]) {
    let cin = c.cin;
    let kdim = c.k * c.k * cin;
    for oy in 0..oh {
        for ox in 0..ow {
            let row = &mut col[(oy * ow + ox) * kdim..(oy * ow + ox + 1) * kdim];
            for ky in 0..c.k {
                let iy = (oy * c.stride + ky) as isize - c.pad as isize;
                let seg = &mut row[ky * c.k * cin..(ky + 1) * c.k * cin];
                if iy < 0 || iy >= h as isize {
                    seg.fill(0.0);
                    continue;
                }
                let iy = iy as usize;
                for kx in 0..c.k {
                    let ix = (ox * c.stride + kx) as isize - c.pad as isize;
                    let dst = &mut seg[kx * cin..(kx + 1) * cin];
                    if ix < 0 || ix >= w as isize {
                        dst.fill(0.0);
                    } else {
                        let src = (iy * w + ix as usize) * cin;
                        dst.copy_from_slice(&x[src..src + cin]);
                    }
                }
            }
        }
    }
}

/// 3x3 stride-2 max pool with padding 1 (padding never wins), NHWC.
fn maxpool3s2(x: &[f32], h: usize, w: usize, c: usize, out: &mut Vec<f32>) -> (usize, usize) {
    let oh = (h + 2 - 3) / 2 + 1;
    let ow = (w + 2 - 3) / 2 + 1;
    resize(out, oh * ow * c);
    for oy in 0..oh {
        for ox in 0..ow {
            let o = &mut out[(oy * ow + ox) * c..(oy * ow + ox + 1) * c];
            o.fill(f32::NEG_INFINITY);
            for ky in 0..3 {
                let iy = (oy * 2 + ky) as isize - 1;
                if iy < 0 || iy >= h as isize {
                    continue;
                }
                for kx in 0..3 {
                    let ix = (ox * 2 + kx) as isize - 1;
                    if ix < 0 || ix >= w as isize {
                        continue;
                    }
                    let src = (iy as usize * w + ix as usize) * c;
                    for (ov, v) in o.iter_mut().zip(&x[src..src + c]) {
                        *ov = ov.max(*v);
                    }
                }
            }
        }
    }
    (oh, ow)
}
