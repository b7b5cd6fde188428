//! An encoder trained through another model's loss (the BC policy's: the paper's fine-tuned representation): the
//! backbone on candle with its batch norm in eval mode (the start's running statistics, as the frozen encoder
//! applies them, so the fine-tuned encoder embeds exactly as it trained), the whole backbone or its last units
//! trainable, the rest fixed at the start's weights.

use super::arch::{BN_EPS, ConvDesc, Topology, Unit};
use super::infer::{MEAN, STD};
use super::{Arch, Encoder};
use crate::error::ModelError;
use candle_core::{Device, Tensor, Var};

/// The trainable copy of an encoder.
pub struct TunableEncoder {
    arch: Arch,
    topo: Topology,
    /// Every tensor in the topology's spec order (running statistics included).
    params: Vec<Vec<f32>>,
    /// The spec indices that train (convs, batch-norm scales and shifts of the trained units), ascending.
    trained: Vec<usize>,
}

/// The input of [`TunableEncoder::forward`]: u8 RGB frames `[n, h, w, 3]` as normalised `[n, 3, h, w]` floats,
/// the same normalisation as [`Encoder::embed`].
pub fn frames_tensor(frames: &[u8], n: usize, h: usize, w: usize) -> Result<Tensor, ModelError> {
    if frames.len() != n * h * w * 3 {
        return Err(ModelError::EncoderInput(format!(
            "{} bytes of frames, expected n*h*w*3 = {n}*{h}*{w}*3",
            frames.len()
        )));
    }
    let mut x = vec![0f32; frames.len()];
    let plane = h * w;
    for i in 0..n {
        let img = &frames[i * plane * 3..(i + 1) * plane * 3];
        let out = &mut x[i * plane * 3..(i + 1) * plane * 3];
        for (p, px) in img.chunks_exact(3).enumerate() {
            for c in 0..3 {
                out[c * plane + p] = (px[c] as f32 / 255.0 - MEAN[c]) / STD[c];
            }
        }
    }
    Tensor::from_vec(x, (n, 3, h, w), &Device::Cpu).map_err(|e| ModelError::Train(e.to_string()))
}

impl TunableEncoder {
    /// A trainable copy of `start`, training its last `last_units` units (the stem counts as the first unit;
    /// `None`: all of them). An encoder with a head (a supervised state estimate) is refused: fine-tuning reads
    /// the backbone's features.
    pub fn new(start: &Encoder, last_units: Option<usize>) -> Result<TunableEncoder, ModelError> {
        if start.has_head() {
            return Err(ModelError::EncoderInput(
                "this encoder outputs its head's state estimate; fine-tuning trains the backbone's features: \
                 use an encoder without head_output"
                    .into(),
            ));
        }
        if !start.arch.trainable() {
            return Err(ModelError::EncoderInput(format!(
                "{} embeds frozen here and has no training path: fine-tune a small, keypoints or resnet18 encoder",
                start.arch
            )));
        }
        if !start.default_readout() {
            return Err(ModelError::EncoderInput(
                "this encoder reads out another layer or pool than its architecture's own; fine-tuning trains \
                 through the architecture's readout: start from an encoder without `layer` and `pool`"
                    .into(),
            ));
        }
        let topo = (*start.topo).clone();
        let units = unit_convs(&topo);
        let n = last_units.unwrap_or(units.len());
        if n == 0 || n > units.len() {
            return Err(ModelError::EncoderInput(format!(
                "last_units = {n}: {} has {} units (the stem and {} more)",
                start.arch,
                units.len(),
                units.len() - 1
            )));
        }
        let mut trained: Vec<usize> = units[units.len() - n..]
            .iter()
            .flatten()
            .flat_map(|c| [c.first, c.first + 1, c.first + 2])
            .collect();
        trained.sort_unstable();
        Ok(TunableEncoder {
            arch: start.arch,
            topo,
            params: start.backbone_params().to_vec(),
            trained,
        })
    }

    pub fn dim(&self) -> usize {
        self.arch.dim()
    }

    /// The values of the trained tensors, in [`TunableEncoder::trained_shapes`]'s order.
    pub fn trained_values(&self) -> Vec<Vec<f32>> {
        self.trained
            .iter()
            .map(|&i| self.params[i].clone())
            .collect()
    }

    pub fn trained_shapes(&self) -> Vec<Vec<usize>> {
        self.trained
            .iter()
            .map(|&i| self.topo.spec[i].1.clone())
            .collect()
    }

    /// Sets the trained tensors (as [`TunableEncoder::trained_values`] orders them).
    pub fn set_trained(&mut self, values: &[Vec<f32>]) -> Result<(), ModelError> {
        if values.len() != self.trained.len()
            || values
                .iter()
                .zip(&self.trained)
                .any(|(v, &i)| v.len() != self.params[i].len())
        {
            return Err(ModelError::Train(
                "fine-tuned encoder tensors do not match its trained tensors".into(),
            ));
        }
        for (v, &i) in values.iter().zip(&self.trained) {
            self.params[i].clone_from(v);
        }
        Ok(())
    }

    /// Features `[n, dim]` of normalised frames `x` ([`frames_tensor`]); `vars` are the trained tensors (as
    /// [`TunableEncoder::trained_values`] orders them) when gradients should flow into them, or empty to use the
    /// current values as constants.
    pub fn forward(&self, vars: &[Var], x: &Tensor) -> candle_core::Result<Tensor> {
        let dev = Device::Cpu;
        let mut p: Vec<Option<Tensor>> = vec![None; self.params.len()];
        for (k, &i) in self.trained.iter().enumerate() {
            if let Some(v) = vars.get(k) {
                p[i] = Some(v.as_tensor().clone());
            }
        }
        let mut get = |i: usize| -> candle_core::Result<Tensor> {
            match &p[i] {
                Some(t) => Ok(t.clone()),
                None => {
                    let t =
                        Tensor::from_slice(&self.params[i], self.topo.spec[i].1.as_slice(), &dev)?;
                    p[i] = Some(t.clone());
                    Ok(t)
                }
            }
        };
        let mut conv_bn = |x: &Tensor, c: &ConvDesc, relu: bool| -> candle_core::Result<Tensor> {
            let y = x.conv2d(&get(c.first)?, c.pad, c.stride, 1, 1)?;
            let ch = c.cout;
            let (gamma, beta) = (get(c.first + 1)?, get(c.first + 2)?);
            let (mean, var) = (&self.params[c.first + 3], &self.params[c.first + 4]);
            let inv: Vec<f32> = var.iter().map(|v| 1.0 / (v + BN_EPS).sqrt()).collect();
            let inv = Tensor::from_vec(inv, ch, &dev)?;
            let mean = Tensor::from_slice(mean, ch, &dev)?;
            let scale = (gamma * &inv)?;
            let shift = (beta - (mean * &scale)?)?;
            let y = y
                .broadcast_mul(&scale.reshape((1, ch, 1, 1))?)?
                .broadcast_add(&shift.reshape((1, ch, 1, 1))?)?;
            if relu { y.relu() } else { Ok(y) }
        };
        let mut x = conv_bn(x, &self.topo.stem, true)?;
        if self.topo.maxpool {
            x = super::moco::maxpool3s2(&x)?;
        }
        for u in &self.topo.units {
            x = match u {
                Unit::Plain(c) => conv_bn(&x, c, true)?,
                Unit::Linear(c) => conv_bn(&x, c, false)?,
                Unit::Residual { c1, c2, down } => {
                    let y = conv_bn(&x, c1, true)?;
                    let y = conv_bn(&y, c2, false)?;
                    let sc = match down {
                        Some(d) => conv_bn(&x, d, false)?,
                        None => x.clone(),
                    };
                    (y + sc)?.relu()?
                }
                Unit::MbConv { .. } => candle_core::bail!("MBConv blocks have no training path"),
            };
        }
        super::moco::pool_trainable(&x, self.topo.pool)
    }

    /// The frozen, inference-ready encoder of the current weights.
    pub fn encoder(&self) -> Encoder {
        Encoder::from_params(self.arch, self.topo.clone(), self.params.clone())
    }
}

/// The convs of each unit, the stem first.
fn unit_convs(topo: &Topology) -> Vec<Vec<&ConvDesc>> {
    let mut out = vec![vec![&topo.stem]];
    for u in &topo.units {
        out.push(match u {
            Unit::Plain(c) | Unit::Linear(c) => vec![c],
            Unit::Residual { c1, c2, down } => {
                let mut v = vec![c1, c2];
                v.extend(down.as_ref());
                v
            }
            Unit::MbConv {
                expand,
                depthwise,
                project,
                ..
            } => {
                let mut v: Vec<&ConvDesc> = expand.iter().collect();
                v.extend([depthwise, project]);
                v
            }
        });
    }
    out
}

#[cfg(test)]
mod tests {
    use super::super::arch::Layers;
    use super::*;

    fn frames(n: usize, h: usize, w: usize) -> Vec<u8> {
        (0..n * h * w * 3)
            .map(|i| ((i * 37 + i / 7) % 251) as u8)
            .collect()
    }

    /// Before any step the trainable copy embeds as the frozen encoder does, for every architecture and any
    /// choice of trained units: what the policy learns to read is what the evaluation's encoder gives.
    #[test]
    fn the_trainable_copy_embeds_as_the_frozen_encoder() {
        for arch in [Arch::Small, Arch::Keypoints, Arch::Resnet18] {
            let e = Encoder::random(arch, 7);
            let (n, h, w) = (3, 64, 64);
            let f = frames(n, h, w);
            let mut want = vec![0f32; n * e.dim()];
            e.embed(&f, n, h, w, &mut want).unwrap();
            for last in [None, Some(1)] {
                let t = TunableEncoder::new(&e, last).unwrap();
                let x = frames_tensor(&f, n, h, w).unwrap();
                let vars: Vec<Var> = t
                    .trained_values()
                    .iter()
                    .zip(t.trained_shapes())
                    .map(|(v, s)| Var::from_slice(v, s.as_slice(), &Device::Cpu).unwrap())
                    .collect();
                let got = t.forward(&vars, &x).unwrap();
                let got: Vec<f32> = got.flatten_all().unwrap().to_vec1().unwrap();
                let scale = want.iter().fold(0f32, |m, v| m.max(v.abs())).max(1e-6);
                for (i, (a, b)) in got.iter().zip(&want).enumerate() {
                    assert!((a - b).abs() < 1e-3 * scale, "{arch} value {i}: {a} vs {b}");
                }
                // and its frozen form is the start
                assert_eq!(t.encoder().weights_hash(), e.weights_hash());
            }
        }
    }

    #[test]
    fn every_architecture_has_the_units_the_vocabulary_counts() {
        for arch in Arch::ALL {
            assert_eq!(unit_convs(&arch.topology()).len(), arch.units(), "{arch}");
        }
    }

    #[test]
    fn only_the_last_units_train_and_a_bad_count_is_refused() {
        let e = Encoder::random(Arch::Small, 1);
        let all = TunableEncoder::new(&e, None).unwrap();
        let last = TunableEncoder::new(&e, Some(1)).unwrap();
        // the small encoder: a stem and three stages, each a conv, a scale and a shift
        assert_eq!(all.trained.len(), 4 * 3);
        assert_eq!(last.trained.len(), 3);
        assert!(
            last.trained
                .iter()
                .all(|&i| all.topo.spec[i].0.starts_with("stage3"))
        );
        let err = TunableEncoder::new(&e, Some(5)).err().unwrap().to_string();
        assert!(
            err.contains("last_units = 5") && err.contains("4 units"),
            "{err}"
        );
    }
}
