//! Benchmarks and the full scripted-expert run as ignored tests:
//! `cargo test --release -p cacti-sim --test benches -- --ignored --nocapture`.

#[test]
#[ignore]
fn sim_bench() {
    println!("{}", cacti_sim::bench::run_sim_bench(3.0));
}

/// The bar: every task at >= 90% over 20 layouts, for the scripted expert that
/// searches over its plan variants (the single default plan alone is below the bar on three
/// door tasks; the table prints both).
#[test]
#[ignore]
fn scripted_bench_full() {
    let r = cacti_sim::bench::run_scripted_bench(20);
    println!("{r}");
    assert!(
        r.min_success() >= 0.9,
        "scripted_success_min={:.3}",
        r.min_success()
    );
}

/// Physics substeps per 80 ms control step: speed (one env, one core) and stability (scripted
/// success, deepest contact penetration, diverged episodes) for each choice.
#[test]
#[ignore]
fn substep_study() {
    use cacti_sim::EnvConfig;
    for (substeps, iters) in [(1, 4), (2, 4), (4, 4), (4, 2), (8, 4), (16, 4)] {
        let config = EnvConfig {
            substeps,
            solver_iterations: iters,
            ..Default::default()
        };
        let speed = cacti_sim::bench::run_sim_bench_with(1.5, config);
        let (r, pen, div) = cacti_sim::bench::run_scripted_bench_with(10, config);
        let total: usize = r.rows.iter().map(|x| x.1).sum();
        println!(
            "substeps={substeps} dt_ms={:.1} solver_iters={iters} steps_per_s_core={:.0} scripted={total}/{} min={:.2} max_penetration_mm={:.1} diverged={div}",
            80.0 / substeps as f64,
            speed.steps_per_s_core,
            r.rows.len() * 10,
            r.min_success(),
            pen * 1000.0
        );
    }
}
