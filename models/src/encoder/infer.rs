//! Frozen inference: batch norm folded into the conv weights, NHWC activations over a group of images, 3x3
//! stride-1 convs by Winograd (F(4x4, 3x3) where a group has enough tiles, else F(2x2, 3x3)), the others by chunked im2col + `gemm`, bias, residual and ReLU fused
//! around the products; one group per rayon task with per-thread scratch buffers that only grow.

use super::arch::{Act, ConvDesc, ConvKind, Pool, Topology, Unit};
use super::depthwise::depthwise_conv;
pub(crate) use super::folded::{FConv, Shape};
use std::cell::RefCell;

/// ImageNet normalisation of 0-1 RGB.
pub const MEAN: [f32; 3] = [0.485, 0.456, 0.406];
pub const STD: [f32; 3] = [0.229, 0.224, 0.225];

#[derive(Clone, Debug)]
pub(crate) enum FUnit {
    Plain(FConv),
    /// no ReLU after it
    Linear(FConv),
    Residual {
        c1: FConv,
        c2: FConv,
        down: Option<FConv>,
    },
    MbConv {
        expand: Option<FConv>,
        depthwise: FConv,
        project: FConv,
        skip: bool,
    },
}

#[derive(Clone, Debug)]
pub(crate) struct FNet {
    pub stem: FConv,
    /// for a patchify stem (kernel = stride, no padding: the small encoder's) the stem with the ImageNet
    /// normalisation folded in, applied to the u8 pixels directly
    pub patch_stem: Option<FConv>,
    pub maxpool: bool,
    /// the units up to the one read out
    pub units: Vec<FUnit>,
    pub act: Act,
    pub pool: Pool,
    pub dim: usize,
}

/// Which Winograd variants the 3x3 stride-1 convs may use: `CACTI_ENCODER_WINOGRAD=0` none (im2col), `2` only
/// F(2x2, 3x3), otherwise (default) F(4x4, 3x3) where a group has enough tiles and F(2x2, 3x3) elsewhere.
/// Fewest F(4x4, 3x3) tiles in a group for it to beat F(2x2, 3x3) (whose products have 4x the rows);
/// `CACTI_ENCODER_F4_MIN_TILES` overrides it for measurements.
fn f4_min_tiles() -> usize {
    static V: std::sync::OnceLock<usize> = std::sync::OnceLock::new();
    *V.get_or_init(|| {
        std::env::var("CACTI_ENCODER_F4_MIN_TILES")
            .ok()
            .and_then(|v| v.parse().ok())
            .unwrap_or(256)
    })
}

fn winograd_mode() -> u8 {
    static V: std::sync::OnceLock<u8> = std::sync::OnceLock::new();
    *V.get_or_init(
        || match std::env::var("CACTI_ENCODER_WINOGRAD").as_deref() {
            Ok("0") => 0,
            Ok("2") => 2,
            _ => 4,
        },
    )
}

fn fold(c: &ConvDesc, params: &[Vec<f32>], eps: f32) -> FConv {
    let w = &params[c.first];
    let (gamma, beta, mean, var) = (
        &params[c.first + 1],
        &params[c.first + 2],
        &params[c.first + 3],
        &params[c.first + 4],
    );
    let kk = c.k * c.k;
    let per_out = match c.kind {
        ConvKind::Dense => c.cin,
        ConvKind::Depthwise => 1,
    };
    let mut fw = vec![0.0f32; kk * per_out * c.cout];
    let mut fb = vec![0.0f32; c.cout];
    for co in 0..c.cout {
        let scale = gamma[co] as f64 / (var[co] as f64 + eps as f64).sqrt();
        fb[co] = (beta[co] as f64 - mean[co] as f64 * scale) as f32;
        for ci in 0..per_out {
            for t in 0..kk {
                // torch [co, ci, ky, kx] -> ours [(ky, kx, ci), co] (depthwise: [(ky, kx), c])
                let src = w[(co * per_out + ci) * kk + t] as f64;
                fw[(t * per_out + ci) * c.cout + co] = (src * scale) as f32;
            }
        }
    }
    let wino = c.kind == ConvKind::Dense
        && c.k == 3
        && c.stride == 1
        && c.pad == 1
        && c.pad_end == 1
        && c.cin % LANES == 0
        && c.cout % LANES == 0;
    FConv {
        kind: c.kind,
        k: c.k,
        stride: c.stride,
        pad: c.pad,
        pad_end: c.pad_end,
        cin: c.cin,
        cout: c.cout,
        w: fw,
        b: fb,
        wino,
        wino2: std::sync::OnceLock::new(),
        wino4: std::sync::OnceLock::new(),
    }
}

impl FNet {
    /// The network up to unit `layer` (1: the stem alone), read out with `pool` into `dim` values.
    pub fn build(
        topo: &Topology,
        params: &[Vec<f32>],
        layer: usize,
        pool: Pool,
        dim: usize,
    ) -> FNet {
        let eps = topo.bn_eps;
        let f = |c: &ConvDesc| fold(c, params, eps);
        let units = topo
            .units
            .iter()
            .take(layer.saturating_sub(1))
            .map(|u| match u {
                Unit::Plain(c) => FUnit::Plain(f(c)),
                Unit::Linear(c) => FUnit::Linear(f(c)),
                Unit::Residual { c1, c2, down } => FUnit::Residual {
                    c1: f(c1),
                    c2: f(c2),
                    down: down.as_ref().map(f),
                },
                Unit::MbConv {
                    expand,
                    depthwise,
                    project,
                    skip,
                } => FUnit::MbConv {
                    expand: expand.as_ref().map(f),
                    depthwise: f(depthwise),
                    project: f(project),
                    skip: *skip,
                },
            })
            .collect();
        let st = &topo.stem;
        FNet {
            stem: f(st),
            patch_stem: (st.k == st.stride && st.pad == 0 && st.pad_end == 0 && st.cin == 3)
                .then(|| fold_normalisation(f(st))),
            maxpool: topo.maxpool,
            units,
            act: topo.act,
            pool,
            dim,
        }
    }

    /// Embeds a group of `g` u8 RGB images `[g, h, w, 3]` into `out` (`[g, dim]`), layer by layer over the
    /// whole group (so that the products of the late, small layers still have many rows).
    pub fn run_group(
        &self,
        imgs: &[u8],
        g: usize,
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
        let shape = Shape { g, h, w };
        let mut sh = if let Some(st) = &self.patch_stem {
            patchify_u8(st, imgs, shape, &mut x, s, par)
        } else {
            resize(&mut x, imgs.len());
            for (o, px) in x.chunks_exact_mut(3).zip(imgs.chunks_exact(3)) {
                for c in 0..3 {
                    o[c] = px[c] as f32 * (1.0 / (255.0 * STD[c])) - MEAN[c] / STD[c];
                }
            }
            let sh = conv(&self.stem, &x, shape, &mut y, None, Some(self.act), s, par);
            std::mem::swap(&mut x, &mut y);
            sh
        };
        if self.maxpool {
            sh = maxpool3s2(&x, sh, self.stem.cout, &mut y);
            std::mem::swap(&mut x, &mut y);
        }
        let mut c = self.stem.cout;
        for unit in &self.units {
            match unit {
                FUnit::Plain(cv) | FUnit::Linear(cv) => {
                    let act = matches!(unit, FUnit::Plain(_)).then_some(self.act);
                    sh = conv(cv, &x, sh, &mut y, None, act, s, par);
                    std::mem::swap(&mut x, &mut y);
                    c = cv.cout;
                }
                FUnit::Residual { c1, c2, down } => {
                    let relu = Some(Act::Relu);
                    let osh = conv(c1, &x, sh, &mut y, None, relu, s, par);
                    let sc: &[f32] = match down {
                        Some(d) => {
                            conv(d, &x, sh, &mut t, None, None, s, par);
                            &t
                        }
                        None => &x,
                    };
                    conv(c2, &y, osh, &mut u, Some(sc), relu, s, par);
                    std::mem::swap(&mut x, &mut u);
                    sh = osh;
                    c = c2.cout;
                }
                FUnit::MbConv {
                    expand,
                    depthwise,
                    project,
                    skip,
                } => {
                    let act = Some(self.act);
                    let mid: &[f32] = match expand {
                        Some(e) => {
                            conv(e, &x, sh, &mut y, None, act, s, par);
                            &y
                        }
                        None => &x,
                    };
                    let osh = depthwise_conv(depthwise, mid, sh, &mut t, self.act);
                    let res = skip.then_some(&x[..]);
                    conv(project, &t, osh, &mut u, res, None, s, par);
                    std::mem::swap(&mut x, &mut u);
                    sh = osh;
                    c = project.cout;
                }
            }
        }
        let hw = sh.h * sh.w;
        debug_assert_eq!(c * self.pool.values_per_channel(), self.dim);
        match self.pool.grid() {
            Some(cells) => {
                for (i, o) in out.chunks_exact_mut(self.dim).enumerate().take(g) {
                    grid_pool(&x[i * hw * c..(i + 1) * hw * c], sh.h, sh.w, c, cells, o);
                }
            }
            None => {
                resize(&mut t, 2 * c);
                for (i, o) in out.chunks_exact_mut(2 * c).enumerate().take(g) {
                    spatial_softmax(&x[i * hw * c..(i + 1) * hw * c], sh.h, sh.w, c, o, &mut t);
                }
            }
        }
        s.bufs = [x, y, t, u];
    }
}

/// One image's NHWC map `[h, w, c]` -> the channel means over each of `cells x cells` cells (torch's adaptive
/// average pooling: cell `i` of `n` spans rows `floor(i h / n)` to `ceil((i + 1) h / n)`), cell-major: `out` is
/// `[cells, cells, c]`.
fn grid_pool(x: &[f32], h: usize, w: usize, c: usize, cells: usize, out: &mut [f32]) {
    let span = |i: usize, n: usize| (i * n / cells, ((i + 1) * n).div_ceil(cells));
    for cy in 0..cells {
        let (y0, y1) = span(cy, h);
        for cx in 0..cells {
            let (x0, x1) = span(cx, w);
            let o = &mut out[(cy * cells + cx) * c..(cy * cells + cx + 1) * c];
            o.fill(0.0);
            for yy in y0..y1 {
                for px in x[(yy * w + x0) * c..(yy * w + x1) * c].chunks_exact(c) {
                    for (ov, v) in o.iter_mut().zip(px) {
                        *ov += v;
                    }
                }
            }
            let inv = 1.0 / ((y1 - y0) * (x1 - x0)) as f32;
            for ov in o.iter_mut() {
                *ov *= inv;
            }
        }
    }
}

/// One image's NHWC map `[h, w, c]` -> per channel the expected pixel centre under the softmax over positions,
/// x in `out[..c]` and y in `out[c..]`, both in [-1, 1]; `acc` (2c floats) holds each channel's max, then its sum.
fn spatial_softmax(x: &[f32], h: usize, w: usize, c: usize, out: &mut [f32], acc: &mut [f32]) {
    let (max, sum) = acc.split_at_mut(c);
    max.fill(f32::NEG_INFINITY);
    for px in x.chunks_exact(c) {
        for (m, &v) in max.iter_mut().zip(px) {
            *m = m.max(v);
        }
    }
    sum.fill(0.0);
    out.fill(0.0);
    let (ox, oy) = out.split_at_mut(c);
    for (p, px) in x.chunks_exact(c).enumerate() {
        let (py, pxx) = (p / w, p % w);
        let cx = (2 * pxx + 1) as f32 / w as f32 - 1.0;
        let cy = (2 * py + 1) as f32 / h as f32 - 1.0;
        for ch in 0..c {
            let e = (px[ch] - max[ch]).exp();
            sum[ch] += e;
            ox[ch] += e * cx;
            oy[ch] += e * cy;
        }
    }
    for ch in 0..c {
        ox[ch] /= sum[ch];
        oy[ch] /= sum[ch];
    }
}

/// Folds `x / (255 std) - mean / std` into a conv without padding, so that it takes 0-255 pixels.
fn fold_normalisation(mut c: FConv) -> FConv {
    for (r, row) in c.w.chunks_exact_mut(c.cout).enumerate() {
        let ci = r % 3;
        for (co, v) in row.iter_mut().enumerate() {
            c.b[co] -= *v * MEAN[ci] / STD[ci];
            *v /= 255.0 * STD[ci];
        }
    }
    c
}

/// The patchify stem (conv with kernel = stride, no padding, then ReLU) straight from u8 pixels.
fn patchify_u8(
    c: &FConv,
    imgs: &[u8],
    sh: Shape,
    out: &mut Vec<f32>,
    s: &mut Scratch,
    par: gemm::Parallelism,
) -> Shape {
    let (k, h, w) = (c.k, sh.h, sh.w);
    let (oh, ow) = (h / k, w / k);
    let rows = sh.g * oh * ow;
    let kdim = k * k * 3;
    let mc = (COL_CHUNK / kdim).max(32).min(rows.max(1));
    resize(out, rows * c.cout);
    resize(&mut s.col, mc * kdim);
    let mut r0 = 0;
    while r0 < rows {
        let r1 = (r0 + mc).min(rows);
        let m = r1 - r0;
        let col = &mut s.col[..m * kdim];
        for (r, row) in (r0..r1).zip(col.chunks_exact_mut(kdim)) {
            let img = r / (oh * ow);
            let (oy, ox) = ((r % (oh * ow)) / ow, r % ow);
            for ky in 0..k {
                let src = ((img * h + oy * k + ky) * w + ox * k) * 3;
                for (d, v) in row[ky * k * 3..(ky + 1) * k * 3]
                    .iter_mut()
                    .zip(&imgs[src..src + k * 3])
                {
                    *d = *v as f32;
                }
            }
        }
        let dst = &mut out[r0 * c.cout..r1 * c.cout];
        matmul(dst, col, &c.w, m, kdim, c.cout, false, par);
        finish(dst, &c.b, None, Some(Act::Relu));
        r0 = r1;
    }
    Shape {
        g: sh.g,
        h: oh,
        w: ow,
    }
}

/// Per-thread buffers of the forward pass; they grow to the largest size seen and stay.
#[derive(Default)]
pub(crate) struct Scratch {
    bufs: [Vec<f32>; 4],
    col: Vec<f32>,
    wv: Vec<f32>,
    wm: Vec<f32>,
}

thread_local! {
    pub(crate) static SCRATCH: RefCell<Scratch> = RefCell::new(Scratch::default());
}

fn resize(v: &mut Vec<f32>, n: usize) {
    if v.len() < n {
        v.resize(n, 0.0);
    }
}

/// Floats of an im2col chunk (1 MiB: within L2 beside the product's packed panels).
const COL_CHUNK: usize = 1 << 18;

/// `out = act(conv(x) + b + residual)`, NHWC over the group; returns the output's shape.
#[allow(clippy::too_many_arguments)]
fn conv(
    c: &FConv,
    x: &[f32],
    sh: Shape,
    out: &mut Vec<f32>,
    residual: Option<&[f32]>,
    act: Option<Act>,
    s: &mut Scratch,
    par: gemm::Parallelism,
) -> Shape {
    debug_assert_eq!(c.kind, ConvKind::Dense);
    // the Winograd kernels apply ReLU or nothing; a ReLU6 conv takes the im2col path
    let relu = act.is_some();
    let mode = if c.wino && act != Some(Act::Relu6) {
        winograd_mode()
    } else {
        0
    };
    if mode == 4 && sh.g * sh.h.div_ceil(4) * sh.w.div_ceil(4) >= f4_min_tiles() {
        let u = c
            .wino4
            .get_or_init(|| winograd_weights(&c.w, c.cin, c.cout, &G4));
        return conv_winograd::<6, 36, 4, 16>(c, u, x, sh, out, residual, relu, s, par, it4, ot4);
    }
    if mode != 0 {
        let u = c
            .wino2
            .get_or_init(|| winograd_weights(&c.w, c.cin, c.cout, &G2));
        return conv_winograd::<4, 16, 2, 4>(c, u, x, sh, out, residual, relu, s, par, it2, ot2);
    }
    let (oh, ow) = (c.out_side(sh.h), c.out_side(sh.w));
    let rows = sh.g * oh * ow;
    let kdim = c.k * c.k * c.cin;
    let direct = c.k == 1 && c.stride == 1 && c.pad == 0 && c.pad_end == 0;
    let mc = if direct {
        rows
    } else {
        (COL_CHUNK / kdim).max(32).min(rows.max(1))
    };
    resize(out, rows * c.cout);
    if !direct {
        resize(&mut s.col, mc * kdim);
    }
    let mut r0 = 0;
    while r0 < rows {
        let r1 = (r0 + mc).min(rows);
        let m = r1 - r0;
        let dst = &mut out[r0 * c.cout..r1 * c.cout];
        let lhs: &[f32] = if direct {
            &x[r0 * kdim..r1 * kdim]
        } else {
            im2col(c, x, sh, oh, ow, r0, r1, &mut s.col[..m * kdim]);
            &s.col[..m * kdim]
        };
        matmul(dst, lhs, &c.w, m, kdim, c.cout, false, par);
        finish(
            dst,
            &c.b,
            residual.map(|r| &r[r0 * c.cout..r1 * c.cout]),
            act,
        );
        r0 = r1;
    }
    Shape {
        g: sh.g,
        h: oh,
        w: ow,
    }
}

/// One pass over a product's rows: `act(v + b (+ residual))`, compiled for AVX-512 where the CPU has it.
fn finish(dst: &mut [f32], b: &[f32], residual: Option<&[f32]>, act: Option<Act>) {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx512f") {
        // SAFETY: the CPU has AVX-512F (checked just above).
        return unsafe { finish_avx512(dst, b, residual, act) };
    }
    finish_rows(dst, b, residual, act)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn finish_avx512(dst: &mut [f32], b: &[f32], residual: Option<&[f32]>, act: Option<Act>) {
    finish_rows(dst, b, residual, act)
}

#[inline(always)]
fn finish_rows(dst: &mut [f32], b: &[f32], residual: Option<&[f32]>, act: Option<Act>) {
    let n = b.len();
    let hi = match act {
        None => f32::INFINITY,
        Some(Act::Relu) => f32::INFINITY,
        Some(Act::Relu6) => 6.0,
    };
    let lo = if act.is_some() {
        0.0
    } else {
        f32::NEG_INFINITY
    };
    match residual {
        Some(r) => {
            for (row, rr) in dst.chunks_exact_mut(n).zip(r.chunks_exact(n)) {
                for ((d, bv), rv) in row.iter_mut().zip(b).zip(rr) {
                    *d = (*d + bv + rv).max(lo).min(hi);
                }
            }
        }
        None => {
            for row in dst.chunks_exact_mut(n) {
                for (d, bv) in row.iter_mut().zip(b) {
                    *d = (*d + bv).max(lo).min(hi);
                }
            }
        }
    }
}

/// `dst (m x n) (+)= lhs (m x k) * rhs (k x n)`, all row-major.
#[allow(clippy::too_many_arguments)]
fn matmul(
    dst: &mut [f32],
    lhs: &[f32],
    rhs: &[f32],
    m: usize,
    k: usize,
    n: usize,
    accumulate: bool,
    par: gemm::Parallelism,
) {
    assert!(dst.len() >= m * n && lhs.len() >= m * k && rhs.len() >= k * n);
    // SAFETY: the three buffers hold the row-major matrices of the sizes checked just above.
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            dst.as_mut_ptr(),
            1,
            n as isize,
            accumulate,
            lhs.as_ptr(),
            1,
            k as isize,
            rhs.as_ptr(),
            1,
            n as isize,
            1.0,
            1.0,
            false,
            false,
            false,
            par,
        );
    }
}

/// Rows `r0..r1` (output pixels across the group) of the im2col matrix.
#[allow(clippy::too_many_arguments)]
fn im2col(
    c: &FConv,
    x: &[f32],
    sh: Shape,
    oh: usize,
    ow: usize,
    r0: usize,
    r1: usize,
    col: &mut [f32],
) {
    let (h, w) = (sh.h, sh.w);
    let cin = c.cin;
    let kdim = c.k * c.k * cin;
    for (r, row) in (r0..r1).zip(col.chunks_exact_mut(kdim)) {
        let img = r / (oh * ow);
        let p = r % (oh * ow);
        let (oy, ox) = (p / ow, p % ow);
        let base = img * h * w * cin;
        for ky in 0..c.k {
            let iy = (oy * c.stride + ky) as isize - c.pad as isize;
            let seg = &mut row[ky * c.k * cin..(ky + 1) * c.k * cin];
            if iy < 0 || iy >= h as isize {
                seg.fill(0.0);
                continue;
            }
            let iy = iy as usize;
            let ix0 = (ox * c.stride) as isize - c.pad as isize;
            if ix0 >= 0 && ix0 as usize + c.k <= w {
                // the whole kernel row is inside: one copy of k * cin contiguous floats
                let src = base + (iy * w + ix0 as usize) * cin;
                seg.copy_from_slice(&x[src..src + c.k * cin]);
                continue;
            }
            for kx in 0..c.k {
                let ix = ix0 + kx as isize;
                let dst = &mut seg[kx * cin..(kx + 1) * cin];
                if ix < 0 || ix >= w as isize {
                    dst.fill(0.0);
                } else {
                    let src = base + (iy * w + ix as usize) * cin;
                    dst.copy_from_slice(&x[src..src + cin]);
                }
            }
        }
    }
}

/// Lanes of the Winograd transforms (channels per block); Winograd convs need `cin` and `cout` multiples of it.
const LANES: usize = 16;
type Blk = [f32; LANES];

const G2: [[f64; 3]; 4] = [
    [1.0, 0.0, 0.0],
    [0.5, 0.5, 0.5],
    [0.5, -0.5, 0.5],
    [0.0, 0.0, 1.0],
];
const G4: [[f64; 3]; 6] = [
    [0.25, 0.0, 0.0],
    [-1.0 / 6.0, -1.0 / 6.0, -1.0 / 6.0],
    [-1.0 / 6.0, 1.0 / 6.0, -1.0 / 6.0],
    [1.0 / 24.0, 1.0 / 12.0, 1.0 / 6.0],
    [1.0 / 24.0, -1.0 / 12.0, 1.0 / 6.0],
    [0.0, 0.0, 1.0],
];

/// Winograd weights `U = G g G^T` per (ci, co) from folded `[(ky, kx, ci), co]` weights, stored as `a * a`
/// matrices `[cin, cout]`.
pub(crate) fn winograd_weights<const A: usize>(
    w: &[f32],
    cin: usize,
    cout: usize,
    gm: &[[f64; 3]; A],
) -> Vec<f32> {
    let mut u = vec![0.0f32; A * A * cin * cout];
    for ci in 0..cin {
        for co in 0..cout {
            let g = |ky: usize, kx: usize| w[((ky * 3 + kx) * cin + ci) * cout + co] as f64;
            for a in 0..A {
                for b in 0..A {
                    let mut acc = 0.0;
                    for ky in 0..3 {
                        for kx in 0..3 {
                            acc += gm[a][ky] * g(ky, kx) * gm[b][kx];
                        }
                    }
                    u[((a * A + b) * cin + ci) * cout + co] = acc as f32;
                }
            }
        }
    }
    u
}

/// Floats of a Winograd chunk's transformed input and product (16 x tiles x (cin + cout)).
const WINO_CHUNK: usize = 1 << 18;

/// 3x3 stride-1 pad-1 conv by Winograd F(M x M, 3x3): A x A input tiles (A = M + 2, stride M) -> `B^T d B`
/// (N = A * A matrices tiles x cin) -> N products with `U` -> `A^T m A` (M x M outputs, O = M * M) + bias
/// (+ residual), ReLU.
#[allow(clippy::too_many_arguments)]
fn conv_winograd<const A: usize, const N: usize, const M: usize, const O: usize>(
    c: &FConv,
    u: &[f32],
    x: &[f32],
    sh: Shape,
    out: &mut Vec<f32>,
    residual: Option<&[f32]>,
    relu: bool,
    s: &mut Scratch,
    par: gemm::Parallelism,
    it: fn(&[Blk; N]) -> [Blk; N],
    ot: fn(&[Blk; N]) -> [Blk; O],
) -> Shape {
    let (h, w, cin, cout) = (sh.h, sh.w, c.cin, c.cout);
    let (th, tw) = (h.div_ceil(M), w.div_ceil(M));
    let tiles = sh.g * th * tw;
    let tc = (WINO_CHUNK / (N * (cin + cout))).max(64).min(tiles.max(1));
    resize(out, sh.g * h * w * cout);
    resize(&mut s.wv, N * tc * cin);
    resize(&mut s.wm, N * tc * cout);
    let zero: Blk = [0.0; LANES];
    let mut t0 = 0;
    while t0 < tiles {
        let t1 = (t0 + tc).min(tiles);
        let m = t1 - t0;
        // input transform
        let wv = &mut s.wv[..N * m * cin];
        for t in t0..t1 {
            let img = t / (th * tw);
            let (ty, tx) = ((t % (th * tw)) / tw, t % tw);
            let base = img * h * w * cin;
            let mut src = [usize::MAX; N];
            for i in 0..A {
                let iy = (M * ty + i) as isize - 1;
                if iy < 0 || iy >= h as isize {
                    continue;
                }
                for j in 0..A {
                    let ix = (M * tx + j) as isize - 1;
                    if ix >= 0 && ix < w as isize {
                        src[i * A + j] = base + (iy as usize * w + ix as usize) * cin;
                    }
                }
            }
            for c0 in (0..cin).step_by(LANES) {
                let mut d = [zero; N];
                for (k, &o) in src.iter().enumerate() {
                    if o != usize::MAX {
                        d[k].copy_from_slice(&x[o + c0..o + c0 + LANES]);
                    }
                }
                let v = it(&d);
                let row = (t - t0) * cin + c0;
                for (xi, vb) in v.iter().enumerate() {
                    let at = xi * m * cin + row;
                    wv[at..at + LANES].copy_from_slice(vb);
                }
            }
        }
        // N products
        let wm = &mut s.wm[..N * m * cout];
        for xi in 0..N {
            matmul(
                &mut wm[xi * m * cout..(xi + 1) * m * cout],
                &wv[xi * m * cin..(xi + 1) * m * cin],
                &u[xi * cin * cout..(xi + 1) * cin * cout],
                m,
                cin,
                cout,
                false,
                par,
            );
        }
        // output transform
        for t in t0..t1 {
            let img = t / (th * tw);
            let (ty, tx) = ((t % (th * tw)) / tw, t % tw);
            for c0 in (0..cout).step_by(LANES) {
                let mut mb = [zero; N];
                let row = (t - t0) * cout + c0;
                for (xi, b) in mb.iter_mut().enumerate() {
                    let at = xi * m * cout + row;
                    b.copy_from_slice(&wm[at..at + LANES]);
                }
                let y = ot(&mb);
                let bias = &c.b[c0..c0 + LANES];
                for (i, yrow) in y.chunks_exact(M).enumerate() {
                    let oy = M * ty + i;
                    if oy >= h {
                        continue;
                    }
                    for (j, yv) in yrow.iter().enumerate() {
                        let ox = M * tx + j;
                        if ox >= w {
                            continue;
                        }
                        let o = ((img * h + oy) * w + ox) * cout + c0;
                        let dst = &mut out[o..o + LANES];
                        match residual {
                            Some(r) => {
                                let rr = &r[o..o + LANES];
                                for l in 0..LANES {
                                    let v = yv[l] + bias[l] + rr[l];
                                    dst[l] = if relu { v.max(0.0) } else { v };
                                }
                            }
                            None => {
                                for l in 0..LANES {
                                    let v = yv[l] + bias[l];
                                    dst[l] = if relu { v.max(0.0) } else { v };
                                }
                            }
                        }
                    }
                }
            }
        }
        t0 = t1;
    }
    sh
}

#[inline(always)]
fn add(a: &Blk, b: &Blk) -> Blk {
    std::array::from_fn(|l| a[l] + b[l])
}

#[inline(always)]
fn sub(a: &Blk, b: &Blk) -> Blk {
    std::array::from_fn(|l| a[l] - b[l])
}

/// `B^T d B` for F(2x2, 3x3), d row-major 4x4.
fn it2(d: &[Blk; 16]) -> [Blk; 16] {
    let mut t = [[0.0; LANES]; 16];
    for j in 0..4 {
        t[j] = sub(&d[j], &d[8 + j]);
        t[4 + j] = add(&d[4 + j], &d[8 + j]);
        t[8 + j] = sub(&d[8 + j], &d[4 + j]);
        t[12 + j] = sub(&d[4 + j], &d[12 + j]);
    }
    let mut v = [[0.0; LANES]; 16];
    for i in 0..4 {
        let r = 4 * i;
        v[r] = sub(&t[r], &t[r + 2]);
        v[r + 1] = add(&t[r + 1], &t[r + 2]);
        v[r + 2] = sub(&t[r + 2], &t[r + 1]);
        v[r + 3] = sub(&t[r + 1], &t[r + 3]);
    }
    v
}

/// `A^T m A` for F(2x2, 3x3): the 2x2 outputs, row-major.
fn ot2(m: &[Blk; 16]) -> [Blk; 4] {
    let mut s = [[0.0; LANES]; 8];
    for j in 0..4 {
        s[j] = add(&add(&m[j], &m[4 + j]), &m[8 + j]);
        s[4 + j] = sub(&sub(&m[4 + j], &m[8 + j]), &m[12 + j]);
    }
    let mut y = [[0.0; LANES]; 4];
    for i in 0..2 {
        let r = 4 * i;
        y[2 * i] = add(&add(&s[r], &s[r + 1]), &s[r + 2]);
        y[2 * i + 1] = sub(&sub(&s[r + 1], &s[r + 2]), &s[r + 3]);
    }
    y
}

/// 3x3 stride-2 max pool with padding 1 (padding never wins), NHWC over the group.
fn maxpool3s2(x: &[f32], sh: Shape, c: usize, out: &mut Vec<f32>) -> Shape {
    let (h, w) = (sh.h, sh.w);
    let oh = (h + 2 - 3) / 2 + 1;
    let ow = (w + 2 - 3) / 2 + 1;
    resize(out, sh.g * oh * ow * c);
    for img in 0..sh.g {
        let xi = &x[img * h * w * c..(img + 1) * h * w * c];
        let oi = &mut out[img * oh * ow * c..(img + 1) * oh * ow * c];
        for oy in 0..oh {
            for ox in 0..ow {
                let o = &mut oi[(oy * ow + ox) * c..(oy * ow + ox + 1) * c];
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
                        for (ov, v) in o.iter_mut().zip(&xi[src..src + c]) {
                            *ov = ov.max(*v);
                        }
                    }
                }
            }
        }
    }
    Shape {
        g: sh.g,
        h: oh,
        w: ow,
    }
}

/// `B^T x` for F(4x4, 3x3) along one line of 6.
#[inline(always)]
fn bt6(x: [&Blk; 6]) -> [Blk; 6] {
    let [d0, d1, d2, d3, d4, d5] = x;
    [
        std::array::from_fn(|l| 4.0 * d0[l] - 5.0 * d2[l] + d4[l]),
        std::array::from_fn(|l| -4.0 * (d1[l] + d2[l]) + d3[l] + d4[l]),
        std::array::from_fn(|l| 4.0 * (d1[l] - d2[l]) - d3[l] + d4[l]),
        std::array::from_fn(|l| 2.0 * (d3[l] - d1[l]) - d2[l] + d4[l]),
        std::array::from_fn(|l| 2.0 * (d1[l] - d3[l]) - d2[l] + d4[l]),
        std::array::from_fn(|l| 4.0 * d1[l] - 5.0 * d3[l] + d5[l]),
    ]
}

/// `A^T x` for F(4x4, 3x3) along one line of 6.
#[inline(always)]
fn at6(x: [&Blk; 6]) -> [Blk; 4] {
    let [m0, m1, m2, m3, m4, m5] = x;
    [
        std::array::from_fn(|l| m0[l] + m1[l] + m2[l] + m3[l] + m4[l]),
        std::array::from_fn(|l| m1[l] - m2[l] + 2.0 * (m3[l] - m4[l])),
        std::array::from_fn(|l| m1[l] + m2[l] + 4.0 * (m3[l] + m4[l])),
        std::array::from_fn(|l| m1[l] - m2[l] + 8.0 * (m3[l] - m4[l]) + m5[l]),
    ]
}

/// `B^T d B` for F(4x4, 3x3), d row-major 6x6.
fn it4(d: &[Blk; 36]) -> [Blk; 36] {
    let mut t = [[0.0; LANES]; 36];
    for j in 0..6 {
        let col = bt6([
            &d[j],
            &d[6 + j],
            &d[12 + j],
            &d[18 + j],
            &d[24 + j],
            &d[30 + j],
        ]);
        for (i, v) in col.into_iter().enumerate() {
            t[i * 6 + j] = v;
        }
    }
    let mut v = [[0.0; LANES]; 36];
    for i in 0..6 {
        let r = 6 * i;
        let row = bt6([&t[r], &t[r + 1], &t[r + 2], &t[r + 3], &t[r + 4], &t[r + 5]]);
        v[r..r + 6].copy_from_slice(&row);
    }
    v
}

/// `A^T m A` for F(4x4, 3x3): the 4x4 outputs, row-major.
fn ot4(m: &[Blk; 36]) -> [Blk; 16] {
    let mut t = [[0.0; LANES]; 24];
    for j in 0..6 {
        let col = at6([
            &m[j],
            &m[6 + j],
            &m[12 + j],
            &m[18 + j],
            &m[24 + j],
            &m[30 + j],
        ]);
        for (i, v) in col.into_iter().enumerate() {
            t[i * 6 + j] = v;
        }
    }
    let mut y = [[0.0; LANES]; 16];
    for i in 0..4 {
        let r = 6 * i;
        let row = at6([&t[r], &t[r + 1], &t[r + 2], &t[r + 3], &t[r + 4], &t[r + 5]]);
        y[4 * i..4 * i + 4].copy_from_slice(&row);
    }
    y
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Both Winograd variants agree with im2col + gemm on a conv with ragged edges and a residual.
    #[test]
    fn winograd_variants_match_im2col() {
        let (cin, cout) = (32, 48);
        let mut st = 0x1234_5678u64;
        let mut rnd = || {
            st = st
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((st >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
        };
        let w: Vec<f32> = (0..9 * cin * cout).map(|_| rnd() * 0.2).collect();
        let b: Vec<f32> = (0..cout).map(|_| rnd()).collect();
        let mut c = FConv {
            kind: ConvKind::Dense,
            k: 3,
            stride: 1,
            pad: 1,
            pad_end: 1,
            cin,
            cout,
            w,
            b,
            wino: false,
            wino2: std::sync::OnceLock::new(),
            wino4: std::sync::OnceLock::new(),
        };
        let sh = Shape { g: 3, h: 13, w: 11 };
        let x: Vec<f32> = (0..sh.g * sh.h * sh.w * cin).map(|_| rnd()).collect();
        let res: Vec<f32> = (0..sh.g * sh.h * sh.w * cout).map(|_| rnd()).collect();
        let mut s = Scratch::default();
        let par = gemm::Parallelism::None;
        let mut want = Vec::new();
        conv(
            &c,
            &x,
            sh,
            &mut want,
            Some(&res),
            Some(Act::Relu),
            &mut s,
            par,
        );
        c.wino = true;
        let u2 = winograd_weights(&c.w, cin, cout, &G2);
        let u4 = winograd_weights(&c.w, cin, cout, &G4);
        let mut o2 = Vec::new();
        let mut o4 = Vec::new();
        conv_winograd::<4, 16, 2, 4>(
            &c,
            &u2,
            &x,
            sh,
            &mut o2,
            Some(&res),
            true,
            &mut s,
            par,
            it2,
            ot2,
        );
        conv_winograd::<6, 36, 4, 16>(
            &c,
            &u4,
            &x,
            sh,
            &mut o4,
            Some(&res),
            true,
            &mut s,
            par,
            it4,
            ot4,
        );
        let n = sh.g * sh.h * sh.w * cout;
        let scale = want[..n].iter().fold(0.0f32, |m, v| m.max(v.abs()));
        for (name, got) in [("F(2x2,3x3)", &o2), ("F(4x4,3x3)", &o4)] {
            let err = want[..n]
                .iter()
                .zip(&got[..n])
                .map(|(a, b)| (a - b).abs())
                .fold(0.0f32, f32::max);
            assert!(
                err <= 1e-5 * scale,
                "{name}: max error {err} (scale {scale})"
            );
        }
    }
}
