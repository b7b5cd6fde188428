//! `worker bench ...`: benchmarks of what jobs run on (the kitchen simulator and its scripted experts).

#[derive(clap::Subcommand, Debug, Clone)]
pub enum BenchCmd {
    /// Control steps per second of the kitchen: one environment on one core, then a VecEnv on all cores.
    Sim {
        /// Seconds measured per phase.
        #[arg(long, default_value_t = 5.0)]
        seconds: f64,
    },
    /// NPG experts on a sample of (task, layout) pairs: success, iterations and core-seconds per task.
    Expert {
        /// Recipe: `fast` (scripted demos + BC + NPG) or `reference` (mjrl NPG with CACTI's settings).
        #[arg(long, default_value = "fast")]
        preset: String,
        /// Layouts per task (the first training seeds).
        #[arg(long, default_value_t = 1)]
        layouts: u64,
        /// Only these tasks (comma-separated names); default all 18.
        #[arg(long, value_delimiter = ',')]
        tasks: Vec<String>,
    },
    /// Scripted controllers over 18 tasks x N layouts: the success table.
    Scripted {
        #[arg(long, default_value_t = 20)]
        layouts: usize,
    },
}

pub fn run(cmd: BenchCmd) -> Result<(), String> {
    match cmd {
        BenchCmd::Expert {
            preset,
            layouts,
            tasks,
        } => {
            let cfg = match preset.as_str() {
                "fast" => cacti_models::ExpertConfig::fast(),
                "reference" => cacti_models::ExpertConfig::reference(),
                other => return Err(format!("unknown --preset `{other}`: use fast or reference")),
            };
            if layouts == 0 {
                return Err("--layouts must be at least 1".into());
            }
            let mut chosen = Vec::new();
            for name in &tasks {
                chosen.push(crate::jobs::expert::parse_task(name).map_err(|e| e.to_string())?);
            }
            if chosen.is_empty() {
                chosen = cacti_sim::Task::ALL.to_vec();
            }
            let pairs: Vec<(cacti_sim::Task, u64)> = chosen
                .iter()
                .flat_map(|&t| (0..layouts).map(move |i| (t, cacti_sim::TRAIN_SEEDS.start + i)))
                .collect();
            let report = cacti_models::bench::run_expert_bench(&pairs, &cfg);
            println!("{report}");
            Ok(())
        }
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
