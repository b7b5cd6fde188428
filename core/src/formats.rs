//! Artifact file formats that the data plane writes and both planes read: stage-2 episode shards, stage-3
//! embedding shards. A file is a safetensors buffer, stored either plain or as one zstd frame (readers tell the
//! two apart by the zstd magic number; `zstd -d` gives the safetensors file back). This module owns the
//! container (compression, typed tensor reads with errors naming the tensor); the writers own the content.

use safetensors::SafeTensors;
use safetensors::tensor::Dtype;
use std::borrow::Cow;
use std::collections::HashMap;

/// The stage-2 shard layout, also written into each shard's metadata as `format`.
pub const SHARD_FORMAT: &str = "cacti-shard-v1: images u8 [steps, cameras, height, width, 3]; states f32 [steps, obs]; \
actions f32 [steps, act] (expert, clean); executed f32 [steps, act] (with noise); solved u8 [steps]; \
episode u32 [steps]; context f32 [episodes, 44]; seeds u64 [episodes, 3] (episode, visual, semantic); \
optional (look pairs): images_alt u8 [pairs, cameras, height, width, 3], the steps alt_steps u32 [pairs] rendered again \
under a second random look. With look_change = step, step t of an episode is seen under VisualParams::random(mix(visual_seed, t)) \
instead of the episode's one look VisualParams::random(visual_seed)";

/// The stage-3 embedding shard layout: the episode shard with `images` replaced by `embeddings`.
pub const EMBED_FORMAT: &str = "cacti-embed-v1: embeddings f32|f16 [steps, cameras, dim]; states f32 [steps, obs]; \
actions f32 [steps, act]; executed f32 [steps, act]; solved u8 [steps]; episode u32 [steps]; \
context f32 [episodes, 44]; seeds u64 [episodes, 3]";

#[derive(Debug, thiserror::Error)]
pub enum FormatError {
    #[error("zstd: {0}")]
    Zstd(String),
    #[error("not a safetensors file: {0}")]
    Safetensors(String),
    #[error("tensor `{name}`: {detail}")]
    Tensor { name: String, detail: String },
}

fn tensor_err(name: &str, detail: impl Into<String>) -> FormatError {
    FormatError::Tensor {
        name: name.to_string(),
        detail: detail.into(),
    }
}

/// Whether a stored file is a zstd frame.
pub fn is_zstd(file: &[u8]) -> bool {
    file.starts_with(&zstd::zstd_safe::MAGICNUMBER.to_le_bytes())
}

/// The plain safetensors bytes of a stored file.
pub fn decompress(file: &[u8]) -> Result<Cow<'_, [u8]>, FormatError> {
    if is_zstd(file) {
        zstd::decode_all(file)
            .map(Cow::Owned)
            .map_err(|e| FormatError::Zstd(e.to_string()))
    } else {
        Ok(Cow::Borrowed(file))
    }
}

/// A safetensors buffer of `tensors` with `meta` as its `__metadata__`, written so that one content gives one byte
/// string: `safetensors::serialize` takes the metadata as a `HashMap` and writes its keys in that map's random
/// order, so two writes of the same policy or shard differ in their header. Here the tensors are laid out as the
/// crate lays them out (by alignment, then name) and the metadata keys are written sorted.
pub fn safetensors_bytes<S, V, I, K, M>(tensors: I, meta: M) -> Result<Vec<u8>, FormatError>
where
    S: AsRef<str> + Ord + std::fmt::Display,
    V: safetensors::View,
    I: IntoIterator<Item = (S, V)>,
    K: Into<String>,
    M: IntoIterator<Item = (K, String)>,
{
    let serr = |e: &dyn std::fmt::Display| FormatError::Safetensors(e.to_string());
    let plain = safetensors::serialize(tensors, None).map_err(|e| serr(&e))?;
    let meta: std::collections::BTreeMap<String, String> =
        meta.into_iter().map(|(k, v)| (k.into(), v)).collect();
    if meta.is_empty() {
        return Ok(plain);
    }
    let n = u64::from_le_bytes(
        plain[..8]
            .try_into()
            .expect("a safetensors buffer starts with its header size"),
    );
    let body = 8 + n as usize;
    // the crate's own header, `{"name":{...},...}` padded with spaces, with `__metadata__` spliced in first, as the
    // crate writes it
    let header = std::str::from_utf8(&plain[8..body])
        .map_err(|e| serr(&e))?
        .trim_end();
    let entries = header
        .strip_prefix('{')
        .ok_or_else(|| serr(&"the header is not a JSON object"))?;
    let meta = serde_json::to_string(&meta).map_err(|e| serr(&e))?;
    let comma = if entries.starts_with('}') { "" } else { "," };
    let mut json = format!("{{\"__metadata__\":{meta}{comma}{entries}");
    // the header is padded with spaces to a multiple of 8 bytes, so the data stays aligned
    while json.len() % 8 != 0 {
        json.push(' ');
    }
    let mut out = Vec::with_capacity(8 + json.len() + plain.len() - body);
    out.extend_from_slice(&(json.len() as u64).to_le_bytes());
    out.extend_from_slice(json.as_bytes());
    out.extend_from_slice(&plain[body..]);
    Ok(out)
}

/// A file as stored: `plain` compressed at `level` (0: as is).
pub fn compress(plain: Vec<u8>, level: i32) -> Result<Vec<u8>, FormatError> {
    if level == 0 {
        return Ok(plain);
    }
    zstd::bulk::compress(&plain, level).map_err(|e| FormatError::Zstd(e.to_string()))
}

/// Typed reads of a safetensors buffer; every error names the tensor.
pub struct Tensors<'a> {
    st: SafeTensors<'a>,
    metadata: HashMap<String, String>,
}

impl<'a> Tensors<'a> {
    pub fn parse(plain: &'a [u8]) -> Result<Tensors<'a>, FormatError> {
        let (_, meta) = SafeTensors::read_metadata(plain)
            .map_err(|e| FormatError::Safetensors(e.to_string()))?;
        let metadata = meta.metadata().clone().unwrap_or_default();
        let st =
            SafeTensors::deserialize(plain).map_err(|e| FormatError::Safetensors(e.to_string()))?;
        Ok(Tensors { st, metadata })
    }

    pub fn metadata(&self) -> &HashMap<String, String> {
        &self.metadata
    }

    pub fn names(&self) -> Vec<String> {
        let mut v: Vec<String> = self.st.names().into_iter().map(str::to_string).collect();
        v.sort();
        v
    }

    pub fn has(&self, name: &str) -> bool {
        self.st.tensor(name).is_ok()
    }

    /// The shape and raw little-endian bytes of a tensor, checked against a dtype.
    pub fn raw(&self, name: &str, dtype: Dtype) -> Result<(Vec<usize>, &'a [u8]), FormatError> {
        let t = self
            .st
            .tensor(name)
            .map_err(|_| tensor_err(name, "missing"))?;
        if t.dtype() != dtype {
            return Err(tensor_err(
                name,
                format!("dtype {:?}, expected {:?}", t.dtype(), dtype),
            ));
        }
        Ok((t.shape().to_vec(), t.data()))
    }

    pub fn shape(&self, name: &str) -> Result<Vec<usize>, FormatError> {
        self.st
            .tensor(name)
            .map(|t| t.shape().to_vec())
            .map_err(|_| tensor_err(name, "missing"))
    }

    pub fn u8(&self, name: &str) -> Result<(Vec<usize>, &'a [u8]), FormatError> {
        self.raw(name, Dtype::U8)
    }

    /// An f32 tensor; f16 and bf16 tensors are widened.
    pub fn f32(&self, name: &str) -> Result<(Vec<usize>, Vec<f32>), FormatError> {
        let t = self
            .st
            .tensor(name)
            .map_err(|_| tensor_err(name, "missing"))?;
        let d = t.data();
        let v = match t.dtype() {
            Dtype::F32 => d
                .chunks_exact(4)
                .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
                .collect(),
            Dtype::F16 => d
                .chunks_exact(2)
                .map(|c| half::f16::from_le_bytes([c[0], c[1]]).to_f32())
                .collect(),
            Dtype::BF16 => d
                .chunks_exact(2)
                .map(|c| half::bf16::from_le_bytes([c[0], c[1]]).to_f32())
                .collect(),
            other => {
                return Err(tensor_err(
                    name,
                    format!("dtype {other:?}, expected a float"),
                ));
            }
        };
        Ok((t.shape().to_vec(), v))
    }

    pub fn u32(&self, name: &str) -> Result<(Vec<usize>, Vec<u32>), FormatError> {
        let (s, d) = self.raw(name, Dtype::U32)?;
        let v = d
            .chunks_exact(4)
            .map(|c| u32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect();
        Ok((s, v))
    }

    pub fn u64(&self, name: &str) -> Result<(Vec<usize>, Vec<u64>), FormatError> {
        let (s, d) = self.raw(name, Dtype::U64)?;
        let v = d
            .chunks_exact(8)
            .map(|c| u64::from_le_bytes(c.try_into().unwrap_or([0; 8])))
            .collect();
        Ok((s, v))
    }
}

/// Little-endian bytes of f32 values (for writing tensors).
pub fn f32_bytes(v: &[f32]) -> Vec<u8> {
    v.iter().flat_map(|x| x.to_le_bytes()).collect()
}

/// Little-endian bytes of f32 values narrowed to f16.
pub fn f16_bytes(v: &[f32]) -> Vec<u8> {
    v.iter()
        .flat_map(|&x| half::f16::from_f32(x).to_le_bytes())
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use safetensors::tensor::TensorView;

    /// The same tensors and metadata give the same bytes whatever order the metadata map holds its keys in, and
    /// safetensors reads them back.
    #[test]
    fn one_content_gives_one_byte_string() {
        let (a, b) = (f32_bytes(&[1.0, 2.0]), f16_bytes(&[3.0; 3]));
        let keys: Vec<(String, String)> = (0..12)
            .map(|i| (format!("k{i}"), format!("v{i}")))
            .collect();
        let write = |keys: Vec<(String, String)>| {
            let views = vec![
                ("b", TensorView::new(Dtype::F16, vec![3], &b).unwrap()),
                ("a", TensorView::new(Dtype::F32, vec![2], &a).unwrap()),
            ];
            safetensors_bytes(views, keys.into_iter().collect::<HashMap<_, _>>()).unwrap()
        };
        let first = write(keys.clone());
        for _ in 0..8 {
            assert_eq!(write(keys.iter().rev().cloned().collect()), first);
        }
        let n = u64::from_le_bytes(first[..8].try_into().unwrap()) as usize;
        assert_eq!(n % 8, 0, "the data starts 8-aligned");
        let st = safetensors::SafeTensors::deserialize(&first).unwrap();
        assert_eq!(st.tensor("a").unwrap().data(), &a[..]);
        assert_eq!(st.tensor("b").unwrap().data(), &b[..]);
        let t = Tensors::parse(&first).unwrap();
        assert_eq!(t.metadata().len(), 12);
        assert_eq!(t.metadata()["k7"], "v7");
        // metadata and no tensors: still a file safetensors reads
        let empty: Vec<(&str, TensorView)> = Vec::new();
        let only_meta = safetensors_bytes(empty, [("k".to_string(), "v".to_string())]).unwrap();
        assert_eq!(Tensors::parse(&only_meta).unwrap().metadata()["k"], "v");
        // no metadata: exactly what safetensors writes
        let views = vec![("a", TensorView::new(Dtype::F32, vec![2], &a).unwrap())];
        let plain = safetensors::serialize(views.clone(), None).unwrap();
        assert_eq!(
            safetensors_bytes(views, Vec::<(String, String)>::new()).unwrap(),
            plain
        );
    }

    #[test]
    fn roundtrip_plain_and_zstd_with_named_errors() {
        let a = f32_bytes(&[1.0, 2.5, -3.0]);
        let h = f16_bytes(&[0.5, 1.0]);
        let plain = safetensors::serialize(
            vec![
                ("a", TensorView::new(Dtype::F32, vec![3], &a).unwrap()),
                ("h", TensorView::new(Dtype::F16, vec![2], &h).unwrap()),
            ],
            Some(HashMap::from([("format".to_string(), "x".to_string())])),
        )
        .unwrap();
        for level in [0, 3] {
            let stored = compress(plain.clone(), level).unwrap();
            assert_eq!(is_zstd(&stored), level != 0);
            let bytes = decompress(&stored).unwrap();
            let t = Tensors::parse(&bytes).unwrap();
            assert_eq!(t.f32("a").unwrap().1, vec![1.0, 2.5, -3.0]);
            assert_eq!(t.f32("h").unwrap().1, vec![0.5, 1.0]);
            assert_eq!(t.metadata()["format"], "x");
            let e = t.u32("a").unwrap_err().to_string();
            assert!(e.contains("`a`") && e.contains("dtype"), "{e}");
            let e = t.f32("nope").unwrap_err().to_string();
            assert!(e.contains("`nope`") && e.contains("missing"), "{e}");
        }
    }
}
