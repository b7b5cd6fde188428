//! The Franka-Panda-like arm as kinematics: Craig DH parameters, joint limits, the reset pose,
//! forward kinematics, the geometric Jacobian and damped least-squares IK. Pure math in f64;
//! the rapier bodies that realise the arm are built in `kitchen.rs` from these numbers.

use rapier3d::glamx::{DMat3, DMat4, DQuat, DVec3};
use rapier3d::na;

/// Number of arm (revolute) joints.
pub const ARM_DOF: usize = 7;
/// Arm joints plus the two prismatic fingers.
pub const ROBOT_DOF: usize = 9;

/// Craig (modified) DH rows `(a_{i-1}, d_i, alpha_{i-1})` for joints 1..7.
pub const DH: [(f64, f64, f64); ARM_DOF] = [
    (0.0, 0.333, 0.0),
    (0.0, 0.0, -std::f64::consts::FRAC_PI_2),
    (0.0, 0.316, std::f64::consts::FRAC_PI_2),
    (0.0825, 0.0, std::f64::consts::FRAC_PI_2),
    (-0.0825, 0.384, -std::f64::consts::FRAC_PI_2),
    (0.0, 0.0, std::f64::consts::FRAC_PI_2),
    (0.088, 0.0, std::f64::consts::FRAC_PI_2),
];
/// Flange offset along joint 7's axis.
pub const FLANGE_D: f64 = 0.107;
/// Hand rotation about the flange axis (the Panda hand is mounted at -45 degrees).
pub const HAND_YAW: f64 = -std::f64::consts::FRAC_PI_4;
/// Tool centre point (between the fingertips) from the flange, along the flange axis.
pub const TCP_OFFSET: f64 = 0.1034;
/// Where the finger joints sit on the hand, from the flange.
pub const FINGER_BASE: f64 = 0.0584;

/// Joint limits (rad for the arm, m for each finger opening).
pub const LIMITS: [(f64, f64); ROBOT_DOF] = [
    (-2.8973, 2.8973),
    (-1.7628, 1.7628),
    (-2.8973, 2.8973),
    (-3.0718, -0.0698),
    (-2.8973, 2.8973),
    (-0.0175, 3.7525),
    (-2.8973, 2.8973),
    (0.0, 0.04),
    (0.0, 0.04),
];

/// The CACTI reset pose (before noise).
pub const RESET_POSE: [f64; ROBOT_DOF] = [
    0.101, -1.36, 0.0, -2.476, 0.3252, 0.8291, 1.6246, 0.04, 0.04,
];
/// Reset noise amplitude as a fraction of each joint's range (uniform in +-NOISE x range).
pub const RESET_NOISE_FRACTION: f64 = 0.05;

/// Range (hi - lo) of robot joint `i`.
pub fn joint_range(i: usize) -> f64 {
    LIMITS[i].1 - LIMITS[i].0
}

/// Clamp a robot configuration into its limits, keeping `margin` (fraction of range) away from them.
pub fn clamp_to_limits(q: &mut [f64; ROBOT_DOF], margin: f64) {
    for (i, qi) in q.iter_mut().enumerate() {
        let m = margin * joint_range(i);
        *qi = qi.clamp(LIMITS[i].0 + m, LIMITS[i].1 - m);
    }
}

fn rot_x(a: f64) -> DMat4 {
    DMat4::from_rotation_x(a)
}

/// The fixed part of joint i's transform: RotX(alpha) * TransX(a) (before RotZ(q) TransZ(d)).
pub fn dh_pre(i: usize) -> DMat4 {
    let (a, _, alpha) = DH[i];
    rot_x(alpha) * DMat4::from_translation(DVec3::new(a, 0.0, 0.0))
}

/// Transform of DH frame i relative to frame i-1 at joint angle `q`.
pub fn dh_transform(i: usize, q: f64) -> DMat4 {
    let (_, d, _) = DH[i];
    dh_pre(i) * DMat4::from_rotation_z(q) * DMat4::from_translation(DVec3::new(0.0, 0.0, d))
}

/// Frame i's origin expressed in frame i-1 (independent of q_i).
pub fn joint_origin_in_parent(i: usize) -> DVec3 {
    dh_transform(i, 0.0).transform_point3(DVec3::ZERO)
}

/// Hand frame (x, y, z = approach) relative to link-7 frame.
pub fn hand_in_link7() -> DMat4 {
    DMat4::from_translation(DVec3::new(0.0, 0.0, FLANGE_D)) * DMat4::from_rotation_z(HAND_YAW)
}

/// A rigid pose in f64: rotation then translation.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Frame {
    pub pos: DVec3,
    pub rot: DQuat,
}

impl Frame {
    pub fn from_mat(m: &DMat4) -> Self {
        let (_, rot, pos) = m.to_scale_rotation_translation();
        Frame {
            pos,
            rot: rot.normalize(),
        }
    }
}

/// Forward kinematics of the 7 arm joints: world-from-link frames for links 1..7 (in the
/// robot base frame) and the tool centre point frame (hand axes, origin between the fingertips).
#[derive(Clone, Copy, Debug)]
pub struct Fk {
    pub links: [DMat4; ARM_DOF],
    pub tcp: DMat4,
}

pub fn forward(q: &[f64]) -> Fk {
    let mut t = DMat4::IDENTITY;
    let mut links = [DMat4::IDENTITY; ARM_DOF];
    for (i, link) in links.iter_mut().enumerate() {
        t *= dh_transform(i, q[i]);
        *link = t;
    }
    let tcp = t * hand_in_link7() * DMat4::from_translation(DVec3::new(0.0, 0.0, TCP_OFFSET));
    Fk { links, tcp }
}

/// Geometric Jacobian (rows: linear xyz, angular xyz) of the TCP for the 7 arm joints.
pub fn jacobian(fk: &Fk) -> na::SMatrix<f64, 6, 7> {
    let p = fk.tcp.transform_point3(DVec3::ZERO);
    let mut j = na::SMatrix::<f64, 6, 7>::zeros();
    for i in 0..ARM_DOF {
        let z = fk.links[i].transform_vector3(DVec3::Z);
        let o = fk.links[i].transform_point3(DVec3::ZERO);
        let lin = z.cross(p - o);
        for k in 0..3 {
            j[(k, i)] = lin[k];
            j[(k + 3, i)] = z[k];
        }
    }
    j
}

/// Orientation error (rotation vector) taking `current` to `target`.
pub fn rot_error(current: DQuat, target: DQuat) -> DVec3 {
    let mut dq = target * current.conjugate();
    if dq.w < 0.0 {
        dq = -dq;
    }
    let (axis, angle) = dq.to_axis_angle();
    if angle.is_finite() {
        axis * angle
    } else {
        DVec3::ZERO
    }
}

/// Settings for [`solve_ik`].
#[derive(Clone, Copy, Debug)]
pub struct IkParams {
    pub iterations: usize,
    pub damping: f64,
    /// Weight of orientation error relative to position error (m per rad).
    pub rot_weight: f64,
    /// Largest joint change per iteration (rad).
    pub max_step: f64,
    /// Pull toward the seed configuration (null-space-like regulariser).
    pub posture_gain: f64,
    /// Weight of the orientation error about the world vertical (1 = like any other axis;
    /// small = the hand may turn about z to keep the position reachable).
    pub yaw_weight: f64,
}

impl Default for IkParams {
    fn default() -> Self {
        IkParams {
            iterations: 60,
            damping: 0.05,
            rot_weight: 0.3,
            max_step: 0.2,
            posture_gain: 0.02,
            yaw_weight: 1.0,
        }
    }
}

/// Result of an IK solve.
#[derive(Clone, Copy, Debug)]
pub struct IkSolution {
    pub q: [f64; ARM_DOF],
    pub pos_err: f64,
    pub rot_err: f64,
}

/// Damped least-squares IK for the TCP pose `target` (rotation of the hand frame), from `seed`.
/// Joint limits are respected by clamping after every iteration.
pub fn solve_ik(target: &Frame, seed: &[f64], params: &IkParams) -> IkSolution {
    let mut q = [0.0; ARM_DOF];
    q.copy_from_slice(&seed[..ARM_DOF]);
    let seed_q = q;
    let mut err = (f64::INFINITY, f64::INFINITY);
    for _ in 0..params.iterations {
        let fk = forward(&q);
        let cur = Frame::from_mat(&fk.tcp);
        let ep = target.pos - cur.pos;
        let mut er = rot_error(cur.rot, target.rot);
        er -= DVec3::Z * (er.z * (1.0 - params.yaw_weight));
        err = (ep.length(), er.length());
        if err.0 < 1e-4 && err.1 < 1e-3 {
            break;
        }
        let dq = dls_step(&fk, ep, er, params);
        for i in 0..ARM_DOF {
            let step = (dq[i] + params.posture_gain * (seed_q[i] - q[i]))
                .clamp(-params.max_step, params.max_step);
            q[i] = (q[i] + step).clamp(LIMITS[i].0, LIMITS[i].1);
        }
    }
    IkSolution {
        q,
        pos_err: err.0,
        rot_err: err.1,
    }
}

/// One damped least-squares step: dq = J^T (J J^T + lambda^2 I)^-1 e, orientation weighted.
pub fn dls_step(fk: &Fk, ep: DVec3, er: DVec3, params: &IkParams) -> [f64; ARM_DOF] {
    let mut j = jacobian(fk);
    let w = params.rot_weight;
    for c in 0..ARM_DOF {
        for r in 3..6 {
            j[(r, c)] *= w;
        }
    }
    let e = na::Vector6::new(ep.x, ep.y, ep.z, er.x * w, er.y * w, er.z * w);
    let jjt = j * j.transpose() + na::Matrix6::identity() * (params.damping * params.damping);
    let y = jjt
        .cholesky()
        .map(|c| c.solve(&e))
        .unwrap_or_else(na::Vector6::zeros);
    let dq = j.transpose() * y;
    let mut out = [0.0; ARM_DOF];
    for (i, o) in out.iter_mut().enumerate() {
        *o = dq[i];
    }
    out
}

/// Rotation whose columns are the given hand axes (x, y, z = approach direction).
pub fn frame_from_axes(x: DVec3, y: DVec3, z: DVec3) -> DQuat {
    DQuat::from_mat3(&DMat3::from_cols(x, y, z)).normalize()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn reset_pose_tcp_is_above_the_base_pointing_down() {
        let fk = forward(&RESET_POSE);
        let p = fk.tcp.transform_point3(DVec3::ZERO);
        let z = fk.tcp.transform_vector3(DVec3::Z);
        assert!((p - DVec3::new(0.03, 0.072, 0.506)).length() < 0.01, "{p}");
        assert!(z.z < -0.85, "{z}");
    }

    #[test]
    fn jacobian_matches_finite_differences() {
        let q = RESET_POSE;
        let fk = forward(&q);
        let j = jacobian(&fk);
        let p0 = fk.tcp.transform_point3(DVec3::ZERO);
        for i in 0..ARM_DOF {
            let mut q2 = q;
            q2[i] += 1e-6;
            let p1 = forward(&q2).tcp.transform_point3(DVec3::ZERO);
            let d = (p1 - p0) / 1e-6;
            for k in 0..3 {
                assert!((d[k] - j[(k, i)]).abs() < 1e-4);
            }
        }
    }

    #[test]
    fn ik_reaches_a_pose_it_was_given() {
        let mut q = RESET_POSE;
        q[0] += 0.3;
        q[3] += 0.4;
        let target = Frame::from_mat(&forward(&q).tcp);
        let sol = solve_ik(
            &target,
            &RESET_POSE,
            &IkParams {
                posture_gain: 0.0,
                ..Default::default()
            },
        );
        assert!(sol.pos_err < 1e-3 && sol.rot_err < 1e-2, "{sol:?}");
    }
}
