//! Layouts: a seed decides the arrangement of the kitchen (island and sink sides, which of the 18
//! wall slots hold the slide cabinet, the hinge cabinet and the microwave, the kettle's offset,
//! appearance variants). Owns the slot geometry, the seed ranges and the validity rules.
//!
//! World frame = the robot base frame: x forward (the front wall), y to the robot's left, z up,
//! counter top at z = 0. Walls: front at x = 0.80, left at y = +0.80, right at y = -0.80.

use crate::rng::SplitMix64;
use rapier3d::glamx::DVec3;
use serde::{Deserialize, Serialize};

/// The layout seed ranges: training 0 .. 1_000_000, held-out 1_000_000 .. 2_000_000, validation 2_000_000 ..
/// 3_000_000 (the vocabulary's catalogue; disjoint).
pub use cacti_core::catalog::{HELD_OUT_SEEDS, TRAIN_SEEDS, VALIDATION_SEEDS};

pub const WALL_FRONT_X: f64 = 0.80;
pub const WALL_SIDE_Y: f64 = 0.80;
/// Object centre heights of the three levels.
pub const LEVEL_Z: [f64; 3] = [0.14, 0.38, 0.62];
/// Kettle offset: base + U([0, 0.5] x [0, 0.45]).
pub const KETTLE_BASE: (f64, f64) = (-0.75, -0.25);
pub const KETTLE_SPAN: (f64, f64) = (0.5, 0.45);

/// Left (+y) or right (-y) of the robot.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub enum Side {
    Left,
    Right,
}

impl Side {
    /// +1 for left, -1 for right.
    pub fn sign(self) -> f64 {
        match self {
            Side::Left => 1.0,
            Side::Right => -1.0,
        }
    }
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub enum Wall {
    Front,
    Left,
    Right,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub enum Level {
    Bottom,
    Middle,
    Top,
}

/// One of the 18 wall slots: 3 walls x 2 columns x 3 levels.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub struct Slot {
    pub wall: Wall,
    /// 0 or 1 along the wall (0 = the robot's left end when facing the wall).
    pub column: u8,
    pub level: Level,
}

/// Where a slot is: the centre of the object's back face on the wall, the wall tangent `t`
/// ("right" as seen facing the wall) and the normal `n` into the room. z is up; z x t = -n.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Mount {
    pub origin: DVec3,
    pub t: DVec3,
    pub n: DVec3,
}

impl Mount {
    /// World point from mount coordinates (along t, along n, along z).
    pub fn point(&self, t: f64, n: f64, z: f64) -> DVec3 {
        self.origin + self.t * t + self.n * n + DVec3::Z * z
    }
    /// Yaw (about +z) of the mount frame whose x axis is t.
    pub fn yaw(&self) -> f64 {
        self.t.y.atan2(self.t.x)
    }
}

impl Slot {
    pub const COUNT: usize = 18;

    pub fn all() -> [Slot; Slot::COUNT] {
        let mut out = [Slot {
            wall: Wall::Front,
            column: 0,
            level: Level::Bottom,
        }; Slot::COUNT];
        for (i, s) in out.iter_mut().enumerate() {
            *s = Slot::from_index(i);
        }
        out
    }

    pub fn from_index(i: usize) -> Slot {
        let wall = [Wall::Front, Wall::Left, Wall::Right][i / 6];
        let column = ((i / 3) % 2) as u8;
        let level = [Level::Bottom, Level::Middle, Level::Top][i % 3];
        Slot {
            wall,
            column,
            level,
        }
    }

    pub fn index(&self) -> usize {
        let w = match self.wall {
            Wall::Front => 0,
            Wall::Left => 1,
            Wall::Right => 2,
        };
        w * 6 + self.column as usize * 3 + self.level as usize
    }

    pub fn mount(&self) -> Mount {
        let z = LEVEL_Z[self.level as usize];
        let c = self.column as f64;
        match self.wall {
            Wall::Front => Mount {
                origin: DVec3::new(WALL_FRONT_X, 0.22 - 0.44 * c, z),
                t: DVec3::NEG_Y,
                n: DVec3::NEG_X,
            },
            Wall::Left => Mount {
                origin: DVec3::new(0.18 + 0.34 * c, WALL_SIDE_Y, z),
                t: DVec3::X,
                n: DVec3::NEG_Y,
            },
            Wall::Right => Mount {
                origin: DVec3::new(0.52 - 0.34 * c, -WALL_SIDE_Y, z),
                t: DVec3::NEG_X,
                n: DVec3::Y,
            },
        }
    }

    /// The wall next to a side.
    fn side_wall(side: Side) -> Wall {
        match side {
            Side::Left => Wall::Left,
            Side::Right => Wall::Right,
        }
    }

    /// The column of a side wall nearest to the robot's back (x ~ 0.18).
    fn back_column(wall: Wall) -> u8 {
        match wall {
            Wall::Left => 0,
            _ => 1,
        }
    }
}

/// The randomized arrangement of one kitchen.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Layout {
    pub seed: u64,
    /// Side of the island that holds the four knobs and the light switch.
    pub island: Side,
    /// Side of the sink (along that side wall).
    pub sink: Side,
    pub slide_cabinet: Slot,
    pub hinge_cabinet: Slot,
    pub microwave: Slot,
    /// Kettle centre on the counter (x, y).
    pub kettle_xy: (f64, f64),
    /// Appearance variants (materials only; no effect on physics).
    pub microwave_variant: u8,
    pub kettle_variant: u8,
}

/// The three wall-mounted objects.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub enum Mounted {
    SlideCabinet,
    HingeCabinet,
    Microwave,
}

impl Mounted {
    /// Carcass size (width along t, depth along n, height).
    pub fn size(self) -> (f64, f64, f64) {
        match self {
            Mounted::SlideCabinet => (0.34, 0.20, 0.20),
            Mounted::HingeCabinet => (0.34, 0.20, 0.20),
            Mounted::Microwave => (0.30, 0.24, 0.20),
        }
    }
}

/// Number of appearance variants of the microwave and the kettle.
pub const APPEARANCE_VARIANTS: u8 = 3;

/// An axis-aligned box in the world (for layout checks).
#[derive(Clone, Copy, Debug)]
pub struct Aabb {
    pub min: DVec3,
    pub max: DVec3,
}

impl Aabb {
    pub fn from_points(points: &[DVec3]) -> Aabb {
        let mut a = Aabb {
            min: DVec3::splat(f64::INFINITY),
            max: DVec3::splat(f64::NEG_INFINITY),
        };
        for p in points {
            a.min = a.min.min(*p);
            a.max = a.max.max(*p);
        }
        a
    }
    pub fn intersects(&self, o: &Aabb) -> bool {
        self.min.x < o.max.x
            && o.min.x < self.max.x
            && self.min.y < o.max.y
            && o.min.y < self.max.y
            && self.min.z < o.max.z
            && o.min.z < self.max.z
    }
}

/// Island footprint (x range, |y| range, top z).
pub const ISLAND_X: (f64, f64) = (-0.45, 0.10);
pub const ISLAND_ABS_Y: (f64, f64) = (0.30, 0.50);
pub const ISLAND_TOP: f64 = 0.05;
pub const KETTLE_RADIUS: f64 = 0.07;

impl Layout {
    /// The layout of a seed. Draws are repeated (deterministically) until the layout is valid.
    pub fn from_seed(seed: u64) -> Layout {
        let mut rng = SplitMix64::new(seed ^ 0x6c61_796f_7574);
        loop {
            let island = if rng.next_f64() < 0.5 {
                Side::Left
            } else {
                Side::Right
            };
            let sink = if rng.next_f64() < 0.5 {
                Side::Left
            } else {
                Side::Right
            };
            let mut slots = [0usize; 3];
            for k in 0..3 {
                slots[k] = rng.below(Slot::COUNT as u64) as usize;
            }
            let kx = KETTLE_BASE.0 + KETTLE_SPAN.0 * rng.next_f64();
            let ky = KETTLE_BASE.1 + KETTLE_SPAN.1 * rng.next_f64();
            let layout = Layout {
                seed,
                island,
                sink,
                slide_cabinet: Slot::from_index(slots[0]),
                hinge_cabinet: Slot::from_index(slots[1]),
                microwave: Slot::from_index(slots[2]),
                kettle_xy: (kx, ky),
                microwave_variant: rng.below(APPEARANCE_VARIANTS as u64) as u8,
                kettle_variant: rng.below(APPEARANCE_VARIANTS as u64) as u8,
            };
            if layout.is_valid() {
                return layout;
            }
        }
    }

    pub fn slot_of(&self, m: Mounted) -> Slot {
        match m {
            Mounted::SlideCabinet => self.slide_cabinet,
            Mounted::HingeCabinet => self.hinge_cabinet,
            Mounted::Microwave => self.microwave,
        }
    }

    /// Whether a slot may hold a mount in this layout: not next to the sink (the bottom slots
    /// of the sink's wall), not over the island's end (the back bottom slot of the island wall).
    pub fn slot_allowed(&self, s: Slot) -> bool {
        let sink_wall = Slot::side_wall(self.sink);
        if s.wall == sink_wall && s.level == Level::Bottom {
            return false;
        }
        let island_wall = Slot::side_wall(self.island);
        if s.wall == island_wall
            && s.level == Level::Bottom
            && s.column == Slot::back_column(island_wall)
        {
            return false;
        }
        true
    }

    /// The space an object occupies closed, plus the space its door sweeps when fully open.
    pub fn swept_box(&self, m: Mounted) -> Aabb {
        let mt = self.slot_of(m).mount();
        let (w, d, h) = m.size();
        let reach = match m {
            Mounted::SlideCabinet => 0.06,
            Mounted::HingeCabinet => 0.06 + 0.17,
            Mounted::Microwave => 0.06 + 0.26,
        };
        let mut pts = vec![];
        for &tt in &[-w / 2.0, w / 2.0] {
            for &nn in &[0.0, d + reach] {
                for &zz in &[-h / 2.0, h / 2.0] {
                    pts.push(mt.point(tt, nn, zz));
                }
            }
        }
        if m == Mounted::SlideCabinet {
            // The door travels 0.44 m along its slide direction.
            let dir = slide_direction(self.slide_cabinet);
            for &nn in &[d, d + 0.06] {
                for &zz in &[-h / 2.0, h / 2.0] {
                    pts.push(mt.point(dir * (w / 2.0 + 0.44), nn, zz));
                }
            }
        }
        Aabb::from_points(&pts)
    }

    pub fn island_box(&self) -> Aabb {
        let s = self.island.sign();
        let (y0, y1) = (s * ISLAND_ABS_Y.0, s * ISLAND_ABS_Y.1);
        Aabb {
            min: DVec3::new(ISLAND_X.0, y0.min(y1), 0.0),
            max: DVec3::new(ISLAND_X.1, y0.max(y1), ISLAND_TOP + 0.06),
        }
    }

    pub fn kettle_box(&self) -> Aabb {
        let (x, y) = self.kettle_xy;
        let r = KETTLE_RADIUS + 0.03;
        Aabb {
            min: DVec3::new(x - r, y - r, 0.0),
            max: DVec3::new(x + r, y + r, 0.25),
        }
    }

    /// Validity: distinct allowed slots, no two objects' (swept) volumes overlapping, nothing
    /// overlapping the island, the corners clear ([`Layout::corner_clear`]), the kettle clear
    /// of the island. (Reachability is checked by the scripted controllers' tests; see
    /// `scripted.rs`.)
    pub fn is_valid(&self) -> bool {
        let ms = [
            Mounted::SlideCabinet,
            Mounted::HingeCabinet,
            Mounted::Microwave,
        ];
        for (i, a) in ms.iter().enumerate() {
            if !self.slot_allowed(self.slot_of(*a)) {
                return false;
            }
            if !mount_reachable(*a, self.slot_of(*a)) {
                return false;
            }
            let ba = self.swept_box(*a);
            if ba.intersects(&self.island_box()) {
                return false;
            }
            for b in &ms[i + 1..] {
                if self.slot_of(*a) == self.slot_of(*b) || ba.intersects(&self.swept_box(*b)) {
                    return false;
                }
            }
        }
        self.corner_clear() && !self.kettle_box().intersects(&self.island_box())
    }

    /// Whether the arm can get past the hinge cabinet to the side walls' front columns. A hinge
    /// cabinet on the front wall's column next to a side wall stands in the corner, in the way
    /// of the arm's links on their way to that side wall's front column (x = 0.52): no slide
    /// cabinet there, and no microwave at its bottom level. Found with the scripted experts:
    /// over seeds 0..400 drawn without this rule, sdoor_open failed on all 4 episodes in 33 of
    /// the 51 such layouts with a slide cabinet (partly in 5 more), micro_open in 6 of the 7
    /// with a microwave at the bottom.
    pub fn corner_clear(&self) -> bool {
        let h = self.hinge_cabinet;
        if h.wall != Wall::Front {
            return true;
        }
        // Front column 0 is at +y, next to the left wall, whose front column is 1.
        let (side, front_column) = if h.column == 0 {
            (Wall::Left, 1)
        } else {
            (Wall::Right, 0)
        };
        let beside = |s: Slot| s.wall == side && s.column == front_column;
        !beside(self.slide_cabinet)
            && !(beside(self.microwave) && self.microwave.level == Level::Bottom)
    }
}

/// Whether every door of `m` can be worked by the arm from `s` (found with the scripted
/// experts): on a side wall's front column (x = 0.52) a door hinged at the corner end swings
/// into the front wall, so neither the hinge cabinet (one of its doors is hinged there) nor
/// the microwave on the right wall's front column (hinged on its left, the corner end); on a
/// side wall's back column (x = 0.18) the microwave's 0.30 m door swings into the robot's
/// shoulder. So the microwave goes on the front wall or the left wall's front column.
pub fn mount_reachable(m: Mounted, s: Slot) -> bool {
    if s.wall == Wall::Front {
        return true;
    }
    let front_column = if s.wall == Wall::Left { 1 } else { 0 };
    match m {
        Mounted::SlideCabinet => true,
        Mounted::HingeCabinet => s.column != front_column,
        Mounted::Microwave => s.wall == Wall::Left && s.column == front_column,
    }
}

/// Slide direction of the slide door along its mount's t axis (+1 or -1): toward the room's
/// middle on the front wall, toward the back on the side walls, so the handle stays reachable.
pub fn slide_direction(s: Slot) -> f64 {
    match s.wall {
        Wall::Front => {
            if s.column == 0 {
                1.0
            } else {
                -1.0
            }
        }
        Wall::Left => -1.0,
        Wall::Right => 1.0,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn slot_indices_round_trip() {
        for i in 0..Slot::COUNT {
            assert_eq!(Slot::from_index(i).index(), i);
        }
    }

    #[test]
    fn mount_frames_satisfy_z_cross_t_is_minus_n() {
        for s in Slot::all() {
            let m = s.mount();
            assert!((DVec3::Z.cross(m.t) + m.n).length() < 1e-12);
        }
    }

    #[test]
    fn seed_ranges_are_disjoint() {
        assert!(TRAIN_SEEDS.end <= HELD_OUT_SEEDS.start);
    }

    #[test]
    fn hundred_layouts_are_valid_and_varied() {
        let mut slots = std::collections::HashSet::new();
        for seed in 0..100 {
            let l = Layout::from_seed(seed);
            assert!(l.is_valid());
            assert_eq!(l, Layout::from_seed(seed));
            slots.insert(l.microwave.index());
        }
        assert!(slots.len() > 8);
    }

    /// A hinge cabinet in a front corner keeps the slide cabinet off the side wall's front
    /// column beside it, and the microwave off that column's bottom.
    #[test]
    fn front_corner_hinge_cabinet_keeps_its_neighbour_column_clear() {
        let slot = |wall, column, level| Slot {
            wall,
            column,
            level,
        };
        let mut l = Layout::from_seed(0);
        l.hinge_cabinet = slot(Wall::Front, 0, Level::Middle);
        l.slide_cabinet = slot(Wall::Left, 1, Level::Top);
        l.microwave = slot(Wall::Front, 1, Level::Middle);
        assert!(!l.corner_clear());
        l.slide_cabinet = slot(Wall::Right, 0, Level::Top);
        assert!(l.corner_clear());
        l.microwave = slot(Wall::Left, 1, Level::Bottom);
        assert!(!l.corner_clear());
        l.microwave = slot(Wall::Left, 1, Level::Top);
        assert!(l.corner_clear());
        l.hinge_cabinet = slot(Wall::Front, 1, Level::Middle);
        l.microwave = slot(Wall::Front, 0, Level::Middle);
        assert!(!l.corner_clear());
        l.hinge_cabinet = slot(Wall::Left, 0, Level::Middle);
        assert!(l.corner_clear());
        assert!((0..2000).all(|s| Layout::from_seed(s).corner_clear()));
    }
}
