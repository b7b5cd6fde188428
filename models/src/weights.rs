//! Policy weights as safetensors bytes: one F64 tensor per layer weight and bias, the log std
//! and the observation normalisation, plus metadata (format, layer sizes, activation, floor).

use crate::error::ModelError;
use crate::mlp::{Activation, Mlp};
use crate::policy::Policy;
use safetensors::{Dtype, SafeTensors, tensor::TensorView};
use std::collections::HashMap;

const FORMAT: &str = "cacti-gaussian-mlp-v1";

fn bytes_of(v: &[f64]) -> Vec<u8> {
    v.iter().flat_map(|x| x.to_le_bytes()).collect()
}

fn werr<E: std::fmt::Display>(e: E) -> ModelError {
    ModelError::Weights(e.to_string())
}

/// Serialize a policy to safetensors bytes.
pub fn save_policy(p: &Policy) -> Result<Vec<u8>, ModelError> {
    let sizes = p.mlp.sizes();
    let mut owned: Vec<(String, Vec<usize>, Vec<u8>)> = Vec::new();
    for l in 0..p.mlp.layer_count() {
        let (i, o) = (sizes[l], sizes[l + 1]);
        let off = p.mlp.layer_offset(l);
        owned.push((
            format!("mlp.{l}.weight"),
            vec![o, i],
            bytes_of(&p.mlp.params[off..off + o * i]),
        ));
        owned.push((
            format!("mlp.{l}.bias"),
            vec![o],
            bytes_of(&p.mlp.params[off + o * i..off + o * i + o]),
        ));
    }
    owned.push((
        "log_std".into(),
        vec![p.log_std.len()],
        bytes_of(&p.log_std),
    ));
    owned.push((
        "in_shift".into(),
        vec![p.in_shift.len()],
        bytes_of(&p.in_shift),
    ));
    owned.push((
        "in_scale".into(),
        vec![p.in_scale.len()],
        bytes_of(&p.in_scale),
    ));
    let views: Vec<(String, TensorView<'_>)> = owned
        .iter()
        .map(|(n, s, b)| {
            Ok((
                n.clone(),
                TensorView::new(Dtype::F64, s.clone(), b).map_err(werr)?,
            ))
        })
        .collect::<Result<_, ModelError>>()?;
    let mut meta = HashMap::new();
    meta.insert("format".to_string(), FORMAT.to_string());
    meta.insert(
        "sizes".to_string(),
        sizes
            .iter()
            .map(|s| s.to_string())
            .collect::<Vec<_>>()
            .join(","),
    );
    meta.insert(
        "activation".to_string(),
        match p.mlp.activation() {
            Activation::Tanh => "tanh",
            Activation::Relu => "relu",
        }
        .to_string(),
    );
    meta.insert("min_log_std".to_string(), format!("{:?}", p.min_log_std));
    cacti_core::formats::safetensors_bytes(views, meta).map_err(werr)
}

fn read_f64(st: &SafeTensors<'_>, name: &str, len: usize) -> Result<Vec<f64>, ModelError> {
    let t = st.tensor(name).map_err(werr)?;
    if t.dtype() != Dtype::F64 {
        return Err(ModelError::Weights(format!(
            "{name} is {:?}, expected F64",
            t.dtype()
        )));
    }
    let v: Vec<f64> = t
        .data()
        .chunks_exact(8)
        .map(|c| f64::from_le_bytes(c.try_into().expect("8 bytes")))
        .collect();
    if v.len() != len {
        return Err(ModelError::Weights(format!(
            "{name} has {} values, expected {len}",
            v.len()
        )));
    }
    Ok(v)
}

/// Load a policy saved by [`save_policy`].
pub fn load_policy(bytes: &[u8]) -> Result<Policy, ModelError> {
    let (_, meta) = SafeTensors::read_metadata(bytes).map_err(werr)?;
    let st = SafeTensors::deserialize(bytes).map_err(werr)?;
    let info = meta
        .metadata()
        .clone()
        .ok_or_else(|| ModelError::Weights("no metadata".into()))?;
    let get = |k: &str| {
        info.get(k)
            .cloned()
            .ok_or_else(|| ModelError::Weights(format!("metadata lacks `{k}`")))
    };
    if get("format")? != FORMAT {
        return Err(ModelError::Weights(format!("format is not {FORMAT}")));
    }
    let sizes: Vec<usize> = get("sizes")?
        .split(',')
        .map(|s| s.parse::<usize>().map_err(werr))
        .collect::<Result<_, _>>()?;
    if sizes.len() < 2 {
        return Err(ModelError::Weights("fewer than two layer sizes".into()));
    }
    let act = match get("activation")?.as_str() {
        "tanh" => Activation::Tanh,
        "relu" => Activation::Relu,
        other => return Err(ModelError::Weights(format!("unknown activation {other}"))),
    };
    let min_log_std: f64 = get("min_log_std")?.parse().map_err(werr)?;
    let mut params = Vec::new();
    for l in 0..sizes.len() - 1 {
        let (i, o) = (sizes[l], sizes[l + 1]);
        params.extend(read_f64(&st, &format!("mlp.{l}.weight"), o * i)?);
        params.extend(read_f64(&st, &format!("mlp.{l}.bias"), o)?);
    }
    let mlp = Mlp::from_params(&sizes, act, params)
        .ok_or_else(|| ModelError::Weights("parameter count mismatch".into()))?;
    let (d, k) = (sizes[0], sizes[sizes.len() - 1]);
    Ok(Policy {
        mlp,
        log_std: read_f64(&st, "log_std", k)?,
        min_log_std,
        in_shift: read_f64(&st, "in_shift", d)?,
        in_scale: read_f64(&st, "in_scale", d)?,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::Rng;

    #[test]
    fn round_trip_is_exact_and_garbage_is_refused() {
        let mut rng = Rng::new(2);
        let mut p = Policy::new(5, 2, &[8, 8], -0.1, -1.0, 0.01, &mut rng);
        p.in_shift = vec![0.5; 5];
        let bytes = save_policy(&p).unwrap();
        let q = load_policy(&bytes).unwrap();
        assert_eq!(p, q);
        assert!(load_policy(&bytes[..bytes.len() / 2]).is_err());
        assert!(load_policy(b"not a safetensors file").is_err());
    }
}
