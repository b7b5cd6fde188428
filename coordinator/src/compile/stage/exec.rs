//! `[[exec]]` stages: a researcher's own command over the output artifacts of an earlier stage. Validation checks
//! every field (the stage it follows and the kinds that stage plans, the command, the environment, the working
//! files against those sent with the campaign, the limits and the resources); planning adds one `exec` job per
//! input job, one fan-in job, or `jobs = N` jobs over contiguous slices of the inputs, after every built-in stage
//! (but those that augment recorded demonstrations or write an encoder's weights: planned before compress).

use crate::compile::checks::valid_name;
use crate::compile::dag::{Gate, PlanCtx};
use crate::compile::locate::Seg;
use crate::compile::section::{CampaignFile, ExecSection, JobsMode, JobsSection};
use cacti_core::Resources;
use cacti_core::params::{ExecCommand, ExecParams, FileRef, JobKind};
use std::collections::{BTreeMap, HashSet};

/// The working files sent with a campaign, by their path relative to the campaign file.
pub type WorkingFiles = BTreeMap<String, FileRef>;

/// The working files of (path, bytes) pairs, hashed.
pub fn working_files<'a>(files: impl IntoIterator<Item = (&'a str, &'a [u8])>) -> WorkingFiles {
    use sha2::{Digest, Sha256};
    files
        .into_iter()
        .map(|(path, bytes)| {
            let r = FileRef {
                path: path.to_string(),
                sha256: hex::encode(Sha256::digest(bytes)),
                size: bytes.len() as u64,
            };
            (path.to_string(), r)
        })
        .collect()
}

/// Stage names the built-in stages plan under (an exec stage may not take one).
const BUILT_IN: [&str; 7] = [
    "collect", "augment", "compress", "train", "eval", "controls", "probe",
];
/// Longest command, environment value and parameters table, in bytes.
const MAX_TEXT: usize = 64 * 1024;
const MAX_FILES: usize = 256;
/// Most jobs one exec stage plans.
const MAX_EXEC_JOBS: u32 = 100_000;

fn at(i: usize, key: &str) -> Vec<Seg> {
    vec![Seg::Key("exec".into()), Seg::Index(i), Seg::Key(key.into())]
}

fn at_item(i: usize, key: &str, j: usize) -> Vec<Seg> {
    let mut p = at(i, key);
    p.push(Seg::Index(j));
    p
}

/// The kinds of job a stage of this name plans, when the file has such a stage before exec stage `i`.
fn stage_kinds(f: &CampaignFile, i: usize, name: &str) -> Option<Vec<JobKind>> {
    let present = |b: bool, kinds: &[JobKind]| b.then(|| kinds.to_vec());
    let built_in = match name {
        "collect" => match &f.collect {
            Some(c) if c.demonstrations.is_some() => Some(vec![JobKind::ImportDemos]),
            Some(_) => Some(vec![JobKind::TrainExpert]),
            None => None,
        },
        "augment" => present(f.augment.is_some(), &[JobKind::Render]),
        // recorded demonstrations: compress embeds demo files, and eval scores the policies offline
        "compress" if f.recorded() => present(
            f.compress.is_some(),
            &[JobKind::TrainEncoder, JobKind::EmbedDemos],
        ),
        "eval" if f.recorded() => present(f.train.is_some(), &[JobKind::EvalOffline]),
        "compress" => present(
            f.compress.is_some(),
            &[JobKind::TrainEncoder, JobKind::Embed],
        ),
        "train" => present(f.train.is_some(), &[JobKind::TrainBc]),
        "eval" => present(f.eval.is_some(), &[JobKind::Eval]),
        "probe" => present(f.compress.is_some() && !f.recorded(), &[JobKind::Probe]),
        _ => None,
    };
    if built_in.is_some() {
        return built_in;
    }
    if let Some(b) = &f.bench
        && let Some(st) = b.stages.iter().find(|s| s.name == name)
    {
        return Some(vec![JobKind::Bench(st.work)]);
    }
    f.exec[..i]
        .iter()
        .any(|e| e.name == name)
        .then(|| vec![JobKind::Exec])
}

/// The resources one job of a stage asks for, from its `cpus`, `memory_gb` and `gpus` keys.
pub(crate) fn needs(
    cpus: Option<u32>,
    memory_gb: Option<f64>,
    gpus: Option<u32>,
) -> Result<Resources, (&'static str, String)> {
    if let Some(c) = cpus
        && !(1..=4096).contains(&c)
    {
        return Err(("cpus", "must be between 1 and 4096".into()));
    }
    if let Some(g) = gpus
        && g > 64
    {
        return Err(("gpus", "must be at most 64".into()));
    }
    let memory_mb = match memory_gb {
        None => 0,
        Some(m) if m.is_finite() && m > 0.0 && m <= 65_536.0 => (m * 1024.0).ceil() as u64,
        Some(_) => {
            return Err((
                "memory_gb",
                "must be a number of GiB above 0 and at most 65536".into(),
            ));
        }
    };
    Ok(Resources {
        cpus: cpus.unwrap_or(0),
        memory_mb,
        gpus: gpus.unwrap_or(0),
    })
}

/// A working file's path: relative, plain components, no way out of the working directory.
fn valid_path(p: &str) -> Result<(), String> {
    if p.is_empty() || p.len() > 255 {
        return Err("must be 1 to 255 characters".into());
    }
    if p.starts_with('/') || p.contains('\\') {
        return Err(format!(
            "`{p}` must be a path relative to the campaign file (with `/` between its parts)"
        ));
    }
    if p.split('/')
        .any(|c| c.is_empty() || c == "." || c == ".." || c.chars().any(char::is_control))
    {
        return Err(format!(
            "`{p}` must not have empty, `.` or `..` parts: a working file stays inside the job's directory"
        ));
    }
    Ok(())
}

fn valid_env_key(k: &str) -> bool {
    let mut c = k.chars();
    c.next()
        .is_some_and(|f| f.is_ascii_alphabetic() || f == '_')
        && c.all(|ch| ch.is_ascii_alphanumeric() || ch == '_')
        && k.len() <= 128
}

pub(crate) fn validate(f: &CampaignFile, files: &WorkingFiles) -> Result<(), (Vec<Seg>, String)> {
    let mut names = HashSet::new();
    for (i, e) in f.exec.iter().enumerate() {
        validate_one(f, i, e, files)?;
        if !names.insert(e.name.as_str()) {
            return Err((
                at(i, "name"),
                format!("exec stage `{}` is defined twice", e.name),
            ));
        }
    }
    Ok(())
}

fn validate_one(
    f: &CampaignFile,
    i: usize,
    e: &ExecSection,
    files: &WorkingFiles,
) -> Result<(), (Vec<Seg>, String)> {
    if !valid_name(&e.name) {
        return Err((
            at(i, "name"),
            "must be 1 to 64 characters of [A-Za-z0-9_-]".into(),
        ));
    }
    let bench_names = f
        .bench
        .iter()
        .flat_map(|b| b.stages.iter().map(|s| s.name.as_str()));
    if BUILT_IN.contains(&e.name.as_str()) || bench_names.clone().any(|n| n == e.name) {
        return Err((
            at(i, "name"),
            format!("`{}` is the name of another stage", e.name),
        ));
    }
    match (&e.after, &e.kind) {
        (Some(after), kind) => {
            let Some(kinds) = stage_kinds(f, i, after) else {
                let later = f.exec[i + 1..].iter().any(|x| &x.name == after);
                let msg = if after == &e.name {
                    "a stage cannot follow itself".to_string()
                } else if later {
                    format!(
                        "exec stage `{after}` is defined later: a stage follows only stages above it"
                    )
                } else {
                    format!(
                        "no stage `{after}` in this campaign (a built-in stage the file has, a bench stage, or an \
                         earlier [[exec]] stage)"
                    )
                };
                return Err((at(i, "after"), msg));
            };
            if let Some(k) = kind
                && !kinds.iter().any(|x| x.name() == k)
            {
                let known: Vec<&str> = kinds.iter().map(|k| k.name()).collect();
                return Err((
                    at(i, "kind"),
                    format!(
                        "stage `{after}` plans no `{k}` jobs (it plans {})",
                        known.join(", ")
                    ),
                ));
            }
        }
        (None, Some(_)) => {
            return Err((
                at(i, "kind"),
                "needs `after`: the stage whose jobs of this kind are the inputs".into(),
            ));
        }
        (None, None) => {
            if e.jobs == Some(JobsSection::Mode(JobsMode::Each)) {
                return Err((
                    at(i, "jobs"),
                    "`each` needs `after` (one job per input job); without inputs give a number of jobs"
                        .into(),
                ));
            }
        }
    }
    if let Some(JobsSection::Count(n)) = e.jobs
        && !(1..=MAX_EXEC_JOBS).contains(&n)
    {
        return Err((
            at(i, "jobs"),
            format!("must be between 1 and {MAX_EXEC_JOBS}"),
        ));
    }
    validate_command(i, &e.command)?;
    for (k, v) in &e.env {
        if !valid_env_key(k) {
            return Err((
                at(i, "env"),
                format!("`{k}` is not a variable name ([A-Za-z_][A-Za-z0-9_]*)"),
            ));
        }
        if k.starts_with("CACTI_") {
            return Err((
                at(i, "env"),
                format!("`{k}`: names starting with CACTI_ are the worker's to set"),
            ));
        }
        if v.len() > MAX_TEXT || v.contains('\0') {
            return Err((
                at(i, "env"),
                format!("the value of `{k}` must be at most {MAX_TEXT} bytes, without NUL"),
            ));
        }
    }
    if e.files.len() > MAX_FILES {
        return Err((at(i, "files"), format!("at most {MAX_FILES} files")));
    }
    let mut seen = HashSet::new();
    for (j, p) in e.files.iter().enumerate() {
        valid_path(p).map_err(|m| (at_item(i, "files", j), m))?;
        if !seen.insert(p) {
            return Err((at_item(i, "files", j), format!("`{p}` is listed twice")));
        }
        if !files.contains_key(p) {
            return Err((
                at_item(i, "files", j),
                format!(
                    "`{p}` was not found: a working file is read relative to the campaign file"
                ),
            ));
        }
    }
    if !(1..=7 * 86_400).contains(&e.timeout_s) {
        return Err((
            at(i, "timeout_s"),
            "must be between 1 and 604800 (a week)".into(),
        ));
    }
    if let Some(m) = e.max_attempts
        && !(1..=100).contains(&m)
    {
        return Err((at(i, "max_attempts"), "must be between 1 and 100".into()));
    }
    if let Some(g) = &e.gate {
        if g.metric.is_empty() || g.metric.len() > 128 {
            return Err((
                at(i, "gate"),
                "the metric must be 1 to 128 characters".into(),
            ));
        }
        if !g.min.is_finite() {
            return Err((at(i, "gate"), "`min` must be a finite number".into()));
        }
    }
    needs(e.cpus, e.memory_gb, e.gpus).map_err(|(k, m)| (at(i, k), m))?;
    if let Some(p) = &e.params
        && p.to_string().len() > MAX_TEXT
    {
        return Err((at(i, "params"), format!("must be at most {MAX_TEXT} bytes")));
    }
    Ok(())
}

fn validate_command(i: usize, c: &ExecCommand) -> Result<(), (Vec<Seg>, String)> {
    let (empty, bytes) = match c {
        ExecCommand::Argv(a) => (
            a.first().is_none_or(|p| p.trim().is_empty()),
            a.iter().map(|s| s.len()).sum::<usize>(),
        ),
        ExecCommand::Shell(line) => (line.trim().is_empty(), line.len()),
    };
    if empty {
        return Err((
            at(i, "command"),
            "needs a program: an argument list like [\"python3\", \"probe.py\"], or a string run by /bin/sh -c"
                .into(),
        ));
    }
    let has_nul = match c {
        ExecCommand::Argv(a) => a.iter().any(|s| s.contains('\0')),
        ExecCommand::Shell(line) => line.contains('\0'),
    };
    if bytes > MAX_TEXT || has_nul {
        return Err((
            at(i, "command"),
            format!("must be at most {MAX_TEXT} bytes, without NUL"),
        ));
    }
    Ok(())
}

/// One stage per `[[exec]]` entry, in file order, after every built-in stage.
///
/// Plans every `[[exec]]` stage in file order but those already planned (`planned`: the stages that augment
/// recorded demonstrations, planned before compress).
pub fn plan(f: &CampaignFile, files: &WorkingFiles, planned: &[String], ctx: &mut PlanCtx) {
    for e in f.exec.iter().filter(|e| !planned.contains(&e.name)) {
        plan_one(e, files, ctx);
    }
}

pub(crate) fn plan_one(e: &ExecSection, files: &WorkingFiles, ctx: &mut PlanCtx) {
    let inputs: Vec<u32> = match &e.after {
        Some(after) => match ctx.stages.iter().position(|s| s == after) {
            Some(st) => (0..ctx.jobs.len() as u32)
                .filter(|&j| {
                    let job = &ctx.jobs[j as usize];
                    job.stage as usize == st && e.kind.as_ref().is_none_or(|k| &job.kind == k)
                })
                .collect(),
            // a built-in stage that planned nothing (no probes: no encoder is used)
            None => Vec::new(),
        },
        None => Vec::new(),
    };
    let stage = ctx.begin_stage(&e.name);
    let groups: Vec<Vec<u32>> = match (e.jobs, e.after.is_some()) {
        (None, true) | (Some(JobsSection::Mode(JobsMode::Each)), _) => {
            inputs.iter().map(|&j| vec![j]).collect()
        }
        (Some(JobsSection::Mode(JobsMode::One)), _) | (None, false) => vec![inputs],
        (Some(JobsSection::Count(n)), _) => {
            let n = n as usize;
            let len = inputs.len();
            (0..n)
                .map(|k| inputs[k * len / n..(k + 1) * len / n].to_vec())
                .collect()
        }
    };
    // validated: the needs are in range
    let needs = needs(e.cpus, e.memory_gb, e.gpus).unwrap_or_default();
    let file_refs: Vec<FileRef> = e
        .files
        .iter()
        .filter_map(|p| files.get(p).cloned())
        .collect();
    let params = e
        .params
        .as_ref()
        .and_then(|t| serde_json::to_value(t).ok())
        .unwrap_or(serde_json::Value::Null);
    let gate = e.gate.as_ref().map(|g| Gate {
        metric: g.metric.clone(),
        min: g.min,
    });
    let attempts = e.max_attempts.unwrap_or(ctx.default_attempts);
    let count = groups.len() as u32;
    for (index, deps) in groups.into_iter().enumerate() {
        let job = ExecParams {
            stage: e.name.clone(),
            index: index as u32,
            jobs: count,
            command: e.command.clone(),
            env: e.env.clone(),
            files: file_refs.clone(),
            timeout_s: e.timeout_s,
            params: params.clone(),
        };
        let ix = ctx.add(
            stage,
            cacti_core::params::Job::Exec(job),
            deps,
            attempts,
            gate.clone(),
        );
        ctx.set_needs(ix, needs);
    }
}

#[cfg(test)]
mod tests {
    use crate::compile::plan::plan_with_files;
    use crate::compile::spec::CampaignSpec;
    use cacti_core::params::FileRef;

    const BASE: &str = r#"
[campaign]
name = "x"
[[bench.stages]]
name = "a"
count = 4
work = "noop"
[[exec]]
name = "one"
after = "a"
command = ["python3", "run.py", "--fast"]
files = ["run.py"]
gpus = 1
memory_gb = 2
[exec.params]
alpha = 0.5
[[exec]]
name = "two"
after = "one"
jobs = "one"
command = "cat $CACTI_INPUTS/*/* | wc -l"
"#;

    fn files() -> super::WorkingFiles {
        [(
            "run.py".to_string(),
            FileRef {
                path: "run.py".into(),
                sha256: "ab".repeat(32),
                size: 10,
            },
        )]
        .into_iter()
        .collect()
    }

    #[test]
    fn plans_one_job_per_input_then_a_fan_in_with_needs_and_file_hashes() {
        let p = plan_with_files("x.toml", BASE, &files()).unwrap();
        assert_eq!(p.stages, ["a", "one", "two"]);
        let one: Vec<_> = p.jobs.iter().filter(|j| j.stage == 1).collect();
        assert_eq!(one.len(), 4);
        assert!(one.iter().all(|j| j.kind == "exec" && j.needs.gpus == 1));
        assert_eq!(one[0].needs.memory_mb, 2048);
        assert!(one[0].params_json.contains(&"ab".repeat(32)));
        assert!(one[0].params_json.contains("\"alpha\":0.5"));
        let two: Vec<_> = p.jobs.iter().filter(|j| j.stage == 2).collect();
        assert_eq!(two.len(), 1);
        assert_eq!(two[0].deps, vec![4, 5, 6, 7]);
        assert!(two[0].needs.is_none());
        // a changed working file is other work: new job ids, and a new campaign
        let mut changed = files();
        changed.get_mut("run.py").unwrap().sha256 = "cd".repeat(32);
        let q = plan_with_files("x.toml", BASE, &changed).unwrap();
        assert_ne!(q.jobs[4].id, p.jobs[4].id);
        assert_eq!(q.jobs[0].id, p.jobs[0].id);
        assert_ne!(q.campaign_id, p.campaign_id);
        // needs are placement, not identity
        let r = plan_with_files("x.toml", &BASE.replace("gpus = 1\n", ""), &files()).unwrap();
        assert_eq!(r.jobs[4].id, p.jobs[4].id);
    }

    #[test]
    fn jobs_split_the_inputs_into_slices_and_stand_alone_without_after() {
        let text = BASE.replace("after = \"a\"\n", "after = \"a\"\njobs = 3\n");
        let p = plan_with_files("x.toml", &text, &files()).unwrap();
        let deps: Vec<_> = p
            .jobs
            .iter()
            .filter(|j| j.stage == 1)
            .map(|j| j.deps.clone())
            .collect();
        assert_eq!(deps, vec![vec![0], vec![1], vec![2, 3]]);
        let alone =
            "[campaign]\nname = \"y\"\n[[exec]]\nname = \"t\"\njobs = 5\ncommand = [\"true\"]\n";
        let p = plan_with_files("y.toml", alone, &Default::default()).unwrap();
        assert_eq!(p.jobs.len(), 5);
        assert!(p.jobs.iter().all(|j| j.deps.is_empty()));
        let ids: std::collections::HashSet<_> = p.jobs.iter().map(|j| &j.id).collect();
        assert_eq!(ids.len(), 5);
    }

    #[test]
    fn malformed_exec_sections_name_the_key() {
        let f = files();
        for (from, to, key, says) in [
            (
                "after = \"a\"",
                "after = \"zz\"",
                "exec[0].after",
                "no stage `zz`",
            ),
            (
                "after = \"one\"",
                "after = \"two\"",
                "exec[1].after",
                "itself",
            ),
            (
                "after = \"a\"",
                "after = \"two\"",
                "exec[0].after",
                "defined later",
            ),
            (
                "after = \"a\"",
                "after = \"a\"\nkind = \"embed\"",
                "exec[0].kind",
                "plans no `embed`",
            ),
            (
                "name = \"one\"",
                "name = \"a\"",
                "exec[0].name",
                "another stage",
            ),
            ("name = \"two\"", "name = \"one\"", "exec[1].name", "twice"),
            (
                "command = [\"python3\", \"run.py\", \"--fast\"]",
                "command = []",
                "exec[0].command",
                "needs a program",
            ),
            (
                "files = [\"run.py\"]",
                "files = [\"../run.py\"]",
                "exec[0].files[0]",
                "`..`",
            ),
            (
                "files = [\"run.py\"]",
                "files = [\"gone.py\"]",
                "exec[0].files[0]",
                "not found",
            ),
            ("gpus = 1", "gpus = 1000", "exec[0].gpus", "at most 64"),
            (
                "memory_gb = 2",
                "memory_gb = -1",
                "exec[0].memory_gb",
                "above 0",
            ),
            (
                "gpus = 1",
                "gpus = 1\ntimeout_s = 0",
                "exec[0].timeout_s",
                "between 1",
            ),
            (
                "gpus = 1",
                "gpus = 1\nenv = { CACTI_X = \"1\" }",
                "exec[0].env",
                "CACTI_",
            ),
            ("jobs = \"one\"", "jobs = 0", "exec[1].jobs", "between 1"),
            (
                "gpus = 1",
                "gpus = 1\ncolour = 3",
                "colour",
                "unknown field",
            ),
        ] {
            let text = BASE.replace(from, to);
            assert_ne!(text, BASE, "{from}");
            let e = CampaignSpec::parse_with("x.toml", &text, &f).unwrap_err();
            assert_eq!(e.key.as_deref(), Some(key), "{e}");
            assert!(e.message.contains(says), "{e}");
            assert!(e.position.is_some(), "{e}");
        }
    }
}
