//! Stage 3's visual encoders: each a name, a fixed output size and a pure function frames -> vectors.
//!
//! - [`Arch::Resnet18`]: torchvision's ResNet-18 (its parameter names, so published weights load by name), 512
//!   dims, no final layer; [`Arch::Small`]: our small fast conv encoder (256 dims); [`Arch::EfficientnetLite0`]:
//!   the ImageNet EfficientNet-Lite0 in `efficientnet-lite-pytorch`'s names (frozen only; depthwise convs on
//!   their own kernel).
//! - [`Encoder::with_readout`]: which unit's map is embedded and how it is pooled (average, 2x2 or 4x4 grid,
//!   spatial softmax).
//! - [`Encoder::random`]: frozen seeded random weights (the `random:<arch>` baseline);
//!   [`Encoder::from_safetensors`]: pretrained weights by name; [`train_moco`]: MoCo v2, in-domain on the
//!   campaign's frames or out-of-domain on the bundled photographs ([`photo_frames`], [`PHOTOS_SOURCE`]).
//! - [`Encoder::embed`]: u8 RGB frames `[n, h, w, 3]` -> `[n, dim]` f32, ImageNet normalisation of 0-255 input,
//!   on our own CPU kernels (batch norm folded, NHWC, im2col + `gemm`, fused bias/residual/ReLU).
//! - [`TunableEncoder`]: a trainable copy (batch norm in eval mode) for fine-tuning through a policy's loss.
//!
//! Training runs on candle with our own trainable batch norm and max pool (candle's ResNet keeps batch norm
//! in eval mode and its max pool has no backward pass).

mod arch;
mod augment;
mod depthwise;
mod folded;
mod infer;
mod moco;
mod photos;
mod tune;

pub use arch::{Arch, Pool, SMALL_CHANNELS};
pub use infer::{MEAN, STD};
pub use moco::{
    FrameSet, MocoConfig, MocoProgress, MocoResult, train_moco, train_moco_from, train_moco_on,
};
pub use photos::{PHOTOS_SOURCE, photo_frames, photo_thumbnails};
pub use tune::{TunableEncoder, frames_tensor};

use crate::error::ModelError;
use arch::{BN_SUFFIXES, Layers, Topology};
use infer::{FNet, SCRATCH};
use rayon::prelude::*;
use safetensors::{Dtype, SafeTensors, tensor::TensorView};
use std::sync::{Arc, OnceLock};

/// Key of the one metadata entry of our checkpoints (value: the architecture's name).
pub const CHECKPOINT_META_KEY: &str = "cacti_encoder";

/// A frozen, inference-ready encoder (batch-norm folded, fast CPU kernels).
#[derive(Clone)]
pub struct Encoder {
    arch: Arch,
    /// the unit read out (1: the stem) and its pool
    layer: usize,
    pool: Pool,
    /// The supervised encoder's head (`d -> d -> k`, ReLU between) applied after pooling: then the encoder
    /// outputs its state estimate (k dims) instead of the pooled features.
    head: Option<Arc<Head>>,
    topo: Arc<Topology>,
    /// unfolded parameters and running statistics, in the topology's spec order
    params: Arc<Vec<Vec<f32>>>,
    net: Arc<FNet>,
    hash: Arc<OnceLock<String>>,
}

impl std::fmt::Debug for Encoder {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Encoder")
            .field("arch", &self.arch)
            .field("tensors", &self.params.len())
            .finish()
    }
}

impl Encoder {
    pub(crate) fn from_params(arch: Arch, topo: Topology, params: Vec<Vec<f32>>) -> Encoder {
        let (layer, pool) = (arch.units(), arch.default_pool());
        let net = FNet::build(&topo, &params, layer, pool, arch.dim());
        Encoder {
            arch,
            layer,
            pool,
            head: None,
            topo: Arc::new(topo),
            params: Arc::new(params),
            net: Arc::new(net),
            hash: Arc::new(OnceLock::new()),
        }
    }

    /// The same weights read out at unit `layer` (1: the stem, [`Arch::units`]: the last) with `pool`. An encoder
    /// with a head (which reads the default readout) keeps only that one.
    pub fn with_readout(mut self, layer: usize, pool: Pool) -> Result<Encoder, ModelError> {
        let Some(dim) = self.arch.readout_dim(layer, pool) else {
            return Err(ModelError::EncoderInput(format!(
                "layer {layer}: {} has units 1 (the stem) to {}",
                self.arch,
                self.arch.units()
            )));
        };
        if (layer, pool) == (self.layer, self.pool) {
            return Ok(self);
        }
        if self.head.is_some() {
            return Err(ModelError::EncoderInput(
                "this encoder outputs its head's state estimate, read off its last unit with its own pool: it \
                 takes no other layer or pool"
                    .into(),
            ));
        }
        self.net = Arc::new(FNet::build(&self.topo, &self.params, layer, pool, dim));
        (self.layer, self.pool) = (layer, pool);
        Ok(self)
    }

    /// Whether it reads out its architecture's last unit with its own pool.
    pub fn default_readout(&self) -> bool {
        (self.layer, self.pool) == (self.arch.units(), self.arch.default_pool())
    }

    /// The same encoder with `head` applied after pooling (its output becomes the head's).
    pub(crate) fn with_head(mut self, head: Head) -> Result<Encoder, ModelError> {
        head.check(self.arch.dim())?;
        self.head = Some(Arc::new(head));
        self.hash = Arc::new(OnceLock::new());
        Ok(self)
    }

    /// The backbone's unfolded parameters and running statistics, in the topology's spec order (a fine-tuning's
    /// start).
    pub(crate) fn backbone_params(&self) -> &[Vec<f32>] {
        &self.params
    }

    /// Frozen seeded random weights (Kaiming-normal convs, identity batch norm); deterministic per seed.
    pub fn random(arch: Arch, seed: u64) -> Encoder {
        let topo = arch.topology();
        let params = topo.random_params(seed);
        Encoder::from_params(arch, topo, params)
    }

    /// Loads a checkpoint by name (resnet18: torchvision's names; `fc.*` and `*.num_batches_tracked` are
    /// allowed and ignored). A missing tensor, an unexpected one, a wrong shape, an unsupported dtype or a
    /// non-finite value is an error naming the tensor. f32, f16, bf16 and f64 are accepted.
    pub fn from_safetensors(arch: Arch, bytes: &[u8]) -> Result<Encoder, ModelError> {
        let st =
            SafeTensors::deserialize(bytes).map_err(|e| ModelError::Checkpoint(e.to_string()))?;
        let topo = arch.topology();
        let index: std::collections::HashMap<&str, usize> = topo
            .spec
            .iter()
            .enumerate()
            .map(|(i, (n, _))| (n.as_str(), i))
            .collect();
        let mut found: Vec<Option<Vec<f32>>> = vec![None; topo.spec.len()];
        let mut names: Vec<String> = st.names().into_iter().map(str::to_string).collect();
        names.sort();
        let mut head: [Option<(Vec<usize>, Vec<f32>)>; 4] = Default::default();
        for name in &names {
            let bad = |problem: String| ModelError::CheckpointTensor {
                tensor: name.clone(),
                problem,
            };
            if let Some(k) = HEAD_NAMES.iter().position(|h| h == name) {
                let view = st.tensor(name).map_err(|e| bad(e.to_string()))?;
                let data = to_f32(view.dtype(), view.data()).map_err(bad)?;
                if let Some(j) = data.iter().position(|v| !v.is_finite()) {
                    return Err(bad(format!("non-finite value at flat index {j}")));
                }
                head[k] = Some((view.shape().to_vec(), data));
                continue;
            }
            let Some(&i) = index.get(name.as_str()) else {
                if allowed_extra(arch, name, &index) {
                    continue;
                }
                return Err(bad(format!(
                    "unexpected tensor for {arch} (no such parameter in the {arch} layout)"
                )));
            };
            let view = st.tensor(name).map_err(|e| bad(e.to_string()))?;
            let want = &topo.spec[i].1;
            if view.shape() != want.as_slice() {
                return Err(bad(format!(
                    "shape {:?}, expected {:?}",
                    view.shape(),
                    want
                )));
            }
            let data = to_f32(view.dtype(), view.data()).map_err(bad)?;
            if let Some(j) = data.iter().position(|v| !v.is_finite()) {
                return Err(bad(format!("non-finite value at flat index {j}")));
            }
            if name.ends_with(".running_var") && data.iter().any(|&v| v < 0.0) {
                return Err(bad("negative running variance".into()));
            }
            found[i] = Some(data);
        }
        let mut params = Vec::with_capacity(found.len());
        for (i, f) in found.into_iter().enumerate() {
            match f {
                Some(d) => params.push(d),
                None => {
                    return Err(ModelError::CheckpointTensor {
                        tensor: topo.spec[i].0.clone(),
                        problem: format!("missing (expected shape {:?})", topo.spec[i].1),
                    });
                }
            }
        }
        let enc = Encoder::from_params(arch, topo, params);
        match head {
            [None, None, None, None] => Ok(enc),
            [Some(w1), Some(b1), Some(w2), Some(b2)] => {
                let k = w2.0.first().copied().unwrap_or(0);
                let h = Head {
                    w1: w1.1,
                    b1: b1.1,
                    w2: w2.1,
                    b2: b2.1,
                    k,
                };
                let got = [&w1.0, &b1.0, &w2.0, &b2.0];
                for (i, want) in Head::shapes(arch.dim(), k).into_iter().enumerate() {
                    let shape = got[i];
                    if *shape != want {
                        return Err(ModelError::CheckpointTensor {
                            tensor: HEAD_NAMES[i].into(),
                            problem: format!("shape {shape:?}, expected {want:?}"),
                        });
                    }
                }
                enc.with_head(h)
            }
            partial => {
                let i = partial.iter().position(Option::is_none).unwrap_or(0);
                Err(ModelError::CheckpointTensor {
                    tensor: HEAD_NAMES[i].into(),
                    problem: "missing (a head needs all four of its tensors)".into(),
                })
            }
        }
    }

    /// The checkpoint: every conv weight and batch-norm tensor (unfolded, with running statistics) as f32,
    /// under the names [`Encoder::from_safetensors`] reads, and one metadata entry naming the architecture.
    pub fn to_safetensors(&self) -> Result<Vec<u8>, ModelError> {
        let bytes: Vec<Vec<u8>> = self
            .params
            .iter()
            .map(|p| p.iter().flat_map(|v| v.to_le_bytes()).collect())
            .collect();
        let head_bytes: Vec<(usize, Vec<usize>, Vec<u8>)> = match &self.head {
            None => Vec::new(),
            Some(h) => Head::shapes(self.arch.dim(), h.k)
                .into_iter()
                .zip([&h.w1, &h.b1, &h.w2, &h.b2])
                .enumerate()
                .map(|(i, (s, v))| (i, s, v.iter().flat_map(|x| x.to_le_bytes()).collect()))
                .collect(),
        };
        let mut views = Vec::with_capacity(bytes.len() + 4);
        for ((name, shape), b) in self.topo.spec.iter().zip(&bytes) {
            let v = TensorView::new(Dtype::F32, shape.clone(), b)
                .map_err(|e| ModelError::Checkpoint(e.to_string()))?;
            views.push((name.clone(), v));
        }
        for (i, shape, b) in &head_bytes {
            let v = TensorView::new(Dtype::F32, shape.clone(), b)
                .map_err(|e| ModelError::Checkpoint(e.to_string()))?;
            views.push((HEAD_NAMES[*i].to_string(), v));
        }
        let meta = std::collections::HashMap::from([(
            CHECKPOINT_META_KEY.to_string(),
            self.arch.name().to_string(),
        )]);
        cacti_core::formats::safetensors_bytes(views, meta)
            .map_err(|e| ModelError::Checkpoint(e.to_string()))
    }

    pub fn arch(&self) -> Arch {
        self.arch
    }

    /// Output size: its readout's, or the head's where the encoder has one.
    pub fn dim(&self) -> usize {
        self.head.as_ref().map_or(self.net.dim, |h| h.k)
    }

    /// Whether the encoder outputs its head's state estimate (a supervised encoder trained with `head_output`).
    pub fn has_head(&self) -> bool {
        self.head.is_some()
    }

    /// sha256 hex of the canonical checkpoint bytes ([`Encoder::to_safetensors`]).
    pub fn weights_hash(&self) -> String {
        self.hash
            .get_or_init(|| {
                use sha2::Digest;
                let bytes = self
                    .to_safetensors()
                    .expect("serializing in-memory f32 tensors cannot fail");
                hex::encode(sha2::Sha256::digest(&bytes))
            })
            .clone()
    }

    /// The unfolded parameters by name (checkpoint order).
    pub fn tensors(&self) -> impl Iterator<Item = (&str, &[usize], &[f32])> {
        self.topo
            .spec
            .iter()
            .zip(self.params.iter())
            .map(|((n, s), p)| (n.as_str(), s.as_slice(), p.as_slice()))
    }

    /// Embeds `n` u8 RGB frames `[n, h, w, 3]` (contiguous) into `out` (`[n, dim]`). Uses all threads of the
    /// current rayon pool: the batch split into groups of frames (one rayon task each), layer by layer over each
    /// group; with fewer frames than threads, one group with every thread inside the products.
    pub fn embed(
        &self,
        frames: &[u8],
        n: usize,
        h: usize,
        w: usize,
        out: &mut [f32],
    ) -> Result<(), ModelError> {
        let min = self.arch.min_input();
        if h < min || w < min {
            return Err(ModelError::EncoderInput(format!(
                "{}x{} frames: {} needs at least {min}x{min}",
                h, w, self.arch
            )));
        }
        let m = self.arch.side_multiple();
        if h % m != 0 || w % m != 0 {
            return Err(ModelError::EncoderInput(format!(
                "{h}x{w} frames: {} needs sides that are multiples of {m}",
                self.arch
            )));
        }
        let fb = h * w * 3;
        if frames.len() != n * fb {
            return Err(ModelError::EncoderInput(format!(
                "{} bytes of frames, expected n*h*w*3 = {n}*{h}*{w}*3 = {}",
                frames.len(),
                n * fb
            )));
        }
        let dim = self.dim();
        if out.len() != n * dim {
            return Err(ModelError::EncoderInput(format!(
                "output of {} floats, expected n*dim = {n}*{dim} = {}",
                out.len(),
                n * dim
            )));
        }
        if let Some(head) = &self.head {
            // the pooled features first, then the head, frame by frame
            let d = self.net.dim;
            let mut feats = vec![0.0f32; n * d];
            self.embed_features(frames, n, h, w, &mut feats);
            out.par_chunks_mut(head.k)
                .zip(feats.par_chunks(d))
                .for_each_init(
                    || vec![0.0f32; d],
                    |hidden, (o, f)| head.apply(f, o, hidden),
                );
            return Ok(());
        }
        self.embed_features(frames, n, h, w, out);
        Ok(())
    }

    /// The backbone's pooled features of checked input into `out` (`[n, readout dim]`).
    fn embed_features(&self, frames: &[u8], n: usize, h: usize, w: usize, out: &mut [f32]) {
        let fb = h * w * 3;
        let dim = self.net.dim;
        let threads = rayon::current_num_threads();
        let net = &*self.net;
        if n == 0 {
            return;
        }
        if n >= threads && threads > 1 {
            // groups of consecutive frames, one rayon task each, single-threaded inside: large enough that the
            // last layers' products have ~256 rows, small enough that the first layers stay near the caches
            let last = (h / 32).max(1) * (w / 32).max(1);
            let g = group_rows(self.arch)
                .div_ceil(last)
                .clamp(1, n.div_ceil(threads));
            frames
                .par_chunks(g * fb)
                .zip(out.par_chunks_mut(g * dim))
                .for_each(|(imgs, o)| {
                    SCRATCH.with(|s| {
                        net.run_group(
                            imgs,
                            imgs.len() / fb,
                            h,
                            w,
                            o,
                            gemm::Parallelism::None,
                            &mut s.borrow_mut(),
                        )
                    })
                });
        } else {
            let par = if threads > 1 {
                gemm::Parallelism::Rayon(threads)
            } else {
                gemm::Parallelism::None
            };
            SCRATCH.with(|s| net.run_group(frames, n, h, w, out, par, &mut s.borrow_mut()));
        }
    }
}

/// Rows the last layer's products should have in a group of frames: ~256 for the plain and residual encoders;
/// EfficientNet-Lite0's 6x-expanded maps are large, so its groups stay small enough for them to stay in cache
/// (`CACTI_ENCODER_GROUP_ROWS` overrides both for measurements).
fn group_rows(arch: Arch) -> usize {
    static V: OnceLock<Option<usize>> = OnceLock::new();
    let over = *V.get_or_init(|| {
        std::env::var("CACTI_ENCODER_GROUP_ROWS")
            .ok()
            .and_then(|v| v.parse().ok())
            .filter(|&v| v > 0)
    });
    over.unwrap_or(match arch {
        Arch::EfficientnetLite0 => 32,
        _ => 256,
    })
}

/// Checkpoint names of the head's tensors (torch's `nn.Sequential(Linear, ReLU, Linear)` layout).
const HEAD_NAMES: [&str; 4] = [
    "head.0.weight",
    "head.0.bias",
    "head.2.weight",
    "head.2.bias",
];

/// A two-layer head on the pooled features: `w2 relu(w1 f + b1) + b2`, `k` outputs.
#[derive(Clone, Debug)]
pub(crate) struct Head {
    pub w1: Vec<f32>,
    pub b1: Vec<f32>,
    pub w2: Vec<f32>,
    pub b2: Vec<f32>,
    pub k: usize,
}

impl Head {
    /// Shapes of its tensors, in [`HEAD_NAMES`] order, for `d` features and `k` outputs.
    fn shapes(d: usize, k: usize) -> [Vec<usize>; 4] {
        [vec![d, d], vec![d], vec![k, d], vec![k]]
    }

    fn check(&self, d: usize) -> Result<(), ModelError> {
        let ok = self.k > 0
            && self.w1.len() == d * d
            && self.b1.len() == d
            && self.w2.len() == self.k * d
            && self.b2.len() == self.k;
        if ok {
            Ok(())
        } else {
            Err(ModelError::Checkpoint(format!(
                "head of {} outputs does not fit {d} features",
                self.k
            )))
        }
    }

    /// One frame's features `f` (d) -> `out` (k); `hidden` (d) is scratch, reused across frames.
    fn apply(&self, f: &[f32], out: &mut [f32], hidden: &mut [f32]) {
        let d = f.len();
        for ((h, row), b) in hidden.iter_mut().zip(self.w1.chunks_exact(d)).zip(&self.b1) {
            *h = (row.iter().zip(f).map(|(a, x)| a * x).sum::<f32>() + b).max(0.0);
        }
        for ((o, row), b) in out.iter_mut().zip(self.w2.chunks_exact(d)).zip(&self.b2) {
            *o = row
                .iter()
                .zip(hidden.iter())
                .map(|(a, x)| a * x)
                .sum::<f32>()
                + b;
        }
    }
}

fn allowed_extra(arch: Arch, name: &str, index: &std::collections::HashMap<&str, usize>) -> bool {
    if let Some(prefix) = name.strip_suffix(".num_batches_tracked") {
        return index.contains_key(format!("{prefix}.{}", BN_SUFFIXES[2]).as_str());
    }
    match arch {
        Arch::Resnet18 => name == "fc.weight" || name == "fc.bias",
        Arch::EfficientnetLite0 => name == "_fc.weight" || name == "_fc.bias",
        Arch::Small | Arch::Keypoints => false,
    }
}

fn to_f32(dtype: Dtype, data: &[u8]) -> Result<Vec<f32>, String> {
    Ok(match dtype {
        Dtype::F32 => data
            .chunks_exact(4)
            .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
            .collect(),
        Dtype::F16 => data
            .chunks_exact(2)
            .map(|b| half::f16::from_le_bytes([b[0], b[1]]).to_f32())
            .collect(),
        Dtype::BF16 => data
            .chunks_exact(2)
            .map(|b| half::bf16::from_le_bytes([b[0], b[1]]).to_f32())
            .collect(),
        Dtype::F64 => data
            .chunks_exact(8)
            .map(|b| f64::from_le_bytes(b.try_into().expect("8 bytes")) as f32)
            .collect(),
        other => {
            return Err(format!(
                "dtype {other:?} not supported (f32, f16, bf16, f64)"
            ));
        }
    })
}
