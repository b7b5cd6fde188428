//! Kitchen expert runs (ignored: minutes of CPU). `EXPERT_PAIRS="micro_open:3,light_on:8"`
//! picks pairs (default: the 18-pair default sample), `EXPERT_PRESET=reference|fast`
//! the config (default fast), `EXPERT_CONFIG='{"trajectories": 20}'` JSON overrides on top.
//!
//! cargo test --release -p cacti-models --test expert_bench -- --ignored --nocapture

use cacti_models::ExpertConfig;
use cacti_models::bench::{default_pairs, run_expert_bench};
use cacti_sim::Task;

fn config() -> ExpertConfig {
    let base = match std::env::var("EXPERT_PRESET").as_deref() {
        Ok("reference") => ExpertConfig::reference(),
        _ => ExpertConfig::fast(),
    };
    let mut v = serde_json::to_value(base).unwrap();
    if let Ok(o) = std::env::var("EXPERT_CONFIG") {
        let o: serde_json::Value = serde_json::from_str(&o).unwrap();
        for (k, x) in o.as_object().unwrap() {
            v[k] = x.clone();
        }
    }
    let c: ExpertConfig = serde_json::from_value(v).unwrap();
    c.validate().unwrap();
    c
}

fn pairs() -> Vec<(Task, u64)> {
    match std::env::var("EXPERT_PAIRS") {
        Ok(s) => s
            .split(',')
            .map(|p| {
                let (t, l) = p.split_once(':').unwrap();
                (t.parse().unwrap(), l.parse().unwrap())
            })
            .collect(),
        Err(_) => default_pairs(),
    }
}

#[test]
#[ignore]
fn expert_bench() {
    let cfg = config();
    println!("config: {}", serde_json::to_string(&cfg).unwrap());
    let report = run_expert_bench(&pairs(), &cfg, 0);
    println!("{report}");
}

#[test]
#[ignore]
fn expert_curve() {
    let cfg = config();
    for (t, l) in pairs() {
        let r = cacti_models::train_expert(&cfg, t, l, 0, &mut |s| {
            println!(
                "{t}:{l} it {:>3} ret {:>8.2} train {:.2} eval {:?} kl {:.4} core_s {:.1}",
                s.iteration,
                s.mean_return,
                s.train_success.unwrap_or(f64::NAN),
                s.eval_success,
                s.kl,
                s.core_seconds
            );
            true
        })
        .unwrap();
        println!(
            "{t}:{l} => success {:.3} (selected at {:.3}) accepted {} iters {} demo_ok {:?} core_s {:.1} wall_s {:.1}",
            r.eval_success,
            r.selection_success,
            r.accepted,
            r.iterations,
            r.demo_success,
            r.core_seconds,
            r.wall_seconds
        );
    }
}

/// Evaluating one policy on the same episode seeds twice gives the same success; on other
/// seeds, a binomially consistent one.
#[test]
#[ignore]
fn eval_consistency() {
    use cacti_models::expert::KitchenBatch;
    use cacti_models::rng::mix;
    use cacti_models::rollout::collect;
    let cfg = config();
    for (t, l) in pairs() {
        let r = cacti_models::train_expert(&cfg, t, l, 0, &mut |_| true).unwrap();
        let p = cacti_models::load_policy(&r.weights).unwrap();
        let mut env = KitchenBatch::new(t, l, 30, Default::default());
        let mut rates = vec![];
        for set in [2u64, 5, 2, 6, 7, 8] {
            let seeds: Vec<u64> = (0..30).map(|i| mix(&[0, set, i])).collect();
            rates.push(collect(&p, &mut env, &seeds, None).success_rate());
        }
        let mut fresh = KitchenBatch::new(t, l, 30, Default::default());
        let seeds: Vec<u64> = (0..30).map(|i| mix(&[0, 2, i])).collect();
        let again = collect(&p, &mut fresh, &seeds, None).success_rate();
        println!(
            "{t}:{l} selection {:.3} final {:.3} | sets 2,5,2,6,7,8: {rates:?} | set 2 on a new batch {again:.3}",
            r.selection_success, r.eval_success
        );
    }
}

/// Success of the noisy scripted demos (the cloning data) per pair and plan variant:
/// `EXPERT_PAIRS=light_on:2 DEMO_NOISE=0.1 ... --test expert_bench demo_quality`.
#[test]
#[ignore]
fn demo_quality() {
    use cacti_models::expert::collect_demos;
    use cacti_sim::scripted::PlanVariant;
    let noise: f64 = std::env::var("DEMO_NOISE")
        .map(|s| s.parse().unwrap())
        .unwrap_or(0.1);
    let seeds: Vec<u64> = (0..60).collect();
    for (t, l) in pairs() {
        let rates: Vec<String> = PlanVariant::ALL
            .iter()
            .map(|&v| {
                let (_, _, clean) =
                    collect_demos(t, l, v, &seeds[..20], 0.0, Default::default(), None);
                let (_, _, noisy) = collect_demos(t, l, v, &seeds, noise, Default::default(), None);
                format!("{clean:.2}/{noisy:.2}")
            })
            .collect();
        println!("{t}:{l} noiseless/noisy per variant: {}", rates.join(" "));
    }
}
