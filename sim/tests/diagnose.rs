//! Diagnostics for the scripted experts (ignored): per task and layout, success, solved steps,
//! planned steps, worst IK error and which DoFs missed. `SEEDS=0,1 TASK=micro V=1 cargo test
//! --release -p cacti-sim --test diagnose -- --ignored --nocapture`.

use cacti_sim::kitchen::{DOF_RANGE, OBJECT_DOF_NAMES};
use cacti_sim::scripted::ScriptedExpert;
use cacti_sim::{Env, Task};

#[test]
#[ignore]
fn diagnose() {
    let seeds: Vec<u64> = std::env::var("SEEDS")
        .ok()
        .map(|s| s.split(',').map(|x| x.parse().unwrap()).collect())
        .unwrap_or(vec![0, 1, 2]);
    let filter = std::env::var("TASK").ok();
    let verbose = std::env::var("V").is_ok();
    let mut total = 0;
    let mut good = 0;
    for t in Task::ALL {
        if let Some(f) = &filter {
            if !t.name().starts_with(f.as_str()) {
                continue;
            }
        }
        let mut line = format!("{:12}", t.name());
        for &s in &seeds {
            let mut env = Env::new(t, s, s, Default::default());
            let mut ex = ScriptedExpert::new(&env);
            let mut bad = String::new();
            if verbose {
                let st: Vec<usize> = ex.segments().iter().map(|s| s.steps).collect();
                println!("segments {st:?}");
                let q0 = env.q_target();
                for seg in ex.segments().iter().take(2) {
                    let d: Vec<String> =
                        (0..9).map(|i| format!("{:.2}", seg.q[i] - q0[i])).collect();
                    println!("  dq {}", d.join(" "));
                }
            }
            for step in 0..50 {
                let a = ex.act(&env);
                let r = env.step(&a).unwrap();
                if verbose {
                    let d = env.object_dofs();
                    let q = env.kitchen().robot_q();
                    let qt = env.q_target();
                    let errs: Vec<String> =
                        (0..9).map(|i| format!("{:.2}", qt[i] - q[i])).collect();
                    let tcp = env.kitchen().tcp_position();
                    let moved: Vec<String> = (0..9)
                        .filter(|&i| i != t.joint() && (d[i] - env.goal()[i]).abs() > 0.02)
                        .map(|i| format!("{}:{:.2}", OBJECT_DOF_NAMES[i], d[i]))
                        .collect();
                    if std::env::var("Q").is_ok() {
                        let qs: Vec<String> = q.iter().map(|v| format!("{v:.2}")).collect();
                        print!("q[{}] ", qs.join(" "));
                    }
                    print!(
                        "{moved:?} {:?}",
                        env.kitchen()
                            .contacts()
                            .iter()
                            .map(|c| format!("{:?}-{:?}:{:.3}", c.0, c.1, c.2))
                            .collect::<Vec<_>>()
                    );
                    println!(
                        "  t{step} q{:.2} tcp-handle {:.3} rew {:.2} tcp {:.2} {:.2} {:.2} err {}",
                        d[t.joint()],
                        r.info.tcp_to_handle,
                        r.reward,
                        tcp.x,
                        tcp.y,
                        tcp.z,
                        errs.join(" ")
                    );
                }
            }
            let d = env.object_dofs();
            let g = env.goal();
            for i in 0..15 {
                if (d[i] - g[i]).abs() >= 0.15 * DOF_RANGE[i] {
                    bad += &format!("{}={:.2}/{:.2} ", OBJECT_DOF_NAMES[i], d[i], g[i]);
                }
            }
            total += 1;
            if env.success() {
                good += 1;
            }
            let l = env.layout();
            line += &format!(
                " | {}{}({} ik{:.3}) {}",
                if env.success() { "+" } else { "-" },
                env.solved_steps(),
                ex.planned_steps(),
                ex.worst_ik_error,
                bad
            );
            if !env.success() {
                line += &format!(
                    "[isl {:?} sc {:?} hc {:?} mw {:?}]",
                    l.island,
                    (
                        l.slide_cabinet.wall,
                        l.slide_cabinet.column,
                        l.slide_cabinet.level
                    ),
                    (
                        l.hinge_cabinet.wall,
                        l.hinge_cabinet.column,
                        l.hinge_cabinet.level
                    ),
                    (l.microwave.wall, l.microwave.column, l.microwave.level)
                );
            }
        }
        println!("{line}");
    }
    println!("TOTAL {good}/{total}");
}
