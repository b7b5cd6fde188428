use cacti_sim::kitchen::{Kitchen, PhysicsConfig};
use cacti_sim::layout::Layout;
use cacti_sim::robot::RESET_POSE;
use std::time::Instant;

#[test]
#[ignore]
fn probe() {
    for (dt, it) in [
        (0.002f32, 4usize),
        (0.01, 4),
        (0.02, 4),
        (0.02, 2),
        (0.04, 4),
        (0.08, 4),
    ] {
        let mut k = Kitchen::new(
            Layout::from_seed(3),
            PhysicsConfig {
                dt,
                solver_iterations: it,
                ..Default::default()
            },
        );
        let n = (4.0 / dt) as usize;
        let t0 = Instant::now();
        let mut max_err: f64 = 0.0;
        let mut q_t = RESET_POSE;
        for s in 0..n {
            let time = s as f64 * dt as f64;
            let mut qd = [0.0; 9];
            for j in 0..7 {
                qd[j] = 0.8 * (time * 2.0 + j as f64).sin();
                q_t[j] += qd[j] * dt as f64;
            }
            k.set_robot_targets(&q_t, &qd);
            k.step_physics();
            let q = k.robot_q();
            for j in 0..7 {
                max_err = max_err.max((q[j] - q_t[j]).abs());
            }
        }
        let el = t0.elapsed().as_secs_f64();
        println!(
            "dt {dt} it {it}: {:.0} steps/s, max track err {:.4} finite {} q {:?}",
            n as f64 / el,
            max_err,
            k.is_finite(),
            &k.robot_q()[..3]
        );
    }
}
