//! The trained network: the MLP over normalised features, log sigma, its metadata, and its safetensors form.

use super::{POLICY_FORMAT, terr};
use crate::error::ModelError;
use candle_core::{Device, Tensor};
use safetensors::tensor::{Dtype, TensorView};
use std::collections::BTreeMap;
use std::collections::HashMap;

/// The trained policy: the MLP, the feature normalisation and log sigma, plus metadata (variant, encoder, ...).
#[derive(Clone, Debug)]
pub struct BcPolicy {
    /// (weight [in, out], bias [out]) per layer.
    pub(super) layers: Vec<(Tensor, Tensor)>,
    pub(super) x_mean: Vec<f32>,
    pub(super) x_std: Vec<f32>,
    pub(super) log_sigma: Vec<f32>,
    pub(super) meta: BTreeMap<String, String>,
}

pub(super) fn forward(layers: &[(Tensor, Tensor)], x: &Tensor) -> candle_core::Result<Tensor> {
    let mut h = x.clone();
    for (i, (w, b)) in layers.iter().enumerate() {
        h = h.matmul(w)?.broadcast_add(b)?;
        if i + 1 < layers.len() {
            h = h.relu()?;
        }
    }
    Ok(h)
}

/// [`forward`] for training: each bias enters as the product of a column of ones and the bias as one row, the
/// same sum, so its gradient is one matrix product (ones^T G) where candle's broadcast would reduce the batch
/// dimension with a strided sum (a tenth of a step's time at the Sim-10 sizes).
pub(super) fn forward_train(
    layers: &[(Tensor, Tensor)],
    x: &Tensor,
    ones: &Tensor,
) -> candle_core::Result<Tensor> {
    let mut h = x.clone();
    for (i, (w, b)) in layers.iter().enumerate() {
        let row = b.reshape((1, b.elem_count()))?;
        h = (h.matmul(w)? + ones.matmul(&row)?)?;
        if i + 1 < layers.len() {
            h = h.relu()?;
        }
    }
    Ok(h)
}

impl BcPolicy {
    pub fn in_dim(&self) -> usize {
        self.x_mean.len()
    }
    pub fn act_dim(&self) -> usize {
        self.log_sigma.len()
    }
    pub fn log_sigma(&self) -> &[f32] {
        &self.log_sigma
    }
    pub fn meta(&self) -> &BTreeMap<String, String> {
        &self.meta
    }
    /// Sets one metadata entry (written into the checkpoint).
    pub fn set_meta(&mut self, key: &str, value: &str) {
        self.meta.insert(key.to_string(), value.to_string());
    }

    /// The Gaussian's mean for `n` feature rows, clamped to the action range [-1, 1].
    pub fn act(&self, x: &[f32], n: usize) -> Result<Vec<f32>, ModelError> {
        let d = self.in_dim();
        if x.len() != n * d {
            return Err(ModelError::Train(format!(
                "policy input: {} values for {n} rows of {d}",
                x.len()
            )));
        }
        let mut xs = x.to_vec();
        for r in xs.chunks_exact_mut(d) {
            for ((v, m), s) in r.iter_mut().zip(&self.x_mean).zip(&self.x_std) {
                *v = (*v - m) / s;
            }
        }
        let t = Tensor::from_vec(xs, (n, d), &Device::Cpu).map_err(terr)?;
        let out = forward(&self.layers, &t)
            .and_then(|o| o.clamp(-1f32, 1f32))
            .and_then(|o| o.flatten_all())
            .and_then(|o| o.to_vec1::<f32>())
            .map_err(terr)?;
        Ok(out)
    }

    pub fn to_safetensors(&self) -> Result<Vec<u8>, ModelError> {
        let mut owned: Vec<(String, Vec<usize>, Vec<u8>)> = Vec::new();
        let bytes = |v: &[f32]| -> Vec<u8> { v.iter().flat_map(|x| x.to_le_bytes()).collect() };
        for (i, (w, b)) in self.layers.iter().enumerate() {
            let wv = w
                .flatten_all()
                .and_then(|t| t.to_vec1::<f32>())
                .map_err(terr)?;
            let bv = b.to_vec1::<f32>().map_err(terr)?;
            owned.push((format!("layers.{i}.weight"), w.dims().to_vec(), bytes(&wv)));
            owned.push((format!("layers.{i}.bias"), vec![bv.len()], bytes(&bv)));
        }
        owned.push((
            "x_mean".into(),
            vec![self.x_mean.len()],
            bytes(&self.x_mean),
        ));
        owned.push(("x_std".into(), vec![self.x_std.len()], bytes(&self.x_std)));
        owned.push((
            "log_sigma".into(),
            vec![self.log_sigma.len()],
            bytes(&self.log_sigma),
        ));
        let views: Vec<(String, TensorView)> = owned
            .iter()
            .map(|(n, s, b)| TensorView::new(Dtype::F32, s.clone(), b).map(|v| (n.clone(), v)))
            .collect::<Result<_, _>>()
            .map_err(terr)?;
        let mut meta: HashMap<String, String> = self.meta.clone().into_iter().collect();
        meta.insert("format".into(), POLICY_FORMAT.into());
        meta.insert("layers".into(), self.layers.len().to_string());
        cacti_core::formats::safetensors_bytes(views, meta).map_err(terr)
    }

    pub fn from_safetensors(bytes: &[u8]) -> Result<BcPolicy, ModelError> {
        let werr = |m: String| ModelError::Weights(m);
        let (_, header) = safetensors::SafeTensors::read_metadata(bytes)
            .map_err(|e| werr(format!("not a safetensors file: {e}")))?;
        let meta: BTreeMap<String, String> = header
            .metadata()
            .clone()
            .unwrap_or_default()
            .into_iter()
            .collect();
        if meta.get("format").map(String::as_str) != Some(POLICY_FORMAT) {
            return Err(werr(format!(
                "not a BC policy (metadata `format` is {:?}, expected {POLICY_FORMAT})",
                meta.get("format")
            )));
        }
        let st = safetensors::SafeTensors::deserialize(bytes)
            .map_err(|e| werr(format!("not a safetensors file: {e}")))?;
        let read = |name: &str| -> Result<(Vec<usize>, Vec<f32>), ModelError> {
            let t = st
                .tensor(name)
                .map_err(|_| werr(format!("tensor `{name}` is missing")))?;
            if t.dtype() != Dtype::F32 {
                return Err(werr(format!(
                    "tensor `{name}`: dtype {:?}, expected F32",
                    t.dtype()
                )));
            }
            let v = t
                .data()
                .chunks_exact(4)
                .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
                .collect();
            Ok((t.shape().to_vec(), v))
        };
        let n: usize = meta
            .get("layers")
            .and_then(|s| s.parse().ok())
            .filter(|&n| n > 0 && n < 64)
            .ok_or_else(|| werr("metadata `layers` is missing or not a small number".into()))?;
        let mut layers = Vec::with_capacity(n);
        let mut prev: Option<usize> = None;
        for i in 0..n {
            let (ws, wv) = read(&format!("layers.{i}.weight"))?;
            let (bs, bv) = read(&format!("layers.{i}.bias"))?;
            if ws.len() != 2 || bs != [ws[1]] || prev.is_some_and(|p| p != ws[0]) {
                return Err(werr(format!(
                    "tensor `layers.{i}.weight` has shape {ws:?} (bias {bs:?}): layers do not chain"
                )));
            }
            prev = Some(ws[1]);
            let w = Tensor::from_vec(wv, (ws[0], ws[1]), &Device::Cpu).map_err(terr)?;
            let b = Tensor::from_vec(bv, ws[1], &Device::Cpu).map_err(terr)?;
            layers.push((w, b));
        }
        let (_, x_mean) = read("x_mean")?;
        let (_, x_std) = read("x_std")?;
        let (_, log_sigma) = read("log_sigma")?;
        let in_dim = layers[0].0.dims()[0];
        if x_mean.len() != in_dim || x_std.len() != in_dim || Some(log_sigma.len()) != prev {
            return Err(werr(format!(
                "`x_mean`/`x_std`/`log_sigma` sizes {}/{}/{} do not fit layers of {in_dim} -> {:?}",
                x_mean.len(),
                x_std.len(),
                log_sigma.len(),
                prev
            )));
        }
        let mut meta = meta;
        meta.remove("format");
        meta.remove("layers");
        Ok(BcPolicy {
            layers,
            x_mean,
            x_std,
            log_sigma,
            meta,
        })
    }
}
