//! Stage 3's encoders: shapes, determinism, agreement with a naive reference convolution, checkpoints by
//! torchvision names (round trip, errors naming the tensor), MoCo lowering its loss, the bundled photographs.

use cacti_models::encoder::{Arch, Encoder, FrameSet, MocoConfig, photo_frames, train_moco};
use safetensors::{Dtype, tensor::TensorView};
use std::collections::HashMap;

/// Agreement with the f64 reference: max |ours - ref| <= TOL * max |ref| (f32 accumulation over up to 4608
/// terms per output, through up to 18 layers).
const TOL: f64 = 1e-4;

mod common;
use common::{Rng, Tensors, frames};

/// A torchvision-layout ResNet-18 state dict with non-trivial batch-norm statistics, plus `fc.*`.
fn torchvision_resnet18(seed: u64) -> Tensors {
    let mut r = Rng(seed);
    let mut t: Tensors = Vec::new();
    let mut conv = |t: &mut Tensors, name: &str, bn: &str, cout: usize, cin: usize, k: usize| {
        let std = (2.0 / (cin * k * k) as f64).sqrt() * 1.7;
        t.push((
            name.into(),
            vec![cout, cin, k, k],
            (0..cout * cin * k * k)
                .map(|_| (r.sym() * std) as f32)
                .collect(),
        ));
        t.push((
            format!("{bn}.weight"),
            vec![cout],
            (0..cout).map(|_| (0.5 + r.next()) as f32).collect(),
        ));
        t.push((
            format!("{bn}.bias"),
            vec![cout],
            (0..cout).map(|_| (0.2 * r.sym()) as f32).collect(),
        ));
        t.push((
            format!("{bn}.running_mean"),
            vec![cout],
            (0..cout).map(|_| (0.3 * r.sym()) as f32).collect(),
        ));
        t.push((
            format!("{bn}.running_var"),
            vec![cout],
            (0..cout).map(|_| (0.5 + r.next()) as f32).collect(),
        ));
    };
    conv(&mut t, "conv1.weight", "bn1", 64, 3, 7);
    for (li, cin, cout, stride) in [
        (1, 64, 64, 1),
        (2, 64, 128, 2),
        (3, 128, 256, 2),
        (4, 256, 512, 2),
    ] {
        for b in 0..2 {
            let bin = if b == 0 { cin } else { cout };
            let p = format!("layer{li}.{b}");
            conv(
                &mut t,
                &format!("{p}.conv1.weight"),
                &format!("{p}.bn1"),
                cout,
                bin,
                3,
            );
            conv(
                &mut t,
                &format!("{p}.conv2.weight"),
                &format!("{p}.bn2"),
                cout,
                cout,
                3,
            );
            if b == 0 && (stride != 1 || cin != cout) {
                conv(
                    &mut t,
                    &format!("{p}.downsample.0.weight"),
                    &format!("{p}.downsample.1"),
                    cout,
                    bin,
                    1,
                );
            }
        }
    }
    t.push(("fc.weight".into(), vec![1000, 512], vec![0.01; 512_000]));
    t.push(("fc.bias".into(), vec![1000], vec![0.0; 1000]));
    t
}

fn write(t: &Tensors, extra_i64: &[&str], dtype: Dtype) -> Vec<u8> {
    let bytes: Vec<Vec<u8>> = t
        .iter()
        .map(|(_, _, d)| match dtype {
            Dtype::F16 => d
                .iter()
                .flat_map(|v| half::f16::from_f32(*v).to_le_bytes())
                .collect(),
            _ => d.iter().flat_map(|v| v.to_le_bytes()).collect(),
        })
        .collect();
    let one = 7i64.to_le_bytes().to_vec();
    let mut views: Vec<(String, TensorView<'_>)> = t
        .iter()
        .zip(&bytes)
        .map(|((n, s, _), b)| (n.clone(), TensorView::new(dtype, s.clone(), b).unwrap()))
        .collect();
    for n in extra_i64 {
        views.push((
            n.to_string(),
            TensorView::new(Dtype::I64, vec![], &one).unwrap(),
        ));
    }
    safetensors::serialize(views, None).unwrap()
}

// ---- naive reference, NCHW, f64, batch norm unfolded ----

struct Ref<'a> {
    t: HashMap<&'a str, (&'a [usize], &'a [f32])>,
}

impl Ref<'_> {
    fn conv_bn(
        &self,
        x: &[f64],
        c: usize,
        h: usize,
        w: usize,
        name: &str,
        bn: &str,
        s: usize,
        p: usize,
        relu: bool,
    ) -> (Vec<f64>, usize, usize, usize) {
        let (shape, wt) = self.t[name];
        let (cout, cin, k) = (shape[0], shape[1], shape[2]);
        assert_eq!(cin, c);
        let oh = (h + 2 * p - k) / s + 1;
        let ow = (w + 2 * p - k) / s + 1;
        let mut out = vec![0.0f64; cout * oh * ow];
        let g = self.t[format!("{bn}.weight").as_str()].1;
        let b = self.t[format!("{bn}.bias").as_str()].1;
        let m = self.t[format!("{bn}.running_mean").as_str()].1;
        let v = self.t[format!("{bn}.running_var").as_str()].1;
        for co in 0..cout {
            for oy in 0..oh {
                for ox in 0..ow {
                    let mut acc = 0.0f64;
                    for ci in 0..cin {
                        for ky in 0..k {
                            let iy = (oy * s + ky) as isize - p as isize;
                            if iy < 0 || iy >= h as isize {
                                continue;
                            }
                            for kx in 0..k {
                                let ix = (ox * s + kx) as isize - p as isize;
                                if ix < 0 || ix >= w as isize {
                                    continue;
                                }
                                acc += x[(ci * h + iy as usize) * w + ix as usize]
                                    * wt[((co * cin + ci) * k + ky) * k + kx] as f64;
                            }
                        }
                    }
                    let y = (acc - m[co] as f64) / (v[co] as f64 + 1e-5).sqrt() * g[co] as f64
                        + b[co] as f64;
                    out[(co * oh + oy) * ow + ox] = if relu { y.max(0.0) } else { y };
                }
            }
        }
        (out, cout, oh, ow)
    }
}

fn normalise(img: &[u8], h: usize, w: usize) -> Vec<f64> {
    let mean = [0.485, 0.456, 0.406];
    let std = [0.229, 0.224, 0.225];
    let mut x = vec![0.0; 3 * h * w];
    for c in 0..3 {
        for i in 0..h * w {
            x[c * h * w + i] = (img[i * 3 + c] as f64 / 255.0 - mean[c]) / std[c];
        }
    }
    x
}

fn gap(x: &[f64], c: usize, hw: usize) -> Vec<f64> {
    (0..c)
        .map(|ci| x[ci * hw..(ci + 1) * hw].iter().sum::<f64>() / hw as f64)
        .collect()
}

fn resnet18_ref(r: &Ref, img: &[u8], h: usize, w: usize) -> Vec<f64> {
    let x = normalise(img, h, w);
    let (x, c, h, w) = r.conv_bn(&x, 3, h, w, "conv1.weight", "bn1", 2, 3, true);
    // max pool 3x3 s2 p1
    let oh = (h - 1) / 2 + 1;
    let ow = (w - 1) / 2 + 1;
    let mut p = vec![f64::NEG_INFINITY; c * oh * ow];
    for ci in 0..c {
        for oy in 0..oh {
            for ox in 0..ow {
                for ky in 0..3 {
                    for kx in 0..3 {
                        let iy = (oy * 2 + ky) as isize - 1;
                        let ix = (ox * 2 + kx) as isize - 1;
                        if iy >= 0 && iy < h as isize && ix >= 0 && ix < w as isize {
                            let v = x[(ci * h + iy as usize) * w + ix as usize];
                            let o = &mut p[(ci * oh + oy) * ow + ox];
                            *o = o.max(v);
                        }
                    }
                }
            }
        }
    }
    let (mut x, mut c, mut h, mut w) = (p, c, oh, ow);
    for (li, stride) in [(1, 1), (2, 2), (3, 2), (4, 2)] {
        for b in 0..2 {
            let s = if b == 0 { stride } else { 1 };
            let pre = format!("layer{li}.{b}");
            let (y, c1, h1, w1) = r.conv_bn(
                &x,
                c,
                h,
                w,
                &format!("{pre}.conv1.weight"),
                &format!("{pre}.bn1"),
                s,
                1,
                true,
            );
            let (y, c2, h2, w2) = r.conv_bn(
                &y,
                c1,
                h1,
                w1,
                &format!("{pre}.conv2.weight"),
                &format!("{pre}.bn2"),
                1,
                1,
                false,
            );
            let sc = if r
                .t
                .contains_key(format!("{pre}.downsample.0.weight").as_str())
            {
                r.conv_bn(
                    &x,
                    c,
                    h,
                    w,
                    &format!("{pre}.downsample.0.weight"),
                    &format!("{pre}.downsample.1"),
                    s,
                    0,
                    false,
                )
                .0
            } else {
                x.clone()
            };
            x = y.iter().zip(&sc).map(|(a, b)| (a + b).max(0.0)).collect();
            (c, h, w) = (c2, h2, w2);
        }
    }
    gap(&x, c, h * w)
}

fn small_ref(r: &Ref, img: &[u8], h: usize, w: usize) -> Vec<f64> {
    let x = normalise(img, h, w);
    let (mut x, mut c, mut h, mut w) =
        r.conv_bn(&x, 3, h, w, "stem.conv.weight", "stem.bn", 4, 0, true);
    for i in 1..4 {
        (x, c, h, w) = r.conv_bn(
            &x,
            c,
            h,
            w,
            &format!("stage{i}.conv.weight"),
            &format!("stage{i}.bn"),
            2,
            1,
            true,
        );
    }
    gap(&x, c, h * w)
}

/// The keypoint encoder: its convs, then per channel the softmax over positions and the expected pixel centre
/// (all x, then all y, in [-1, 1]).
fn keypoints_ref(r: &Ref, img: &[u8], h: usize, w: usize) -> Vec<f64> {
    let x = normalise(img, h, w);
    let (mut x, mut c, mut h, mut w) =
        r.conv_bn(&x, 3, h, w, "stem.conv.weight", "stem.bn", 4, 0, true);
    for (i, s) in [(1, 1), (2, 2), (3, 1)] {
        let (conv, bn) = (format!("stage{i}.conv.weight"), format!("stage{i}.bn"));
        (x, c, h, w) = r.conv_bn(&x, c, h, w, &conv, &bn, s, 1, true);
    }
    (x, c, h, w) = r.conv_bn(
        &x,
        c,
        h,
        w,
        "keypoints.conv.weight",
        "keypoints.bn",
        1,
        1,
        false,
    );
    let hw = h * w;
    let centre = |i: usize, n: usize| (2 * i + 1) as f64 / n as f64 - 1.0;
    let (mut ex, mut ey) = (Vec::new(), Vec::new());
    for m in x.chunks_exact(hw).take(c) {
        let top = m.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
        let e: Vec<f64> = m.iter().map(|v| (v - top).exp()).collect();
        let sum: f64 = e.iter().sum();
        ex.push((0..hw).map(|p| e[p] * centre(p % w, w)).sum::<f64>() / sum);
        ey.push((0..hw).map(|p| e[p] * centre(p / w, h)).sum::<f64>() / sum);
    }
    ex.extend(ey);
    ex
}

fn max_rel_err(ours: &[f32], reference: &[f64]) -> f64 {
    let scale = reference.iter().fold(0.0f64, |m, v| m.max(v.abs()));
    assert!(scale > 0.0);
    ours.iter()
        .zip(reference)
        .map(|(a, b)| (*a as f64 - b).abs())
        .fold(0.0, f64::max)
        / scale
}

#[test]
fn shapes_and_determinism() {
    for arch in Arch::ALL {
        assert_eq!(Arch::parse(arch.name()), Some(arch));
        let a = Encoder::random(arch, 3);
        let b = Encoder::random(arch, 3);
        let c = Encoder::random(arch, 4);
        assert_eq!(a.dim(), arch.dim());
        assert_eq!(a.arch(), arch);
        assert_eq!(a.weights_hash(), b.weights_hash());
        assert_ne!(a.weights_hash(), c.weights_hash());
        assert_eq!(a.weights_hash().len(), 64);
        let (n, h, w) = (5, 64, 96);
        let f = frames(n, h, w, 1);
        let mut ea = vec![0.0; n * a.dim()];
        let mut eb = vec![0.0; n * a.dim()];
        let mut ec = vec![0.0; n * a.dim()];
        a.embed(&f, n, h, w, &mut ea).unwrap();
        b.embed(&f, n, h, w, &mut eb).unwrap();
        c.embed(&f, n, h, w, &mut ec).unwrap();
        assert_eq!(ea, eb, "{arch}: same seed, same embedding");
        assert_ne!(ea, ec, "{arch}: another seed, another embedding");
        assert!(ea.iter().all(|v| v.is_finite()));
        // one frame alone (all threads inside the products) = the same frame in a batch
        let mut one = vec![0.0; a.dim()];
        a.embed(&f[2 * h * w * 3..3 * h * w * 3], 1, h, w, &mut one)
            .unwrap();
        let row = &ea[2 * a.dim()..3 * a.dim()];
        for (x, y) in one.iter().zip(row) {
            assert!(
                (x - y).abs() <= 1e-5 * (1.0 + y.abs()),
                "{arch}: {x} vs {y}"
            );
        }
        // wrong sizes are errors, not panics
        assert!(a.embed(&f, n + 1, h, w, &mut ea).is_err());
        assert!(
            a.embed(
                &f[..n * 16 * 16 * 3],
                n,
                16,
                16,
                &mut vec![0.0; n * a.dim()]
            )
            .is_err()
        );
        assert!(a.embed(&f, n, h, w, &mut vec![0.0; 3]).is_err());
        let mut empty: Vec<f32> = Vec::new();
        a.embed(&[], 0, h, w, &mut empty).unwrap();
    }
}

#[test]
fn resnet18_matches_naive_reference_convolution() {
    let t = torchvision_resnet18(11);
    let bytes = write(
        &t,
        &[
            "bn1.num_batches_tracked",
            "layer1.0.bn1.num_batches_tracked",
        ],
        Dtype::F32,
    );
    let enc = Encoder::from_safetensors(Arch::Resnet18, &bytes).unwrap();
    let r = Ref {
        t: t.iter()
            .map(|(n, s, d)| (n.as_str(), (s.as_slice(), d.as_slice())))
            .collect(),
    };
    // non-square, not a multiple of 32: every padding and rounding path; 8 frames = groups of 4 on 2 threads,
    // enough tiles for Winograd F(4x4, 3x3) in layer1 and F(2x2, 3x3) after it
    let (n, h, w) = (8, 70, 64);
    let f = frames(n, h, w, 5);
    let mut out = vec![0.0; n * 512];
    enc.embed(&f, n, h, w, &mut out).unwrap();
    for i in 0..n {
        let reference = resnet18_ref(&r, &f[i * h * w * 3..(i + 1) * h * w * 3], h, w);
        let err = max_rel_err(&out[i * 512..(i + 1) * 512], &reference);
        eprintln!("resnet18 frame {i}: max error {err:e} x max|ref|");
        assert!(
            err <= TOL,
            "frame {i}: max error {err:e} x max|ref| > {TOL:e}"
        );
    }
}

/// A seeded random encoder agrees with its naive reference on frames of each size.
fn matches_reference(
    arch: Arch,
    seed: u64,
    sizes: [(usize, usize); 2],
    reference: fn(&Ref, &[u8], usize, usize) -> Vec<f64>,
) {
    let enc = Encoder::random(arch, seed);
    let t: Tensors = enc
        .tensors()
        .map(|(n, s, d)| (n.to_string(), s.to_vec(), d.to_vec()))
        .collect();
    let r = Ref {
        t: t.iter()
            .map(|(n, s, d)| (n.as_str(), (s.as_slice(), d.as_slice())))
            .collect(),
    };
    for (h, w) in sizes {
        let f = frames(3, h, w, seed - 1);
        let mut out = vec![0.0; 3 * enc.dim()];
        enc.embed(&f, 3, h, w, &mut out).unwrap();
        for i in 0..3 {
            let want = reference(&r, &f[i * h * w * 3..(i + 1) * h * w * 3], h, w);
            let err = max_rel_err(&out[i * enc.dim()..(i + 1) * enc.dim()], &want);
            assert!(err <= TOL, "{arch} {h}x{w} frame {i}: max error {err:e}");
        }
    }
}

#[test]
fn keypoints_match_naive_reference_convolution_and_spatial_softmax() {
    assert_eq!(Encoder::random(Arch::Keypoints, 5).dim(), 128);
    matches_reference(Arch::Keypoints, 5, [(64, 64), (45, 37)], keypoints_ref);
}

#[test]
fn small_matches_naive_reference_convolution() {
    matches_reference(Arch::Small, 9, [(128, 128), (45, 37)], small_ref);
}

#[test]
fn save_then_load_embeds_identically() {
    let t = torchvision_resnet18(2);
    let enc = Encoder::from_safetensors(Arch::Resnet18, &write(&t, &[], Dtype::F32)).unwrap();
    let (n, h, w) = (3, 64, 64);
    let f = frames(n, h, w, 3);
    for e in [
        enc,
        Encoder::random(Arch::Small, 1),
        Encoder::random(Arch::Resnet18, 1),
    ] {
        let saved = e.to_safetensors().unwrap();
        let back = Encoder::from_safetensors(e.arch(), &saved).unwrap();
        assert_eq!(back.weights_hash(), e.weights_hash());
        assert_eq!(back.to_safetensors().unwrap(), saved);
        let mut a = vec![0.0; n * e.dim()];
        let mut b = vec![0.0; n * e.dim()];
        e.embed(&f, n, h, w, &mut a).unwrap();
        back.embed(&f, n, h, w, &mut b).unwrap();
        assert_eq!(a, b, "{}", e.arch());
    }
    // f16 checkpoints load too (values rounded to f16)
    let half_enc = Encoder::from_safetensors(Arch::Resnet18, &write(&t, &[], Dtype::F16)).unwrap();
    let mut out = vec![0.0; n * 512];
    half_enc.embed(&f, n, h, w, &mut out).unwrap();
    assert!(out.iter().all(|v| v.is_finite()));
}

#[test]
fn bad_checkpoints_name_the_tensor() {
    let t = torchvision_resnet18(4);
    let check = |t: &Tensors, extra: &[&str], name: &str| {
        let err = Encoder::from_safetensors(Arch::Resnet18, &write(t, extra, Dtype::F32))
            .unwrap_err()
            .to_string();
        assert!(
            err.contains(&format!("`{name}`")),
            "error `{err}` does not name `{name}`"
        );
    };
    // wrong shape
    let mut bad = t.clone();
    let i = bad
        .iter()
        .position(|(n, _, _)| n == "layer2.0.conv1.weight")
        .unwrap();
    bad[i].1 = vec![128, 64, 1, 9];
    check(&bad, &[], "layer2.0.conv1.weight");
    // missing
    let mut bad = t.clone();
    bad.retain(|(n, _, _)| n != "layer3.1.bn2.running_var");
    check(&bad, &[], "layer3.1.bn2.running_var");
    // unexpected
    let mut bad = t.clone();
    bad.push(("layer5.0.conv1.weight".into(), vec![1], vec![0.0]));
    check(&bad, &[], "layer5.0.conv1.weight");
    check(
        &t,
        &["layer9.bn.num_batches_tracked"],
        "layer9.bn.num_batches_tracked",
    );
    // a small checkpoint is not a resnet18 one
    let small = Encoder::random(Arch::Small, 0).to_safetensors().unwrap();
    assert!(Encoder::from_safetensors(Arch::Resnet18, &small).is_err());
    assert!(Encoder::from_safetensors(Arch::Small, b"not safetensors").is_err());
}

#[test]
fn moco_config_serde_and_validation() {
    let d = MocoConfig::default();
    assert_eq!(
        (d.queue, d.momentum, d.temperature, d.proj_dim),
        (4096, 0.99, 0.1, 128)
    );
    let r = MocoConfig::reference();
    assert_eq!((r.queue, r.momentum, r.temperature), (65536, 0.999, 0.2));
    d.validate().unwrap();
    r.validate().unwrap();
    let j = serde_json::to_string(&r).unwrap();
    assert_eq!(serde_json::from_str::<MocoConfig>(&j).unwrap(), r);
    assert_eq!(serde_json::from_str::<MocoConfig>("{}").unwrap(), d);
    assert!(serde_json::from_str::<MocoConfig>(r#"{"queu": 5}"#).is_err());
    let bad = MocoConfig {
        temperature: 0.0,
        ..d.clone()
    };
    assert_eq!(bad.validate().unwrap_err().0, "temperature");
    let bad = MocoConfig {
        crop_scale: [0.5, 0.2],
        ..d.clone()
    };
    assert_eq!(bad.validate().unwrap_err().0, "crop_scale");
    let bad = MocoConfig {
        batch: 30,
        shuffle_bn_groups: 4,
        ..d
    };
    assert_eq!(bad.validate().unwrap_err().0, "shuffle_bn_groups");
}

#[test]
fn photo_frames_decode() {
    let a = photo_frames(12, 48, 1).unwrap();
    let b = photo_frames(12, 48, 1).unwrap();
    let c = photo_frames(12, 48, 2).unwrap();
    assert_eq!(
        (a.n, a.h, a.w, a.images.len()),
        (12, 48, 48, 12 * 48 * 48 * 3)
    );
    assert_eq!(a.images, b.images);
    assert_ne!(a.images, c.images);
    let mean = a.images.iter().map(|&v| v as f64).sum::<f64>() / a.images.len() as f64;
    let var = a
        .images
        .iter()
        .map(|&v| (v as f64 - mean).powi(2))
        .sum::<f64>()
        / a.images.len() as f64;
    assert!(
        var.sqrt() > 10.0,
        "photographs, not flat images: std {}",
        var.sqrt()
    );
    assert!(!cacti_models::encoder::PHOTOS_SOURCE.is_empty());
}

#[test]
fn moco_steps_lower_the_loss() {
    let frames: FrameSet = photo_frames(64, 40, 7).unwrap();
    let cfg = MocoConfig {
        queue: 64,
        batch: 32,
        epochs: 12,
        input: 32,
        lr: 0.05,
        shuffle_bn_groups: 2,
        ..MocoConfig::default()
    };
    let mut reports = 0;
    let res = train_moco(Arch::Small, &cfg, &frames, 3, &mut |p| {
        reports += 1;
        assert!(p.loss.is_finite() && p.step <= p.steps);
        true
    })
    .unwrap();
    assert!(reports > 0);
    assert_eq!(res.steps, 24);
    let l = &res.epoch_losses;
    let early = (l[1] + l[2]) / 2.0;
    let late = (l[10] + l[11]) / 2.0;
    assert!(late < early, "loss did not go down: {l:?}");
    // the checkpoint is the encoder
    let back = Encoder::from_safetensors(Arch::Small, &res.checkpoint).unwrap();
    assert_eq!(back.weights_hash(), res.encoder.weights_hash());
    let f = &frames.images[..4 * 40 * 40 * 3];
    let (mut a, mut b) = (vec![0.0; 4 * 256], vec![0.0; 4 * 256]);
    res.encoder.embed(f, 4, 40, 40, &mut a).unwrap();
    back.embed(f, 4, 40, 40, &mut b).unwrap();
    assert_eq!(a, b);
    // cancelling stops it
    let err = train_moco(Arch::Small, &cfg, &frames, 3, &mut |p| p.step < 5).unwrap_err();
    assert!(
        matches!(err, cacti_models::ModelError::Cancelled(5)),
        "{err}"
    );
}

/// A MoCo training small enough for a test (40 photo crops of 32 px, batch 16, queue 64) of `epochs` epochs, and a
/// one-thread pool to run it in (deterministic).
fn tiny_moco(epochs: usize) -> (FrameSet, MocoConfig, rayon::ThreadPool) {
    let frames: FrameSet = photo_frames(32, 40, 7).unwrap();
    let cfg = MocoConfig {
        queue: 64,
        batch: 16,
        epochs,
        input: 32,
        shuffle_bn_groups: 2,
        ..MocoConfig::default()
    };
    let one = rayon::ThreadPoolBuilder::new()
        .num_threads(1)
        .build()
        .unwrap();
    (frames, cfg, one)
}

/// Every step of a training goes through the `Cores` it is given, and a `Cores` that runs the steps where they
/// are called trains exactly what `train_moco` does.
#[test]
fn moco_runs_each_step_on_the_cores_it_is_given() {
    struct Counting(std::sync::atomic::AtomicUsize);
    impl cacti_models::cores::Cores for Counting {
        fn run(&self, step: &mut (dyn FnMut() + Send)) {
            self.0.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
            step()
        }
    }
    let (frames, cfg, one) = tiny_moco(2);
    let counting = Counting(Default::default());
    let lent = one
        .install(|| {
            cacti_models::encoder::train_moco_on(
                Arch::Small,
                &cfg,
                &frames,
                5,
                &counting,
                &mut |_| true,
            )
        })
        .unwrap();
    let plain = one
        .install(|| train_moco(Arch::Small, &cfg, &frames, 5, &mut |_| true))
        .unwrap();
    assert_eq!(counting.0.into_inner(), plain.steps);
    assert_eq!(lent.epoch_losses, plain.epoch_losses);
    assert_eq!(lent.encoder.weights_hash(), plain.encoder.weights_hash());
}

/// A fine-tuning starts from the given encoder's weights: from the very weights a training of that seed draws, it
/// trains exactly what that training does; from other weights, something else.
#[test]
fn moco_from_an_encoder_starts_at_its_weights() {
    let (frames, cfg, one) = tiny_moco(1);
    let run = |start: Option<Encoder>| {
        one.install(|| match start {
            Some(e) => cacti_models::encoder::train_moco_from(
                &e,
                &cfg,
                &frames,
                5,
                &cacti_models::cores::InPlace,
                &mut |_| true,
            ),
            None => train_moco(Arch::Small, &cfg, &frames, 5, &mut |_| true),
        })
        .unwrap()
    };
    let scratch = run(None);
    let same = run(Some(Encoder::random(
        Arch::Small,
        cacti_models::rng::mix(&[5, 0x0a11]),
    )));
    assert_eq!(same.encoder.weights_hash(), scratch.encoder.weights_hash());
    let other = run(Some(Encoder::random(Arch::Small, 99)));
    assert_ne!(other.encoder.weights_hash(), scratch.encoder.weights_hash());
}

/// At the campaign's frame sizes and batch sizes (the embed job's groups of 64, the eval job's one frame per episode
/// and camera), a frame's embedding does not depend on the frames embedded with it, in any rayon pool size.
#[test]
fn embeddings_do_not_depend_on_the_batch_at_campaign_sizes() {
    for (h, n) in [(64usize, 40usize), (128, 24)] {
        let enc = Encoder::random(Arch::Small, 7);
        let f = frames(n, h, h, 9);
        let fb = h * h * 3;
        let dim = enc.dim();
        for threads in [1usize, 2, 3] {
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .unwrap();
            let mut all = vec![0.0; n * dim];
            pool.install(|| enc.embed(&f, n, h, h, &mut all)).unwrap();
            for chunk in [1usize, 7, 20] {
                for start in (0..n).step_by(chunk) {
                    let m = chunk.min(n - start);
                    let mut part = vec![0.0; m * dim];
                    pool.install(|| {
                        enc.embed(&f[start * fb..(start + m) * fb], m, h, h, &mut part)
                    })
                    .unwrap();
                    for (k, (x, y)) in part
                        .iter()
                        .zip(&all[start * dim..(start + m) * dim])
                        .enumerate()
                    {
                        assert!(
                            (x - y).abs() <= 1e-4 * (1.0 + y.abs()),
                            "{h}px, {threads} threads, chunks of {chunk}: frame {} dim {}: {x} vs {y}",
                            start + k / dim,
                            k % dim
                        );
                    }
                }
            }
        }
    }
}

/// Look pairs: with twins the two views of a sample come from an image and its twin; training runs, the twins
/// change what it learns, and a twin set of the wrong size is refused with a clear error.
#[test]
fn moco_trains_on_look_pairs_and_refuses_mismatched_twins() {
    let mut frames: FrameSet = photo_frames(32, 40, 7).unwrap();
    let cfg = MocoConfig {
        queue: 32,
        batch: 16,
        epochs: 2,
        input: 32,
        shuffle_bn_groups: 2,
        ..MocoConfig::default()
    };
    let plain = train_moco(Arch::Small, &cfg, &frames, 3, &mut |_| true).unwrap();
    // "another look" of each photo crop: its colours inverted
    frames.twins = frames.images.iter().map(|&x| 255 - x).collect();
    let paired = train_moco(Arch::Small, &cfg, &frames, 3, &mut |_| true).unwrap();
    assert!(paired.epoch_losses.iter().all(|l| l.is_finite()));
    assert_ne!(plain.encoder.weights_hash(), paired.encoder.weights_hash());
    frames.twins.truncate(100);
    let err = train_moco(Arch::Small, &cfg, &frames, 3, &mut |_| true).unwrap_err();
    assert!(err.to_string().contains("twins"), "{err}");
}

/// 64 photo crops of 40 x 40, each with three targets: two the frame shows (its mean red and mean green) and a
/// constant.
fn colour_target_frames() -> FrameSet {
    let mut frames: FrameSet = photo_frames(64, 40, 7).unwrap();
    let fb = 40 * 40 * 3;
    frames.target_dim = 3;
    frames.targets = (0..frames.n)
        .flat_map(|i| {
            let img = &frames.images[i * fb..(i + 1) * fb];
            let mean = |c: usize| {
                img.iter()
                    .skip(c)
                    .step_by(3)
                    .map(|&x| x as f32)
                    .sum::<f32>()
                    / 1600.0
            };
            [mean(0), mean(1), 7.0]
        })
        .collect();
    frames
}

/// Frames of a bright square on a noisy dark ground, each with the square's centre (x, y in pixels) and a constant
/// as its targets.
fn square_target_frames(n: usize, side: usize) -> FrameSet {
    let mut r = Rng(11);
    let fb = side * side * 3;
    let mut frames = FrameSet::new(vec![0; n * fb], n, side, side);
    frames.target_dim = 3;
    for i in 0..n {
        let img = &mut frames.images[i * fb..(i + 1) * fb];
        img.iter_mut().for_each(|p| *p = (r.next() * 60.0) as u8);
        let (sq, x0, y0) = (
            6,
            (r.next() * (side - 6) as f64) as usize,
            (r.next() * (side - 6) as f64) as usize,
        );
        for y in y0..y0 + sq {
            for x in x0..x0 + sq {
                img[(y * side + x) * 3..(y * side + x) * 3 + 3].copy_from_slice(&[250, 240, 90]);
            }
        }
        let half = sq as f32 / 2.0;
        frames
            .targets
            .extend([x0 as f32 + half, y0 as f32 + half, 3.0]);
    }
    frames
}

fn correlation(x: &[f64], y: &[f64]) -> f64 {
    let n = x.len() as f64;
    let (mx, my) = (x.iter().sum::<f64>() / n, y.iter().sum::<f64>() / n);
    let cov: f64 = x.iter().zip(y).map(|(a, b)| (a - mx) * (b - my)).sum();
    let vx: f64 = x.iter().map(|a| (a - mx).powi(2)).sum();
    let vy: f64 = y.iter().map(|b| (b - my).powi(2)).sum();
    cov / (vx * vy).sqrt()
}

/// A quick supervised recipe on 40 x 40 frames, without augmentations, whose encoder outputs its head's estimate.
fn head_output_cfg(epochs: usize) -> MocoConfig {
    MocoConfig {
        batch: 32,
        epochs,
        input: 40,
        lr: 0.05,
        jitter_p: 0.0,
        grayscale_p: 0.0,
        blur_p: 0.0,
        crop_scale: [1.0, 1.0],
        shuffle_bn_groups: 2,
        head_output: true,
        ..MocoConfig::default()
    }
}

/// The keypoint encoder, supervised on where a square is, reads it back from frames it embeds (the trainer's
/// spatial softmax and the inference engine's agree), and its checkpoint loads as a keypoint encoder.
#[test]
fn a_supervised_keypoint_encoder_reads_where_a_square_is() {
    let frames = square_target_frames(256, 40);
    let cfg = head_output_cfg(20);
    let res = train_moco(Arch::Keypoints, &cfg, &frames, 3, &mut |_| true).unwrap();
    let enc = Encoder::from_safetensors(Arch::Keypoints, &res.checkpoint).unwrap();
    assert_eq!(enc.dim(), 3);
    let mut out = vec![0.0f32; frames.n * 3];
    enc.embed(&frames.images, frames.n, 40, 40, &mut out)
        .unwrap();
    for k in 0..2 {
        let (est, truth): (Vec<f64>, Vec<f64>) = (0..frames.n)
            .map(|i| (out[i * 3 + k] as f64, frames.targets[i * 3 + k] as f64))
            .unzip();
        let r = correlation(&est, &truth);
        assert!(
            r > 0.9,
            "coordinate {k}: r = {r:.3} (losses {:?})",
            res.epoch_losses
        );
    }
    assert!(Encoder::from_safetensors(Arch::Small, &res.checkpoint).is_err());
}

/// Supervised mode: with targets the encoder learns to regress them (here each photo's mean red and mean green,
/// plus a constant that is left out), the loss falls, and targets of the wrong size are refused.
#[test]
fn a_supervised_encoder_learns_its_targets_and_refuses_mismatched_ones() {
    let mut frames = colour_target_frames();
    let cfg = MocoConfig {
        batch: 32,
        epochs: 12,
        input: 32,
        lr: 0.05,
        jitter_p: 0.0,
        grayscale_p: 0.0,
        shuffle_bn_groups: 2,
        ..MocoConfig::default()
    };
    let res = train_moco(Arch::Small, &cfg, &frames, 3, &mut |_| true).unwrap();
    let l = &res.epoch_losses;
    assert!(l.iter().all(|x| x.is_finite()));
    let (early, late) = ((l[0] + l[1]) / 2.0, (l[10] + l[11]) / 2.0);
    assert!(
        late < 0.8 * early,
        "the regression loss did not fall: {l:?}"
    );
    frames.targets.pop();
    let err = train_moco(Arch::Small, &cfg, &frames, 3, &mut |_| true).unwrap_err();
    assert!(err.to_string().contains("targets"), "{err}");
}

#[test]
fn a_supervised_encoder_with_head_output_embeds_its_state_estimate_and_its_checkpoint_keeps_the_head()
 {
    let mut frames = colour_target_frames();
    let cfg = head_output_cfg(12);
    let res = train_moco(Arch::Small, &cfg, &frames, 3, &mut |_| true).unwrap();
    let enc = &res.encoder;
    assert!(enc.has_head());
    assert_eq!(
        enc.dim(),
        3,
        "the head's outputs, not the 256 pooled features"
    );
    let mut out = vec![0.0f32; frames.n * 3];
    enc.embed(&frames.images, frames.n, 40, 40, &mut out)
        .unwrap();
    // the estimate follows the standardized target: correlation of output 0 with the mean red over the frames
    let (x, y): (Vec<f64>, Vec<f64>) = (0..frames.n)
        .map(|i| (out[i * 3] as f64, frames.targets[i * 3] as f64))
        .unzip();
    let corr = correlation(&x, &y);
    assert!(
        corr > 0.5,
        "the head's estimate does not follow its target: r = {corr:.3}"
    );
    assert!(
        (0..frames.n).all(|i| out[i * 3 + 2] == 0.0),
        "a constant target's output is 0"
    );
    // saved and loaded, the head comes back and the embeddings are the same
    let loaded = Encoder::from_safetensors(Arch::Small, &res.checkpoint).unwrap();
    assert!(loaded.has_head());
    assert_eq!(loaded.weights_hash(), enc.weights_hash());
    let mut again = vec![0.0f32; frames.n * 3];
    loaded
        .embed(&frames.images, frames.n, 40, 40, &mut again)
        .unwrap();
    assert_eq!(again, out);
    // a checkpoint with part of a head is refused, naming the missing tensor
    let st = safetensors::SafeTensors::deserialize(&res.checkpoint).unwrap();
    let kept: Vec<(String, safetensors::tensor::TensorView)> = st
        .tensors()
        .into_iter()
        .filter(|(n, _)| n != "head.2.bias")
        .collect();
    let partial = safetensors::serialize(kept, None).unwrap();
    let err = Encoder::from_safetensors(Arch::Small, &partial).unwrap_err();
    assert!(err.to_string().contains("head.2.bias"), "{err}");
    // MoCo has no meaningful head to output
    frames.targets.clear();
    frames.target_dim = 0;
    let err = train_moco(Arch::Small, &cfg, &frames, 3, &mut |_| true).unwrap_err();
    assert!(err.to_string().contains("head_output"), "{err}");
}
