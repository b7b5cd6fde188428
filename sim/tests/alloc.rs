//! Allocations in the warm control-step loop: a counting global allocator around 100 steps
//! of one environment (its own test binary, so the allocator affects nothing else).

use cacti_sim::{Env, EnvConfig, Task};
use std::alloc::{GlobalAlloc, Layout, System};
use std::sync::atomic::{AtomicUsize, Ordering};

struct Counting;
static ALLOCS: AtomicUsize = AtomicUsize::new(0);

unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, l: Layout) -> *mut u8 {
        ALLOCS.fetch_add(1, Ordering::Relaxed);
        unsafe { System.alloc(l) }
    }
    unsafe fn dealloc(&self, p: *mut u8, l: Layout) {
        unsafe { System.dealloc(p, l) }
    }
    unsafe fn realloc(&self, p: *mut u8, l: Layout, n: usize) -> *mut u8 {
        ALLOCS.fetch_add(1, Ordering::Relaxed);
        unsafe { System.realloc(p, l, n) }
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

#[test]
fn warm_step_loop_allocations() {
    let mut env = Env::new(
        Task::MicrowaveOpen,
        2,
        0,
        EnvConfig {
            horizon: 1000,
            ..Default::default()
        },
    );
    let action =
        |t: usize| -> [f64; 9] { std::array::from_fn(|i| (0.3 * t as f64 + i as f64).sin()) };
    for t in 0..100 {
        env.step(&action(t)).unwrap();
    }
    let before = ALLOCS.load(Ordering::Relaxed);
    for t in 100..200 {
        env.step(&action(t)).unwrap();
    }
    let per_step = (ALLOCS.load(Ordering::Relaxed) - before) as f64 / 100.0;
    println!("allocations per warm control step: {per_step:.2}");
    // Our control code allocates nothing per step; what is counted here is rapier 0.36's
    // pipeline, which makes ~20 small allocations per physics step even idle and ~60 with
    // the arm moving and touching things (see `physics_step_allocations`). Guard against a
    // regression beyond that level.
    assert!(per_step <= 400.0, "{per_step} allocations per step");
}

#[test]
fn physics_step_allocations() {
    use cacti_sim::kitchen::{Kitchen, PhysicsConfig};
    let mut k = Kitchen::new(cacti_sim::Layout::from_seed(2), PhysicsConfig::default());
    for _ in 0..100 {
        k.step_physics();
    }
    let before = ALLOCS.load(Ordering::Relaxed);
    for _ in 0..100 {
        k.step_physics();
    }
    println!(
        "allocations per physics step (arm idle): {:.2}",
        (ALLOCS.load(Ordering::Relaxed) - before) as f64 / 100.0
    );
}
