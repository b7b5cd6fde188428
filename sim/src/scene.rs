//! The renderer-neutral scene description: one entry per visual part (shape, size, pose,
//! material id), so a renderer draws the kitchen without touching physics. Shapes are centred on
//! their pose; cylinders and capsules have their axis along the part's local y (as in rapier).

use serde::{Deserialize, Serialize};

/// The shape of a visual part, in metres.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub enum Shape {
    Box { half_extents: [f32; 3] },
    Cylinder { radius: f32, half_height: f32 },
    Capsule { radius: f32, half_height: f32 },
}

/// What a part is made of; the renderer maps these to textures and colours.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub enum Material {
    Counter,
    Wall,
    Island,
    Sink,
    Cabinet,
    CabinetDoor,
    Handle,
    Knob,
    LightSwitch,
    /// Microwave body; the variant is the layout's appearance variant.
    Microwave(u8),
    MicrowaveDoor(u8),
    Kettle(u8),
    RobotLink,
    RobotHand,
    Finger,
}

impl Material {
    /// A stable small integer per material (variants included), for renderers that want an id.
    pub fn id(&self) -> u16 {
        match *self {
            Material::Counter => 0,
            Material::Wall => 1,
            Material::Island => 2,
            Material::Sink => 3,
            Material::Cabinet => 4,
            Material::CabinetDoor => 5,
            Material::Handle => 6,
            Material::Knob => 7,
            Material::LightSwitch => 8,
            Material::RobotLink => 9,
            Material::RobotHand => 10,
            Material::Finger => 11,
            Material::Microwave(v) => 16 + v as u16,
            Material::MicrowaveDoor(v) => 32 + v as u16,
            Material::Kettle(v) => 48 + v as u16,
        }
    }
}

/// A rigid pose: translation and unit quaternion (x, y, z, w).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct PartPose {
    pub translation: [f32; 3],
    pub rotation: [f32; 4],
}

/// One visual part of the scene.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct VisualPart {
    pub shape: Shape,
    pub pose: PartPose,
    pub material: Material,
    /// Whether the part can move (robot, articulated objects, kettle); static parts never change
    /// pose within an episode, so a renderer may cache them.
    pub dynamic: bool,
}

/// The whole kitchen as visual parts.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct SceneDescription {
    pub parts: Vec<VisualPart>,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn material_ids_are_distinct_across_variants() {
        let mut ids = std::collections::HashSet::new();
        for m in [
            Material::Counter,
            Material::Wall,
            Material::Island,
            Material::Sink,
            Material::Cabinet,
        ] {
            assert!(ids.insert(m.id()));
        }
        for v in 0..3 {
            assert!(ids.insert(Material::Microwave(v).id()));
            assert!(ids.insert(Material::MicrowaveDoor(v).id()));
            assert!(ids.insert(Material::Kettle(v).id()));
        }
    }
}
