//! The bundled natural photographs (the out-of-domain pretraining set), compiled into the binary.

use super::augment::random_crop;
use super::moco::FrameSet;
use crate::error::ModelError;
use crate::rng::{Rng, mix};
use std::sync::OnceLock;

/// Where the photographs come from, for reports.
pub const PHOTOS_SOURCE: &str = "scikit-image 0.26.0 (PyPI wheel), skimage/data: astronaut, chelsea, coffee, rocket, \
hubble_deep_field, retina, ihc, camera, brick, grass, gravel, coins, clock_motion, moon (14 photographs, public \
domain / CC0 / no known copyright restrictions, moon under scikit-image's BSD-3-Clause; RGB, grey ones replicated), \
downscaled to 256 px on the long side; see models/data/photos/README.md";

macro_rules! photo {
    ($name:literal) => {
        (
            $name,
            include_bytes!(concat!(
                env!("CARGO_MANIFEST_DIR"),
                "/data/photos/",
                $name,
                ".png"
            ))
            .as_slice(),
        )
    };
}

const PHOTOS: [(&str, &[u8]); 14] = [
    photo!("astronaut"),
    photo!("chelsea"),
    photo!("coffee"),
    photo!("rocket"),
    photo!("hubble_deep_field"),
    photo!("retina"),
    photo!("ihc"),
    photo!("camera"),
    photo!("brick"),
    photo!("grass"),
    photo!("gravel"),
    photo!("coins"),
    photo!("clock_motion"),
    photo!("moon"),
];

/// One decoded photograph: RGB u8 `[h, w, 3]`.
pub(crate) struct Photo {
    pub rgb: Vec<u8>,
    pub h: usize,
    pub w: usize,
}

fn decode(name: &'static str, bytes: &[u8]) -> Result<Photo, ModelError> {
    let err = |e: String| ModelError::Data(format!("photo {name}: {e}"));
    let mut dec = png::Decoder::new(std::io::Cursor::new(bytes));
    dec.set_transformations(png::Transformations::EXPAND | png::Transformations::STRIP_16);
    let mut reader = dec.read_info().map_err(|e| err(e.to_string()))?;
    let size = reader
        .output_buffer_size()
        .ok_or_else(|| err("image too large".into()))?;
    let mut buf = vec![0u8; size];
    let info = reader
        .next_frame(&mut buf)
        .map_err(|e| err(e.to_string()))?;
    let (w, h) = (info.width as usize, info.height as usize);
    let line = info.line_size;
    let rgb = match info.color_type {
        png::ColorType::Rgb => {
            let mut v = Vec::with_capacity(w * h * 3);
            for y in 0..h {
                v.extend_from_slice(&buf[y * line..y * line + w * 3]);
            }
            v
        }
        png::ColorType::Rgba => (0..h)
            .flat_map(|y| {
                buf[y * line..y * line + w * 4]
                    .chunks_exact(4)
                    .flat_map(|p| [p[0], p[1], p[2]])
                    .collect::<Vec<u8>>()
            })
            .collect(),
        png::ColorType::Grayscale => (0..h)
            .flat_map(|y| {
                buf[y * line..y * line + w]
                    .iter()
                    .flat_map(|&g| [g, g, g])
                    .collect::<Vec<u8>>()
            })
            .collect(),
        png::ColorType::GrayscaleAlpha => (0..h)
            .flat_map(|y| {
                buf[y * line..y * line + w * 2]
                    .chunks_exact(2)
                    .flat_map(|p| [p[0], p[0], p[0]])
                    .collect::<Vec<u8>>()
            })
            .collect(),
        png::ColorType::Indexed => return Err(err("indexed colour left after EXPAND".into())),
    };
    Ok(Photo { rgb, h, w })
}

/// Every bundled photograph, decoded once.
pub(crate) fn photos() -> Result<&'static [Photo], ModelError> {
    static CELL: OnceLock<Result<Vec<Photo>, String>> = OnceLock::new();
    CELL.get_or_init(|| {
        PHOTOS
            .iter()
            .map(|(n, b)| decode(n, b).map_err(|e| e.to_string()))
            .collect()
    })
    .as_ref()
    .map(|v| v.as_slice())
    .map_err(|e| ModelError::Data(e.clone()))
}

/// Bilinear sample of the crop `(x0, y0, cw, ch)` of `src` (`[h, w, 3]` u8) to `res x res`, optionally mirrored.
#[allow(clippy::too_many_arguments)]
pub(crate) fn crop_resize_u8(
    src: &[u8],
    h: usize,
    w: usize,
    (x0, y0, cw, ch): (f64, f64, f64, f64),
    res: usize,
    flip: bool,
    out: &mut [u8],
) {
    for oy in 0..res {
        let sy = (y0 + (oy as f64 + 0.5) * ch / res as f64 - 0.5).clamp(0.0, (h - 1) as f64);
        let y0i = sy.floor() as usize;
        let y1i = (y0i + 1).min(h - 1);
        let fy = sy - y0i as f64;
        for ox in 0..res {
            let oxm = if flip { res - 1 - ox } else { ox };
            let sx = (x0 + (oxm as f64 + 0.5) * cw / res as f64 - 0.5).clamp(0.0, (w - 1) as f64);
            let x0i = sx.floor() as usize;
            let x1i = (x0i + 1).min(w - 1);
            let fx = sx - x0i as f64;
            for c in 0..3 {
                let p = |y: usize, x: usize| src[(y * w + x) * 3 + c] as f64;
                let v = p(y0i, x0i) * (1.0 - fx) * (1.0 - fy)
                    + p(y0i, x1i) * fx * (1.0 - fy)
                    + p(y1i, x0i) * (1.0 - fx) * fy
                    + p(y1i, x1i) * fx * fy;
                out[(oy * res + ox) * 3 + c] = v.round().clamp(0.0, 255.0) as u8;
            }
        }
    }
}

/// `n` random crops of the bundled photographs, each resized to `res x res` (area 5-100% of the photo, aspect
/// 3/4-4/3, mirrored half the time), deterministic per seed. MoCo's own augmentations come on top of these.
pub fn photo_frames(n: usize, res: usize, seed: u64) -> Result<FrameSet, ModelError> {
    if res < 8 {
        return Err(ModelError::EncoderInput(format!(
            "photo_frames: resolution {res} below 8"
        )));
    }
    let ph = photos()?;
    let fb = res * res * 3;
    let mut images = vec![0u8; n * fb];
    use rayon::prelude::*;
    images.par_chunks_mut(fb).enumerate().for_each(|(i, out)| {
        let mut rng = Rng::new(mix(&[seed, i as u64, 0x9407_0000]));
        let p = &ph[(rng.next_u64() % ph.len() as u64) as usize];
        let rect = random_crop(&mut rng, p.h, p.w, (0.05, 1.0));
        let flip = rng.uniform() < 0.5;
        crop_resize_u8(&p.rgb, p.h, p.w, rect, res, flip, out);
    });
    Ok(FrameSet {
        images,
        n,
        h: res,
        w: res,
        twins: Vec::new(),
        targets: Vec::new(),
        target_dim: 0,
    })
}

/// Every bundled photograph once, its centre square resized to `res x res` (RGB u8 `[14, res, res, 3]`), with
/// the photographs' names: the frames of a classifier's parity check.
pub fn photo_thumbnails(res: usize) -> Result<(Vec<&'static str>, Vec<u8>), ModelError> {
    let ph = photos()?;
    let fb = res * res * 3;
    let mut images = vec![0u8; ph.len() * fb];
    for (p, out) in ph.iter().zip(images.chunks_exact_mut(fb)) {
        let side = p.h.min(p.w) as f64;
        let rect = (
            (p.w as f64 - side) / 2.0,
            (p.h as f64 - side) / 2.0,
            side,
            side,
        );
        crop_resize_u8(&p.rgb, p.h, p.w, rect, res, false, out);
    }
    Ok((PHOTOS.iter().map(|(n, _)| *n).collect(), images))
}

#[cfg(test)]
mod tests {
    #[test]
    fn every_photo_decodes() {
        let ph = super::photos().unwrap();
        assert_eq!(ph.len(), 14);
        for p in ph {
            assert_eq!(p.rgb.len(), p.h * p.w * 3);
            assert_eq!(p.h.max(p.w), 256);
        }
    }
}
