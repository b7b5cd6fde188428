//! How the kitchen looks: a colour, a procedural texture and a shininess per material, the light, and small camera
//! offsets. `VisualParams::canonical()` is the default look; `VisualParams::random(seed)` is the visual
//! augmentation of stage 2. It changes only pixels, never the physics.

use crate::scene::Material;

/// The procedural textures the fragment shader knows (object-space, so they do not stretch with the part).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[repr(u32)]
pub enum Texture {
    Plain = 0,
    Wood = 1,
    Stone = 2,
    BrushedMetal = 3,
    Tile = 4,
    Checker = 5,
    Marble = 6,
    Fabric = 7,
    Plaster = 8,
    Granite = 9,
    Stripes = 10,
}

pub const TEXTURES: [Texture; 11] = [
    Texture::Plain,
    Texture::Wood,
    Texture::Stone,
    Texture::BrushedMetal,
    Texture::Tile,
    Texture::Checker,
    Texture::Marble,
    Texture::Fabric,
    Texture::Plaster,
    Texture::Granite,
    Texture::Stripes,
];

impl Texture {
    /// The shader's weights for this texture: `[noise frequency, noise, rings, grout]`,
    /// `[stripe frequency, stripes, checker, specks]`, `[base, -, -, -]` (see `shader.wgsl`'s `pattern`).
    pub fn weights(self) -> [[f32; 4]; 3] {
        let w = |a: [f32; 4], b: [f32; 4], base: f32| [a, b, [base, 0.0, 0.0, 0.0]];
        match self {
            Texture::Plain => w([1.0, 0.0, 0.0, 0.0], [0.0; 4], 1.0),
            Texture::Wood => w([2.0, 0.1, 0.3, 0.0], [0.0; 4], 0.7),
            Texture::Stone => w([1.5, 0.5, 0.0, 0.0], [0.0; 4], 0.7),
            Texture::BrushedMetal => w([1.0, 0.1, 0.0, 0.0], [40.0, 0.08, 0.0, 0.0], 0.9),
            Texture::Tile => w([1.0, 0.0, 0.0, 0.45], [0.0; 4], 1.0),
            Texture::Checker => w([1.0, 0.0, 0.0, 0.0], [0.0, 0.0, -0.4, 0.0], 1.1),
            Texture::Marble => w([1.2, 0.1, 0.0, 0.0], [3.0, 0.3, 0.0, 0.0], 0.8),
            Texture::Fabric => w([1.0, 0.0, 0.0, 0.1], [30.0, 0.15, 0.0, 0.0], 0.9),
            Texture::Plaster => w([8.0, 0.12, 0.0, 0.0], [0.0; 4], 0.92),
            Texture::Granite => w([6.0, 0.1, 0.0, 0.0], [0.0, 0.0, 0.0, 0.4], 0.75),
            Texture::Stripes => w([1.0, 0.0, 0.0, 0.0], [6.3, 0.15, 0.0, 0.0], 0.9),
        }
    }
}

/// The look of one material.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Surface {
    pub color: [f32; 3],
    pub texture: Texture,
    /// Texture repeats per metre.
    pub texture_scale: f32,
    pub specular: f32,
    pub shininess: f32,
}

/// Number of material slots (ids from `Material::id`, variants included).
pub const MATERIAL_SLOTS: usize = 64;

#[derive(Clone, Debug, PartialEq)]
pub struct VisualParams {
    pub surfaces: Vec<Surface>,
    /// Direction the light travels (towards the scene), world frame.
    pub light_dir: [f32; 3],
    pub light_color: [f32; 3],
    pub ambient: [f32; 3],
    /// Camera position and look-at offsets in metres, added to every camera of the frame.
    pub camera_jitter: [f32; 3],
    /// The seed this was drawn from (None: canonical).
    pub seed: Option<u64>,
}

fn surface(color: [f32; 3], texture: Texture, texture_scale: f32, specular: f32) -> Surface {
    Surface {
        color,
        texture,
        texture_scale,
        specular,
        shininess: 24.0,
    }
}

/// The canonical look of a material.
pub fn canonical_surface(m: Material) -> Surface {
    match m {
        Material::Counter => surface([0.78, 0.74, 0.68], Texture::Granite, 6.0, 0.3),
        Material::Wall => surface([0.86, 0.86, 0.82], Texture::Plaster, 4.0, 0.05),
        Material::Island => surface([0.55, 0.38, 0.24], Texture::Wood, 3.0, 0.15),
        Material::Sink => surface([0.72, 0.74, 0.78], Texture::BrushedMetal, 8.0, 0.8),
        Material::Cabinet => surface([0.93, 0.93, 0.90], Texture::Plain, 1.0, 0.2),
        Material::CabinetDoor => surface([0.35, 0.52, 0.70], Texture::Plain, 1.0, 0.3),
        Material::Handle => surface([0.20, 0.20, 0.22], Texture::BrushedMetal, 20.0, 0.9),
        Material::Knob => surface([0.10, 0.10, 0.10], Texture::Plain, 1.0, 0.5),
        Material::LightSwitch => surface([0.95, 0.85, 0.20], Texture::Plain, 1.0, 0.3),
        Material::Microwave(v) => surface(
            [[0.85, 0.85, 0.85], [0.15, 0.15, 0.15], [0.70, 0.15, 0.15]][v as usize % 3],
            Texture::Plain,
            1.0,
            0.4,
        ),
        Material::MicrowaveDoor(v) => surface(
            [[0.25, 0.25, 0.30], [0.05, 0.05, 0.08], [0.45, 0.10, 0.10]][v as usize % 3],
            Texture::Plain,
            1.0,
            0.9,
        ),
        Material::Kettle(v) => surface(
            [[0.80, 0.20, 0.15], [0.15, 0.45, 0.80], [0.20, 0.65, 0.30]][v as usize % 3],
            Texture::Plain,
            1.0,
            0.7,
        ),
        Material::RobotLink => surface([0.95, 0.95, 0.95], Texture::Plain, 1.0, 0.5),
        Material::RobotHand => surface([0.30, 0.30, 0.32], Texture::Plain, 1.0, 0.5),
        Material::Finger => surface([0.15, 0.15, 0.15], Texture::Plain, 1.0, 0.3),
    }
}

/// Draws from the workspace's SplitMix64 (`crate::rng`) so a seed always gives the same look.
struct Draw(crate::rng::SplitMix64);

impl Draw {
    fn next(&mut self) -> u64 {
        self.0.next_u64()
    }
    fn unit(&mut self) -> f32 {
        (self.next() >> 40) as f32 / (1u64 << 24) as f32
    }
    fn range(&mut self, lo: f32, hi: f32) -> f32 {
        lo + (hi - lo) * self.unit()
    }
}

impl VisualParams {
    pub fn canonical() -> Self {
        let mut surfaces = vec![canonical_surface(Material::Cabinet); MATERIAL_SLOTS];
        for m in all_materials() {
            surfaces[m.id() as usize] = canonical_surface(m);
        }
        VisualParams {
            surfaces,
            light_dir: normalize([-0.4, 0.3, -1.0]),
            light_color: [0.85, 0.85, 0.82],
            ambient: [0.32, 0.32, 0.35],
            camera_jitter: [0.0; 3],
            seed: None,
        }
    }

    /// This look with the cameras where the rig puts them: colours, textures and light as drawn, no jitter (the
    /// paper varies colour, texture and lighting; a jittered camera is `[augment] camera_jitter`'s to ask for).
    pub fn without_camera_jitter(mut self) -> Self {
        self.camera_jitter = [0.0; 3];
        self
    }

    /// Visual augmentation: textures of surfaces, object colours, light direction, colour and ambient, specular
    /// strength, and a camera jitter of up to 2 cm, all drawn from `seed`.
    pub fn random(seed: u64) -> Self {
        let mut d = Draw(crate::rng::SplitMix64::new(seed ^ 0xC0FF_EE00_D15E_A5E5));
        let mut v = Self::canonical();
        for m in all_materials() {
            let s = &mut v.surfaces[m.id() as usize];
            let big = matches!(
                m,
                Material::Counter
                    | Material::Wall
                    | Material::Island
                    | Material::Cabinet
                    | Material::CabinetDoor
            );
            if big {
                s.texture = TEXTURES[(d.next() % TEXTURES.len() as u64) as usize];
                s.texture_scale = d.range(2.0, 10.0);
            }
            let keep = d.range(0.0, 1.0);
            for c in 0..3 {
                s.color[c] =
                    (s.color[c] * keep + d.range(0.05, 0.95) * (1.0 - keep)).clamp(0.02, 1.0);
            }
            s.specular = (s.specular * d.range(0.3, 1.6)).clamp(0.0, 1.0);
        }
        v.light_dir = normalize([d.range(-0.8, 0.8), d.range(-0.8, 0.8), -d.range(0.6, 1.2)]);
        let warm = d.range(-0.1, 0.1);
        let k = d.range(0.6, 1.1);
        v.light_color = [k * (1.0 + warm), k, k * (1.0 - warm)];
        let a = d.range(0.18, 0.45);
        v.ambient = [a, a, a * d.range(0.9, 1.1)];
        v.camera_jitter = [
            d.range(-0.02, 0.02),
            d.range(-0.02, 0.02),
            d.range(-0.02, 0.02),
        ];
        v.seed = Some(seed);
        v
    }
}

pub fn normalize(v: [f32; 3]) -> [f32; 3] {
    let n = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt().max(1e-9);
    [v[0] / n, v[1] / n, v[2] / n]
}

/// Every material, variants included.
pub fn all_materials() -> Vec<Material> {
    let mut out = vec![
        Material::Counter,
        Material::Wall,
        Material::Island,
        Material::Sink,
        Material::Cabinet,
        Material::CabinetDoor,
        Material::Handle,
        Material::Knob,
        Material::LightSwitch,
        Material::RobotLink,
        Material::RobotHand,
        Material::Finger,
    ];
    for v in 0..3 {
        out.extend([
            Material::Microwave(v),
            Material::MicrowaveDoor(v),
            Material::Kettle(v),
        ]);
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_look_without_camera_jitter_keeps_its_colours_and_its_cameras_still() {
        let v = VisualParams::random(9);
        assert_ne!(v.camera_jitter, [0.0; 3]);
        let still = v.clone().without_camera_jitter();
        assert_eq!(still.camera_jitter, [0.0; 3]);
        assert_eq!(
            (still.surfaces, still.light_dir, still.seed),
            (v.surfaces, v.light_dir, v.seed)
        );
    }

    #[test]
    fn random_looks_are_deterministic_and_differ() {
        assert_eq!(VisualParams::random(3), VisualParams::random(3));
        assert_ne!(VisualParams::random(3), VisualParams::random(4));
        assert!(
            all_materials()
                .iter()
                .all(|m| (m.id() as usize) < MATERIAL_SLOTS)
        );
    }
}
