//! Scripted expert controllers, one plan per task: TCP waypoints (push, pull or pinch the
//! handle along its path) solved by IK into joint targets, then followed with reference
//! joint-velocity actions. They prove each task is solvable in this physics and serve as a
//! baseline expert.

use crate::env::{CONTROL_DT, Env, EnvConfig, VELOCITY_SCALE};
use crate::kitchen::Kitchen;
use crate::layout::{ISLAND_TOP, Mounted, slide_direction};
use crate::robot::{self, ARM_DOF, Frame, IkParams, ROBOT_DOF};
use crate::task::Task;
use rapier3d::glamx::{DQuat, DVec3};

/// Fraction of the joint speed limit the plans use.
const SPEED: f64 = 0.95;
/// Fraction of a door's rotation the hand follows while pulling or pushing it.
const HAND_TURN: f64 = 0.5;
/// How far out into the room (m) the arm first goes before approaching a wall object.
const VIA: f64 = 0.24;
/// Yaw weight of door-arc waypoints in the IK.
const YAW_FREEDOM: f64 = 1.0;
const PUSH_HAND_TURN: f64 = 0.5;
/// Opening used around a door handle (clear of the neighbouring door's handle).
const PREGRASP: f64 = 0.025;
const CLOSED: f64 = 0.0;
/// Control steps the light plan holds the lever at the end of its push.
const LIGHT_HOLD: usize = 4;

/// Tunable choices of a plan; [`PlanVariant::ALL`] lists the ones [`run_episode_best_of`]
/// tries (the first is the default plan).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct PlanVariant {
    /// Fraction of a door's rotation the hand follows while pulling it open.
    pub hand_turn: f64,
    /// Same while pushing a door closed.
    pub push_turn: f64,
}

impl PlanVariant {
    pub const DEFAULT: PlanVariant = PlanVariant {
        hand_turn: HAND_TURN,
        push_turn: PUSH_HAND_TURN,
    };
    pub const ALL: [PlanVariant; 4] = [
        PlanVariant::DEFAULT,
        PlanVariant {
            hand_turn: 0.8,
            push_turn: 0.8,
        },
        PlanVariant {
            hand_turn: 0.3,
            push_turn: 0.3,
        },
        PlanVariant {
            hand_turn: 1.0,
            push_turn: 0.65,
        },
    ];
}

impl Default for PlanVariant {
    fn default() -> Self {
        PlanVariant::DEFAULT
    }
}

/// A TCP pose with a finger opening, reached in at least `min_steps` control steps.
#[derive(Clone, Copy, Debug)]
struct Waypoint {
    pose: Frame,
    grip: f64,
    min_steps: usize,
    /// IK weight of the yaw (about world z) error: < 1 lets the hand turn to stay in reach.
    yaw_weight: f64,
}

/// A joint-space segment of a plan.
#[derive(Clone, Copy, Debug)]
pub struct Segment {
    pub q: [f64; ROBOT_DOF],
    pub steps: usize,
}

/// A scripted expert for one episode.
#[derive(Clone, Debug)]
pub struct ScriptedExpert {
    segments: Vec<Segment>,
    seg: usize,
    k: usize,
    seg_start: [f64; ROBOT_DOF],
    /// Worst IK position error over the plan (m), for diagnostics.
    pub worst_ik_error: f64,
}

/// Hand pointing down, fingers separated along `y` (horizontal).
fn down(y: DVec3) -> DQuat {
    let z = DVec3::NEG_Z;
    let y = y.normalize();
    robot::frame_from_axes(y.cross(z), y, z)
}

/// Hand pointing along `-n` (into a wall or door), fingers separated along `y`.
fn facing(n: DVec3, y: DVec3) -> DQuat {
    let z = -n.normalize();
    let y = y.normalize();
    robot::frame_from_axes(y.cross(z), y, z)
}

fn wp(pos: DVec3, rot: DQuat, grip: f64, min_steps: usize) -> Waypoint {
    Waypoint {
        pose: Frame { pos, rot },
        grip,
        min_steps,
        yaw_weight: 1.0,
    }
}

/// Let the IK turn the hand about the vertical to keep a door-arc waypoint in reach.
fn free_yaw(mut w: Waypoint) -> Waypoint {
    w.yaw_weight = YAW_FREEDOM;
    w
}

/// Values from `a` to `b` in increments of at most `step` (excluding `a`, including `b`).
fn sweep(a: f64, b: f64, step: f64) -> Vec<f64> {
    let n = ((b - a).abs() / step).ceil().max(1.0) as usize;
    (1..=n).map(|i| a + (b - a) * i as f64 / n as f64).collect()
}

impl ScriptedExpert {
    /// Plan for the environment's task from its current (reset) state: the task's waypoints
    /// (and the same with the hand half-turned), each chained through IK from several first
    /// solutions; the chain that is accurate and shortest in control steps wins.
    pub fn new(env: &Env) -> ScriptedExpert {
        ScriptedExpert::with_variant(env, PlanVariant::DEFAULT)
    }

    /// Plan with the given variant of the tunable choices.
    pub fn with_variant(env: &Env, variant: PlanVariant) -> ScriptedExpert {
        let k = env.kitchen();
        let q0 = *env.q_target();
        let plain = plan(env.task(), k, variant);
        let flip = flipped(&plain);
        let transit = matches!(
            env.task(),
            Task::KnobOn(_) | Task::KnobOff(_) | Task::LightOn | Task::LightOff
        );
        let mut best: Option<(f64, Vec<Segment>, f64)> = None;
        for waypoints in [&plain, &flip] {
            for first in first_ik_candidates(&waypoints[0].pose, &q0) {
                let (segments, worst) = chain(waypoints, first, &q0, transit);
                let steps: usize = segments.iter().map(|s| s.steps).sum();
                let score = steps as f64 + 2000.0 * (worst - 0.005).max(0.0);
                if best.as_ref().is_none_or(|(b, _, _)| score < *b) {
                    best = Some((score, segments, worst));
                }
            }
        }
        let (_, segments, worst) = best.expect("at least one candidate plan");
        ScriptedExpert {
            segments,
            seg: 0,
            k: 0,
            seg_start: q0,
            worst_ik_error: worst,
        }
    }

    /// The planned joint-space segments.
    pub fn segments(&self) -> &[Segment] {
        &self.segments
    }

    /// Total planned steps.
    pub fn planned_steps(&self) -> usize {
        self.segments.iter().map(|s| s.steps).sum()
    }

    /// The next reference action (9 numbers in [-1, 1]); zeros once the plan is done.
    pub fn act(&mut self, env: &Env) -> [f64; ROBOT_DOF] {
        let cur = *env.q_target();
        let mut a = [0.0; ROBOT_DOF];
        if self.seg >= self.segments.len() {
            return a;
        }
        if self.k == 0 {
            self.seg_start = cur;
        }
        let s = self.segments[self.seg];
        self.k += 1;
        let f = self.k as f64 / s.steps as f64;
        for j in 0..ROBOT_DOF {
            let want = self.seg_start[j] + (s.q[j] - self.seg_start[j]) * f;
            a[j] = ((want - cur[j]) / (VELOCITY_SCALE[j] * CONTROL_DT)).clamp(-1.0, 1.0);
        }
        if self.k >= s.steps {
            self.seg += 1;
            self.k = 0;
        }
        a
    }
}

/// Chain waypoints through IK from a first solution; returns the segments and the worst IK
/// position error.
fn chain(
    waypoints: &[Waypoint],
    first: robot::IkSolution,
    q0: &[f64; ROBOT_DOF],
    transit: bool,
) -> (Vec<Segment>, f64) {
    let mut segments = Vec::with_capacity(waypoints.len() + 1);
    let mut prev = *q0;
    let mut worst: f64 = 0.0;
    for (i, w) in waypoints.iter().enumerate() {
        let sol = if i == 0 {
            first
        } else {
            continuous_ik(&w.pose, &prev, w.yaw_weight)
        };
        if i == 0 && transit {
            // Transit to the island: turn the base in the compact reset posture first, so
            // the arm does not sweep low through the side furniture on its way.
            let mut t = *q0;
            t[0] = sol.q[0];
            t[6] = sol.q[6];
            t[7] = w.grip;
            t[8] = w.grip;
            segments.push(Segment {
                q: t,
                steps: steps_between(q0, &t, 1),
            });
            prev = t;
        }
        worst = worst.max(sol.pos_err);
        let mut q = [0.0; ROBOT_DOF];
        q[..ARM_DOF].copy_from_slice(&sol.q);
        q[7] = w.grip;
        q[8] = w.grip;
        segments.push(Segment {
            q,
            steps: steps_between(&prev, &q, w.min_steps),
        });
        prev = q;
    }
    (segments, worst)
}

/// Control steps to move from `a` to `b` within the plans' speed limit.
fn steps_between(a: &[f64; ROBOT_DOF], b: &[f64; ROBOT_DOF], min_steps: usize) -> usize {
    let mut steps = min_steps.max(1);
    for j in 0..ROBOT_DOF {
        let need =
            ((b[j] - a[j]).abs() / (SPEED * VELOCITY_SCALE[j] * CONTROL_DT) - 1e-9).ceil() as usize;
        steps = steps.max(need);
    }
    steps
}

/// IK for a waypoint that follows `prev`: if the plain solution jumps far in joint space (a
/// different arm configuration, which would sweep the hand off its path), solve again in
/// small steps from `prev` and keep that one when it jumps less and is accurate enough.
fn continuous_ik(target: &Frame, prev: &[f64; ROBOT_DOF], yaw_weight: f64) -> robot::IkSolution {
    let jump = |s: &robot::IkSolution| {
        (0..ARM_DOF)
            .map(|i| (s.q[i] - prev[i]).abs())
            .fold(0.0, f64::max)
    };
    let params = IkParams {
        yaw_weight,
        ..ik_params()
    };
    let plain = robot::solve_ik(target, prev, &params);
    if jump(&plain) < 0.5 {
        return plain;
    }
    let careful = robot::solve_ik(
        target,
        prev,
        &IkParams {
            max_step: 0.03,
            iterations: 400,
            ..params
        },
    );
    if jump(&careful) < jump(&plain) && careful.pos_err < 0.005 {
        careful
    } else {
        plain
    }
}

fn ik_params() -> IkParams {
    IkParams {
        iterations: 100,
        posture_gain: 0.0,
        ..Default::default()
    }
}

/// IK for the first waypoint from a few seeds (turning the base toward the target); the best
/// solution by error, then by distance from the current configuration.
fn first_ik_candidates(target: &Frame, q0: &[f64; ROBOT_DOF]) -> Vec<robot::IkSolution> {
    let az = target.pos.y.atan2(target.pos.x);
    let mut seeds = vec![];
    for (dq1, dq7) in [(0.0, 0.0), (0.0, 1.5), (0.0, -1.5), (0.4, 0.0), (-0.4, 0.0)] {
        let mut seed = *q0;
        seed[0] = (az + dq1).clamp(robot::LIMITS[0].0, robot::LIMITS[0].1);
        seed[6] = (seed[6] + dq7).clamp(robot::LIMITS[6].0, robot::LIMITS[6].1);
        seeds.push(seed);
    }
    // Elbow-up reaching postures (horizontal and downward approach), turned toward the target.
    for base in [
        [0.0, 0.3, 0.0, -1.6, 0.0, 1.9, 0.8],
        [0.0, -0.3, 0.0, -2.2, 0.0, 2.0, 0.8],
        [0.0, 0.5, 0.0, -1.2, 0.0, 1.2, 0.8],
    ] {
        for dq7 in [0.0, 1.57, -1.57] {
            let mut seed = *q0;
            seed[..ARM_DOF].copy_from_slice(&base);
            seed[0] = az.clamp(robot::LIMITS[0].0, robot::LIMITS[0].1);
            seed[6] += dq7;
            seeds.push(seed);
        }
    }
    let mut found: Vec<(f64, robot::IkSolution)> = vec![];
    for seed in seeds {
        let sol = robot::solve_ik(
            target,
            &seed,
            &IkParams {
                iterations: 150,
                posture_gain: 0.0,
                ..Default::default()
            },
        );
        let dist: f64 = (0..ARM_DOF)
            .map(|i| (sol.q[i] - q0[i]).abs())
            .fold(0.0, f64::max);
        let score = sol.pos_err * 200.0 + sol.rot_err * 20.0 + dist;
        let distinct = found
            .iter()
            .all(|(_, f)| (0..ARM_DOF).any(|i| (f.q[i] - sol.q[i]).abs() > 0.2));
        if distinct {
            found.push((score, sol));
        }
    }
    found.sort_by(|a, b| a.0.total_cmp(&b.0));
    found.truncate(4);
    found.into_iter().map(|(_, s)| s).collect()
}

/// The same plan with the hand turned half a turn about its approach axis (the fingers are
/// symmetric, so the task geometry is unchanged; it may save a long wrist rotation).
fn flipped(w: &[Waypoint]) -> Vec<Waypoint> {
    let half = DQuat::from_rotation_z(std::f64::consts::PI);
    w.iter()
        .map(|w| Waypoint {
            pose: Frame {
                pos: w.pose.pos,
                rot: (w.pose.rot * half).normalize(),
            },
            ..*w
        })
        .collect()
}

/// The TCP waypoints of a task.
fn plan(task: Task, k: &Kitchen, v: PlanVariant) -> Vec<Waypoint> {
    match task {
        Task::KnobOn(i) | Task::KnobOff(i) => plan_knob(task, i as usize, k),
        Task::LightOn | Task::LightOff => plan_light(task, k),
        Task::SlideOpen | Task::SlideClose => plan_slide(task, k),
        Task::LeftDoorOpen | Task::RightDoorOpen | Task::MicrowaveOpen => plan_pull(task, k, v),
        Task::LeftDoorClose | Task::RightDoorClose | Task::MicrowaveClose => {
            plan_push_closed(task, k, v)
        }
    }
}

/// Direction (+1 or -1) the task moves its joint.
fn sense(task: Task) -> f64 {
    (task.goal_value() - task.start_value()).signum()
}

fn plan_knob(task: Task, i: usize, k: &Kitchen) -> Vec<Waypoint> {
    let (c, _) = k.joint_axis(i);
    let s = k.layout.island.sign();
    let phi0 = s * std::f64::consts::FRAC_PI_2;
    let sg = sense(task);
    let (r, z) = (0.045, ISLAND_TOP + 0.007);
    let at = |th: f64| {
        let psi = phi0 + th - sg * 0.6;
        DVec3::new(c.x + r * psi.cos(), c.y + r * psi.sin(), z)
    };
    let rot = down(DVec3::Y);
    let th0 = task.start_value();
    let th1 = task.goal_value() + sg * 0.1;
    let mut w = vec![
        wp(at(th0) + DVec3::Z * 0.08, rot, CLOSED, 1),
        wp(at(th0), rot, CLOSED, 2),
        wp(at(th0), rot, CLOSED, 1),
    ];
    for th in sweep(th0, th1, 0.3) {
        w.push(wp(at(th), rot, CLOSED, 1));
    }
    w.push(wp(at(th1), rot, CLOSED, 1));
    w.push(wp(at(th1) + DVec3::Z * 0.08, rot, CLOSED, 2));
    w
}

fn plan_light(task: Task, k: &Kitchen) -> Vec<Waypoint> {
    let (p, _) = k.joint_axis(4);
    let sg = sense(task);
    let z = p.z + 0.045;
    let at = |th: f64| {
        let l = (z - p.z) / th.cos();
        let x_line = p.x + l * th.sin();
        DVec3::new(x_line - sg * (0.008 / th.cos() + 0.022), p.y, z)
    };
    let rot = down(DVec3::Y);
    let th0 = task.start_value();
    let th1 = task.goal_value() + sg * if sg > 0.0 { 0.25 } else { 0.1 };
    let mut w = vec![
        wp(at(th0) + DVec3::Z * 0.1, rot, CLOSED, 1),
        wp(at(th0), rot, CLOSED, 2),
        wp(at(th0), rot, CLOSED, 1),
    ];
    for th in sweep(th0, th1, 0.3) {
        w.push(wp(at(th), rot, CLOSED, 1));
    }
    // Hold the lever against its limit while it settles (a lever let go at speed bounces back),
    // then lift away along the push, off the lever's face rather than back across it.
    w.push(wp(at(th1), rot, CLOSED, LIGHT_HOLD));
    w.push(wp(
        at(th1) + DVec3::Z * 0.1 + DVec3::X * sg * 0.03,
        rot,
        CLOSED,
        2,
    ));
    w
}

fn plan_slide(task: Task, k: &Kitchen) -> Vec<Waypoint> {
    let slot = k.layout.slide_cabinet;
    let mt = slot.mount();
    let d = mt.t * slide_direction(slot);
    let sg = sense(task);
    let b0 = k.handle_position_at(5, task.start_value());
    let depth = -mt.n * 0.023;
    let side = -d * sg * (0.008 + 0.012 + 0.004);
    let rot = facing(mt.n, mt.t);
    let start = b0 + depth + side;
    let travel = (task.goal_value() - task.start_value()) + sg * 0.05;
    let mut w = vec![
        wp(start + mt.n * 0.12, rot, CLOSED, 1),
        wp(start, rot, CLOSED, 2),
    ];
    for x in sweep(0.0, travel, 0.08) {
        w.push(wp(start + d * x, rot, CLOSED, 1));
    }
    w.push(wp(start + d * travel + mt.n * 0.12, rot, CLOSED, 2));
    w
}

/// The door's mount and the direction from its pivot along the closed door.
fn door_geometry(task: Task, k: &Kitchen) -> (usize, crate::layout::Mount, DVec3, f64) {
    let j = task.joint();
    let (mounted, along) = match j {
        6 => (Mounted::HingeCabinet, 1.0),
        7 => (Mounted::HingeCabinet, -1.0),
        _ => (Mounted::Microwave, 1.0),
    };
    let mt = k.layout.slot_of(mounted).mount();
    let (pivot, _) = k.joint_axis(j);
    (j, mt, pivot, along)
}

fn plan_pull(task: Task, k: &Kitchen, v: PlanVariant) -> Vec<Waypoint> {
    let (j, mt, _, _) = door_geometry(task, k);
    let th1 = match j {
        7 => 1.50,
        _ => task.goal_value() * 0.96,
    };
    let at = |th: f64| {
        let r = DQuat::from_rotation_z(th);
        let n = r * mt.n;
        // The hand turns only part of the door angle (the pinch on a vertical bar allows it),
        // which keeps the wrist within reach.
        let rh = DQuat::from_rotation_z(th * v.hand_turn);
        (
            k.handle_position_at(j, th) - n * if j == 8 { 0.03 } else { 0.01 },
            facing(rh * mt.n, DVec3::Z),
            n,
        )
    };
    let (p0, rot0, n0) = at(0.0);
    let mut w = vec![
        wp(p0 + n0 * 0.12, rot0, PREGRASP, 1),
        wp(p0, rot0, PREGRASP, 6),
        wp(p0, rot0, PREGRASP, 2),
        wp(p0, rot0, CLOSED, 3),
    ];
    for th in sweep(0.0, th1, 0.25) {
        let (p, rot, _) = at(th);
        w.push(free_yaw(wp(p, rot, CLOSED, 1)));
    }
    let (p1, rot1, _) = at(th1);
    // Back off along the hand's own axis, so the fingers slide off the bar without dragging it.
    let back = rot1 * DVec3::NEG_Z;
    w.push(free_yaw(wp(p1, rot1, PREGRASP, 2)));
    w.push(free_yaw(wp(p1 + back * 0.12, rot1, PREGRASP, 2)));
    w
}

fn plan_push_closed(task: Task, k: &Kitchen, v: PlanVariant) -> Vec<Waypoint> {
    let (j, mt, pivot, along) = door_geometry(task, k);
    let sg = sense(task);
    // Push the door's outer face above the (horizontal) handle bar, fingers side by side.
    let radius = if j == 8 { 0.2 } else { 0.1 };
    let at = |th: f64| {
        let r = DQuat::from_rotation_z(th);
        let n = r * mt.n;
        let u = r * (mt.t * along);
        let rh = DQuat::from_rotation_z(th * v.push_turn);
        (
            pivot + u * radius - n * 0.002 + DVec3::Z * 0.06,
            facing(rh * mt.n, rh * mt.t),
            n,
        )
    };
    let th0 = task.start_value();
    let th1 = task.goal_value() + sg * 0.3;
    let (p0, rot0, n0) = at(th0);
    // Come round the door's free edge first: the outer face of an open door faces away from
    // the robot, and a straight approach would swing the door further open.
    let width = if j == 8 { 0.30 } else { 0.165 };
    let u0 = DQuat::from_rotation_z(th0) * (mt.t * along);
    let mut round = pivot + u0 * (width + 0.07) + n0 * 0.06;
    if round.z < 0.3 {
        // Low doors: pass above the island's levers.
        round.z += 0.12;
    }
    let mut w = vec![
        wp(round + mt.n * (VIA - 0.12), rot0, CLOSED, 1),
        wp(round, rot0, CLOSED, 1),
        wp(p0 + n0 * 0.08, rot0, CLOSED, 2),
        wp(p0, rot0, CLOSED, 2),
    ];
    for th in sweep(th0, th1, 0.25) {
        let (p, rot, _) = at(th);
        w.push(wp(p, rot, CLOSED, 1));
    }
    let (p1, rot1, n1) = at(th1);
    w.push(wp(p1 + n1 * 0.1, rot1, CLOSED, 2));
    w
}

/// Run one scripted episode; returns (success, solved steps).
pub fn run_episode(task: Task, layout_seed: u64, episode_seed: u64) -> (bool, usize) {
    let r = run_episode_with(task, layout_seed, episode_seed, EnvConfig::default());
    (r.success, r.solved_steps)
}

/// What one scripted episode did.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct EpisodeReport {
    pub success: bool,
    pub solved_steps: usize,
    /// Deepest contact penetration seen after any control step (m).
    pub max_penetration: f64,
    /// The physics diverged (non-finite state).
    pub diverged: bool,
}

/// Run one scripted episode with a given environment configuration.
pub fn run_episode_with(
    task: Task,
    layout_seed: u64,
    episode_seed: u64,
    config: EnvConfig,
) -> EpisodeReport {
    run_episode_variant(
        task,
        layout_seed,
        episode_seed,
        config,
        PlanVariant::DEFAULT,
    )
}

/// Run one scripted episode of a given plan variant.
pub fn run_episode_variant(
    task: Task,
    layout_seed: u64,
    episode_seed: u64,
    config: EnvConfig,
    variant: PlanVariant,
) -> EpisodeReport {
    let mut env = Env::new(task, layout_seed, episode_seed, config);
    run_plan(&mut env, variant)
}

/// The scripted expert with search: try the plan variants in order from the same reset state
/// (the simulator as the model) and keep the first that succeeds; returns that episode's
/// report and the variant's index (or the default plan's report and `None`).
pub fn run_episode_best_of(
    task: Task,
    layout_seed: u64,
    episode_seed: u64,
    config: EnvConfig,
) -> (EpisodeReport, Option<usize>) {
    let mut env = Env::new(task, layout_seed, episode_seed, config);
    let start = env.snapshot();
    let mut first = None;
    for (i, v) in PlanVariant::ALL.iter().enumerate() {
        env.restore(&start);
        let r = run_plan(&mut env, *v);
        if r.success {
            return (r, Some(i));
        }
        first.get_or_insert(r);
    }
    (first.expect("at least one variant"), None)
}

/// Run a plan variant from the environment's current (reset) state to the horizon.
fn run_plan(env: &mut Env, variant: PlanVariant) -> EpisodeReport {
    let mut expert = ScriptedExpert::with_variant(env, variant);
    let mut max_penetration: f64 = 0.0;
    let mut diverged = false;
    while env.t() < env.config().horizon {
        let a = expert.act(env);
        match env.step(&a) {
            Ok(_) => max_penetration = max_penetration.max(env.kitchen().max_penetration()),
            Err(_) => {
                diverged = true;
                break;
            }
        }
    }
    EpisodeReport {
        success: env.success() && !diverged,
        solved_steps: env.solved_steps(),
        max_penetration,
        diverged,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// CI-sized sample: 3 training layouts per task. The measured rate on this sample is
    /// recorded in the crate docs; this guards against regressions below it.
    #[test]
    fn scripted_experts_ci_sample() {
        use rayon::prelude::*;
        let jobs: Vec<(Task, u64)> = Task::ALL
            .iter()
            .flat_map(|&t| (0..3u64).map(move |s| (t, s)))
            .collect();
        let ok: Vec<bool> = jobs
            .par_iter()
            .map(|&(t, s)| run_episode(t, s, s).0)
            .collect();
        let rate = ok.iter().filter(|&&b| b).count() as f64 / ok.len() as f64;
        assert!(
            rate >= 0.8,
            "scripted success on the CI sample fell to {rate:.2}"
        );
        // Every task is solved on at least one of its sampled layouts.
        for t in Task::ALL {
            let solved = jobs.iter().zip(&ok).any(|(&(u, _), &good)| u == t && good);
            assert!(solved, "{t} failed on every sampled layout");
        }
    }

    #[test]
    fn sweep_ends_at_the_target() {
        let v = sweep(0.0, 1.0, 0.3);
        assert_eq!(v.len(), 4);
        assert!((v[3] - 1.0).abs() < 1e-12);
    }
}
