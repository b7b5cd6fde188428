//! `coordinator preview`: a PNG contact sheet of rendered frames for one (task, layout) of a finished campaign,
//! read back from a `render` job's shard (downloaded and hash-checked like any artifact).

use crate::client::control::{CliError, Control};
use cacti_core::formats::{Tensors, decompress};
use cacti_proto::v1 as pb;
use std::path::Path;

pub struct PreviewArgs {
    pub campaign: String,
    pub task: Option<String>,
    pub layout: Option<u64>,
    pub out: std::path::PathBuf,
    pub episodes: usize,
    pub every: usize,
}

pub async fn preview(c: &mut Control, a: PreviewArgs) -> Result<(), CliError> {
    if a.episodes == 0 || a.every == 0 {
        return Err(CliError::bad_input(
            "--episodes and --every must be at least 1",
        ));
    }
    let jobs = c
        .list_jobs(pb::ListJobsRequest {
            campaign_id: a.campaign.clone(),
            kind: "render".into(),
            state: "succeeded".into(),
            limit: 10_000,
            ..Default::default()
        })
        .await?
        .into_inner()
        .jobs;
    let job = jobs
        .iter()
        .filter(|j| {
            let p: serde_json::Value = serde_json::from_str(&j.params_json).unwrap_or_default();
            a.task.as_deref().is_none_or(|t| p["task"] == t) && a.layout.is_none_or(|l| p["layout_seed"] == l)
        })
        .min_by_key(|j| {
            let p: serde_json::Value = serde_json::from_str(&j.params_json).unwrap_or_default();
            p["shard"].as_u64().unwrap_or(0)
        })
        .ok_or_else(|| CliError::failed("no finished render job matches: is the campaign's augment stage done? (check --task / --layout)"))?;
    let shard = job
        .artifacts
        .iter()
        .find(|x| x.name == "shard")
        .ok_or_else(|| CliError::failed(format!("render job {} has no shard artifact", job.id)))?;
    let cache = std::env::temp_dir().join("cacti-preview-cache");
    let store = cacti_proto::artifacts::Artifacts::new(cache)
        .map_err(|e| CliError::failed(e.to_string()))?;
    let file = store
        .get(shard)
        .await
        .map_err(|e| CliError::failed(e.to_string()))?;
    let bytes = std::fs::read(&file.path).map_err(|e| CliError::failed(e.to_string()))?;
    let (w, h) = contact_sheet(&bytes, a.episodes, a.every, &a.out)?;
    let p: serde_json::Value = serde_json::from_str(&job.params_json).unwrap_or_default();
    println!(
        "{}: {w}x{h} contact sheet of task {} layout {} (shard {}, job {})",
        a.out.display(),
        p["task"],
        p["layout_seed"],
        p["shard"],
        job.id
    );
    Ok(())
}

/// Lays out frames: one row per (episode, camera), one column every `every` steps. Returns the sheet's size.
pub fn contact_sheet(
    shard: &[u8],
    episodes: usize,
    every: usize,
    out: &Path,
) -> Result<(u32, u32), CliError> {
    let bad = |m: String| CliError::failed(format!("shard: {m}"));
    // shards are zstd-compressed safetensors unless the campaign set `zstd_level = 0`
    let plain = decompress(shard).map_err(|e| bad(e.to_string()))?;
    let st = Tensors::parse(&plain).map_err(|e| bad(e.to_string()))?;
    let (shape, data) = st.u8("images").map_err(|e| bad(e.to_string()))?;
    let (_, ep) = st.u32("episode").map_err(|e| bad(e.to_string()))?;
    let [steps, cams, fh, fw, 3] = shape[..] else {
        return Err(bad(format!("images has shape {shape:?}")));
    };
    let n_eps = ep
        .iter()
        .copied()
        .max()
        .map(|m| m as usize + 1)
        .unwrap_or(0)
        .min(episodes);
    let per_ep = if n_eps > 0 {
        ep.iter().filter(|&&e| e == 0).count()
    } else {
        0
    };
    let cols = per_ep.div_ceil(every).max(1);
    let rows = (n_eps * cams).max(1);
    let pad = 2usize;
    let (sw, sh) = (cols * (fw + pad) + pad, rows * (fh + pad) + pad);
    let mut sheet = vec![255u8; sw * sh * 3];
    for e in 0..n_eps {
        let first = ep.iter().position(|&x| x as usize == e).unwrap_or(0);
        for (col, step) in (0..per_ep).step_by(every).enumerate() {
            let s = first + step;
            if s >= steps {
                break;
            }
            for cam in 0..cams {
                let row = e * cams + cam;
                let src = ((s * cams + cam) * fh * fw) * 3;
                for y in 0..fh {
                    let dst = ((pad + row * (fh + pad) + y) * sw + pad + col * (fw + pad)) * 3;
                    sheet[dst..dst + fw * 3]
                        .copy_from_slice(&data[src + y * fw * 3..src + (y + 1) * fw * 3]);
                }
            }
        }
    }
    let f = std::fs::File::create(out)
        .map_err(|e| CliError::failed(format!("{}: {e}", out.display())))?;
    let mut enc = png::Encoder::new(std::io::BufWriter::new(f), sw as u32, sh as u32);
    enc.set_color(png::ColorType::Rgb);
    enc.set_depth(png::BitDepth::Eight);
    let mut writer = enc
        .write_header()
        .map_err(|e| CliError::failed(e.to_string()))?;
    writer
        .write_image_data(&sheet)
        .map_err(|e| CliError::failed(e.to_string()))?;
    Ok((sw as u32, sh as u32))
}
