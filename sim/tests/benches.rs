//! Benchmarks and the full scripted-expert run as ignored tests:
//! `cargo test --release -p cacti-sim --test benches -- --ignored --nocapture`.

#[test]
#[ignore]
fn sim_bench() {
    println!("{}", cacti_sim::bench::run_sim_bench(3.0));
}

/// The bar: every task at >= 90% over 20 layouts. (Not yet met for the door-opening
/// tasks; see the crate docs for the measured table.)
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
