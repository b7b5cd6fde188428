//! `worker bench ...`: benchmarks of what jobs run on (the kitchen simulator and its scripted experts).

#[derive(clap::Subcommand, Debug, Clone)]
pub enum BenchCmd {
    /// Control steps per second of the kitchen: one environment on one core, then a VecEnv on all cores.
    Sim {
        /// Seconds measured per phase.
        #[arg(long, default_value_t = 5.0)]
        seconds: f64,
    },
    /// Scripted controllers over 18 tasks x N layouts: the success table.
    Scripted {
        #[arg(long, default_value_t = 20)]
        layouts: usize,
    },
}

pub fn run(cmd: BenchCmd) -> Result<(), String> {
    match cmd {
        BenchCmd::Sim { seconds } => {
            if !(seconds.is_finite() && seconds > 0.0) {
                return Err("--seconds must be positive".into());
            }
            let report = cacti_sim::bench::run_sim_bench(seconds);
            println!("{report}");
            Ok(())
        }
        BenchCmd::Scripted { layouts } => {
            if layouts == 0 {
                return Err("--layouts must be at least 1".into());
            }
            let report = cacti_sim::bench::run_scripted_bench(layouts);
            println!("{report}");
            Ok(())
        }
    }
}
