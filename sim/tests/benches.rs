//! Benchmarks as ignored tests: `cargo test --release -p cacti-sim --test benches -- --ignored --nocapture`.

#[test]
#[ignore]
fn sim_bench() {
    println!("{}", cacti_sim::bench::run_sim_bench(3.0));
}

#[test]
#[ignore]
fn scripted_bench_full() {
    let r = cacti_sim::bench::run_scripted_bench(20);
    println!("{r}");
}
