//! Bench stages: DAGs of synthetic jobs (`bench.noop`, `bench.sleep`, `bench.busy`) for exercising and measuring the
//! scheduler. Each `[[bench.stages]]` entry is one stage of the plan.

use crate::compile::dag::{Gate, MAX_EDGES, MAX_JOBS, PlanCtx};
use crate::compile::locate::{Seg, key_path};
use crate::compile::section::{BenchSection, BenchStage, BenchWork, CampaignFile, DepPattern};
use cacti_core::params::{BenchParams, Job};
use std::collections::{HashMap, HashSet};

pub(crate) fn validate(bench: &BenchSection, f: &CampaignFile) -> Result<(), (Vec<Seg>, String)> {
    let k = key_path;
    if bench.stages.is_empty() {
        return Err((
            k(&["bench", "stages"]),
            "needs at least one [[bench.stages]]".into(),
        ));
    }
    let mut seen: HashMap<&str, usize> = HashMap::new();
    let (mut jobs, mut edges) = (0u64, 0u64);
    for (i, st) in bench.stages.iter().enumerate() {
        let at = |key: &str| {
            vec![
                Seg::Key("bench".into()),
                Seg::Key("stages".into()),
                Seg::Index(i),
                Seg::Key(key.into()),
            ]
        };
        let valid_name = !st.name.is_empty()
            && st.name.len() <= 64
            && st
                .name
                .chars()
                .all(|c| c.is_ascii_alphanumeric() || c == '_' || c == '-');
        if !valid_name {
            return Err((
                at("name"),
                "must be 1 to 64 characters of [A-Za-z0-9_-]".into(),
            ));
        }
        if f.collect.is_some() && st.name == "collect" {
            return Err((
                at("name"),
                "`collect` is the name of the [collect] stage".into(),
            ));
        }
        if seen.contains_key(st.name.as_str()) {
            return Err((at("name"), format!("stage `{}` is defined twice", st.name)));
        }
        if st.count == 0 || st.count > MAX_JOBS {
            return Err((at("count"), format!("must be between 1 and {MAX_JOBS}")));
        }
        if st.duration_ms > 3_600_000 {
            return Err((
                at("duration_ms"),
                "must be at most 3600000 (one hour)".into(),
            ));
        }
        if st.work == BenchWork::Noop && st.duration_ms != 0 {
            return Err((
                at("duration_ms"),
                "a noop stage takes no duration (use work = \"sleep\" or \"busy\")".into(),
            ));
        }
        if !(0.0..=1.0).contains(&st.fail_prob) {
            return Err((at("fail_prob"), "must be a probability in [0, 1]".into()));
        }
        if st.artifact_bytes > 256 * 1024 * 1024 {
            return Err((
                at("artifact_bytes"),
                "must be at most 268435456 (256 MiB)".into(),
            ));
        }
        if let Some(g) = st.gate_min_score
            && !(0.0..=1.0).contains(&g)
        {
            return Err((at("gate_min_score"), "must be in [0, 1]".into()));
        }
        if let Some(m) = st.max_attempts
            && !(1..=100).contains(&m)
        {
            return Err((at("max_attempts"), "must be between 1 and 100".into()));
        }
        let mut dup = HashSet::new();
        for (j, d) in st.depends_on.iter().enumerate() {
            let mut p = at("depends_on");
            p.push(Seg::Index(j));
            let Some(&di) = seen.get(d.as_str()) else {
                let msg = if bench.stages.iter().any(|s| &s.name == d) {
                    format!(
                        "stage `{d}` is defined later: a stage may only depend on stages above it"
                    )
                } else {
                    format!("no stage is named `{d}`")
                };
                return Err((p, msg));
            };
            if !dup.insert(d) {
                return Err((p, format!("stage `{d}` is listed twice")));
            }
            let dep_count = bench.stages[di].count;
            edges += match st.deps {
                DepPattern::Each => st.count,
                DepPattern::All => st.count.saturating_mul(dep_count),
            };
        }
        jobs += st.count;
        if jobs > MAX_JOBS {
            return Err((
                at("count"),
                format!("the campaign would plan more than {MAX_JOBS} jobs"),
            ));
        }
        if edges > MAX_EDGES {
            return Err((
                at("deps"),
                format!("the campaign would plan more than {MAX_EDGES} dependency edges"),
            ));
        }
        seen.insert(&st.name, i);
    }
    Ok(())
}

/// One stage of `count` jobs per `[[bench.stages]]` entry, depending on the named earlier bench stages.
pub fn plan(bench: &BenchSection, _f: &CampaignFile, ctx: &mut PlanCtx) {
    // first job index of each bench stage, and its count
    let mut ranges: Vec<(String, u32, u32)> = Vec::new();
    for st in &bench.stages {
        // bench stages named like the collect stage are refused by validation
        let stage = ctx.begin_stage(&st.name);
        let start = ctx.jobs.len() as u32;
        plan_stage(bench.seed, st, stage, &ranges, ctx);
        ranges.push((st.name.clone(), start, st.count as u32));
    }
}

fn plan_stage(
    seed: u64,
    st: &BenchStage,
    stage: u16,
    ranges: &[(String, u32, u32)],
    ctx: &mut PlanCtx,
) {
    let dep_ranges: Vec<(u32, u32)> = st
        .depends_on
        .iter()
        .filter_map(|d| ranges.iter().find(|r| &r.0 == d).map(|r| (r.1, r.2)))
        .collect();
    let gate = st.gate_min_score.map(|min| Gate {
        metric: "score".into(),
        min,
    });
    let max_attempts = st.max_attempts.unwrap_or(ctx.default_attempts);
    for i in 0..st.count {
        let params = BenchParams {
            seed,
            stage: st.name.clone(),
            index: i,
            duration_ms: st.duration_ms,
            fail_prob: st.fail_prob,
            artifact_bytes: st.artifact_bytes,
        };
        let mut deps = Vec::new();
        for &(start, count) in &dep_ranges {
            match st.deps {
                DepPattern::Each => deps.push(start + (i % count as u64) as u32),
                DepPattern::All => deps.extend(start..start + count),
            }
        }
        ctx.add(
            stage,
            Job::Bench(st.work, params),
            deps,
            max_attempts,
            gate.clone(),
        );
    }
}
