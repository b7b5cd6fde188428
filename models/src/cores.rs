//! Where a long training runs its steps. A training hands each step to a [`Cores`], which picks the threads it
//! runs on; the worker lends a job the cores of its idle slots this way, step by step, so a lone encoder
//! training uses the whole machine and shrinks back to its slot's share the moment another job starts.

/// Runs one step of a training on threads of its choosing (a rayon pool it installs), or on the caller's.
pub trait Cores: Sync {
    fn run(&self, step: &mut (dyn FnMut() + Send));
}

/// Runs every step on the calling thread (and whatever rayon pool the caller is in).
#[derive(Clone, Copy, Debug, Default)]
pub struct InPlace;

impl Cores for InPlace {
    fn run(&self, step: &mut (dyn FnMut() + Send)) {
        step()
    }
}

/// Runs every step in one rayon pool of a fixed size (benchmarks and tests that pin a thread count).
pub struct Fixed(rayon::ThreadPool);

impl Fixed {
    pub fn new(threads: usize) -> Result<Fixed, rayon::ThreadPoolBuildError> {
        rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .map(Fixed)
    }
}

impl Cores for Fixed {
    fn run(&self, step: &mut (dyn FnMut() + Send)) {
        self.0.install(step)
    }
}

/// Runs `f` as one step on `cores` and returns what it returned.
pub fn step<R: Send>(cores: &dyn Cores, mut f: impl FnMut() -> R + Send) -> R {
    let mut out = None;
    cores.run(&mut || out = Some(f()));
    out.expect("a Cores runs the step it is given")
}
