//! The renderer of the kitchen (stage 2): wgpu offscreen rendering of the sim's renderer-neutral scene
//! description, with procedural textures and ambient/diffuse/specular lighting, many frames per submission, and
//! the visual randomization of the augmentation stage.

pub mod gpu;
pub mod mesh;
pub mod visual;

pub use gpu::{Camera, FrameRequest, RenderConfig, RenderError, Renderer};
pub use visual::{Surface, Texture, VisualParams};

/// The paper's two views: from the left and the right of the robot (at the origin, facing +x), above the side
/// walls' inner faces, looking down at the counter and the wall units.
pub fn default_cameras() -> Vec<Camera> {
    vec![
        Camera {
            eye: [0.05, 0.72, 1.15],
            target: [0.6, -0.15, 0.35],
            fov_y_deg: 70.0,
        },
        Camera {
            eye: [0.05, -0.72, 1.15],
            target: [0.6, 0.15, 0.35],
            fov_y_deg: 70.0,
        },
    ]
}

/// Camera names, in the order of `default_cameras`.
pub const CAMERA_NAMES: [&str; 2] = ["left", "right"];
