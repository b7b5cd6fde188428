//! The campaign file: its TOML shape (serde, unknown keys refused) and the one validation pass that turns a parsed
//! file into a `CampaignSpec` or a `SpecError` naming file, line, column and the offending key.
//!
//! Stage sections (`[collect]`, `[augment]`, ...) are added by the stages' own issues; `[bench]` describes DAGs of
//! synthetic jobs used to exercise and measure the scheduler.

use serde::{Deserialize, Serialize};
use std::collections::{HashMap, HashSet};
use std::fmt;

/// Largest campaign file accepted (bytes).
pub const MAX_SPEC_BYTES: usize = 4 * 1024 * 1024;
/// Upper bound on the jobs one campaign may plan (protects the coordinator's memory).
pub const MAX_JOBS: u64 = 2_000_000;
/// Upper bound on dependency edges one campaign may plan.
pub const MAX_EDGES: u64 = 20_000_000;

#[derive(Debug, Clone, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct CampaignFile {
    pub campaign: CampaignSection,
    #[serde(default)]
    pub storage: Option<StorageSection>,
    #[serde(default)]
    pub retry: RetrySection,
    #[serde(default)]
    pub collect: Option<CollectSection>,
    #[serde(default)]
    pub augment: Option<AugmentSection>,
    #[serde(default)]
    pub bench: Option<BenchSection>,
}

/// Stage 2: every accepted expert replayed in randomized scenes and rendered, in shards of episodes.
#[derive(Debug, Clone, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct AugmentSection {
    /// Episodes per (task, layout) (the paper: 50).
    #[serde(default = "default_episodes")]
    pub episodes: u32,
    /// Episodes per render job (one shard each).
    #[serde(default = "default_episodes_per_shard")]
    pub episodes_per_shard: u32,
    #[serde(default = "default_horizon")]
    pub horizon: u32,
    /// 1 (left) or 2 (left and right).
    #[serde(default = "default_cameras")]
    pub cameras: u32,
    /// Square frames of this many pixels (the paper: 224).
    #[serde(default = "default_resolution")]
    pub resolution: u32,
    /// Visual randomization: textures, colours, light, camera jitter.
    #[serde(default = "yes")]
    pub visual: bool,
    /// Semantic randomization: non-target joints set in their ranges (goals follow).
    #[serde(default = "yes")]
    pub semantic: bool,
    #[serde(default = "default_random_joints")]
    pub max_random_joints: u32,
    /// Standard deviation of the Gaussian noise added to each executed action.
    #[serde(default = "default_action_noise")]
    pub action_noise: f64,
    /// zstd level the shards are compressed with (1..=19; 0 writes plain safetensors).
    #[serde(default = "default_zstd_level")]
    pub zstd_level: i32,
}

fn default_zstd_level() -> i32 {
    3
}

fn default_episodes() -> u32 {
    50
}
fn default_episodes_per_shard() -> u32 {
    10
}
fn default_horizon() -> u32 {
    50
}
fn default_cameras() -> u32 {
    2
}
fn default_resolution() -> u32 {
    128
}
fn yes() -> bool {
    true
}
fn default_random_joints() -> u32 {
    // the paper randomizes up to 10 of 15 object DoFs; our kitchen has 9 jointed objects, one the target's
    8
}
fn default_action_noise() -> f64 {
    0.1
}

/// Stage 1: one NPG expert per (task, training layout, seed), kept iff its evaluation success passes the filter.
#[derive(Debug, Clone, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct CollectSection {
    /// Task names (`knob1_on`, ...); absent: all 18.
    #[serde(default)]
    pub tasks: Option<Vec<String>>,
    /// Training layouts per task: the first N seeds of the training range.
    pub train_layouts: u32,
    /// Held-out layouts per task (the first N seeds of the held-out range), kept for evaluation; not trained on.
    #[serde(default)]
    pub heldout_layouts: u32,
    /// Experts trained per (task, layout), with different seeds.
    #[serde(default = "default_seeds")]
    pub seeds: u32,
    /// Base recipe: `reference` (mjrl NPG with CACTI's settings) or `fast` (scripted demos + BC + NPG).
    #[serde(default)]
    pub preset: Preset,
    /// The 90% filter: an expert is accepted iff its evaluation success is at least this.
    #[serde(default = "default_success_filter")]
    pub success_filter: f64,
    #[serde(default)]
    pub max_attempts: Option<u32>,
    /// Overrides of any expert-recipe field on top of the preset (see `cacti_models::ExpertConfig`).
    #[serde(default)]
    pub npg: toml::Table,
}

fn default_seeds() -> u32 {
    1
}
fn default_success_filter() -> f64 {
    0.90
}

#[derive(Debug, Clone, Copy, Deserialize, Serialize, PartialEq, Eq, Default)]
#[serde(rename_all = "snake_case")]
pub enum Preset {
    #[default]
    Reference,
    Fast,
}

#[derive(Debug, Clone, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct CampaignSection {
    pub name: String,
    #[serde(default)]
    pub description: String,
}

#[derive(Debug, Clone, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct StorageSection {
    /// Object store URL for this campaign's artifacts: `file:///abs/dir`, `file://./rel/dir`, `s3://bucket/prefix`,
    /// `memory://`. Absent: the coordinator's default store.
    pub artifacts: String,
}

#[derive(Debug, Clone, Copy, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct RetrySection {
    #[serde(default = "default_max_attempts")]
    pub max_attempts: u32,
    #[serde(default = "default_backoff_initial_ms")]
    pub backoff_initial_ms: u64,
    #[serde(default = "default_backoff_max_ms")]
    pub backoff_max_ms: u64,
}

fn default_max_attempts() -> u32 {
    3
}
fn default_backoff_initial_ms() -> u64 {
    1_000
}
fn default_backoff_max_ms() -> u64 {
    60_000
}

impl Default for RetrySection {
    fn default() -> Self {
        Self {
            max_attempts: default_max_attempts(),
            backoff_initial_ms: default_backoff_initial_ms(),
            backoff_max_ms: default_backoff_max_ms(),
        }
    }
}

#[derive(Debug, Clone, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct BenchSection {
    /// Varies every job id: the same file with another seed is a new set of jobs.
    #[serde(default)]
    pub seed: u64,
    pub stages: Vec<BenchStage>,
}

#[derive(Debug, Clone, Copy, Deserialize, Serialize, PartialEq, Eq, Hash)]
#[serde(rename_all = "snake_case")]
pub enum BenchWork {
    /// Returns at once: measures the control plane alone.
    Noop,
    /// Sleeps for the duration (an I/O-bound job).
    Sleep,
    /// Spins on the CPU for the duration (a compute-bound job).
    Busy,
}

impl BenchWork {
    pub fn kind(self) -> &'static str {
        match self {
            BenchWork::Noop => "bench.noop",
            BenchWork::Sleep => "bench.sleep",
            BenchWork::Busy => "bench.busy",
        }
    }
}

#[derive(Debug, Clone, Copy, Deserialize, Serialize, PartialEq, Eq, Hash, Default)]
#[serde(rename_all = "snake_case")]
pub enum DepPattern {
    /// Job i depends on job i mod n of each named stage.
    #[default]
    Each,
    /// Every job depends on every job of each named stage (fan-in).
    All,
}

#[derive(Debug, Clone, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct BenchStage {
    pub name: String,
    pub count: u64,
    #[serde(default = "default_work")]
    pub work: BenchWork,
    #[serde(default)]
    pub duration_ms: u64,
    /// Probability that one attempt fails (retryably); drawn deterministically from (job id, attempt).
    #[serde(default)]
    pub fail_prob: f64,
    #[serde(default)]
    pub depends_on: Vec<String>,
    #[serde(default)]
    pub deps: DepPattern,
    /// Each job writes an artifact of this many bytes; dependents download and verify it.
    #[serde(default)]
    pub artifact_bytes: u64,
    /// Gate: a job is accepted iff its result's `score` (uniform in [0, 1), drawn from its id) is >= this.
    #[serde(default)]
    pub gate_min_score: Option<f64>,
    #[serde(default)]
    pub max_attempts: Option<u32>,
}

fn default_work() -> BenchWork {
    BenchWork::Sleep
}

/// A campaign file that passed validation.
#[derive(Debug, Clone, PartialEq)]
pub struct CampaignSpec {
    pub file: CampaignFile,
}

/// Where in the file a problem is.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Position {
    pub line: usize,
    pub column: usize,
}

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub struct SpecError {
    pub file: String,
    pub position: Option<Position>,
    /// Dotted path of the offending key, e.g. `bench.stages[2].depends_on`.
    pub key: Option<String>,
    pub message: String,
}

impl fmt::Display for SpecError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}", self.file)?;
        if let Some(p) = &self.position {
            write!(f, ":{}:{}", p.line, p.column)?;
        }
        write!(f, ": ")?;
        if let Some(k) = &self.key {
            write!(f, "key `{k}`: ")?;
        }
        write!(f, "{}", self.message)
    }
}

/// One element of a key path, for locating a key in the source.
#[derive(Debug, Clone)]
enum Seg {
    Key(String),
    Index(usize),
}

fn path_string(path: &[Seg]) -> String {
    let mut s = String::new();
    for seg in path {
        match seg {
            Seg::Key(k) => {
                if !s.is_empty() {
                    s.push('.');
                }
                s.push_str(k);
            }
            Seg::Index(i) => s.push_str(&format!("[{i}]")),
        }
    }
    s
}

fn line_col(text: &str, offset: usize) -> Position {
    let offset = offset.min(text.len());
    let before = &text[..offset];
    let line = before.matches('\n').count() + 1;
    let column = before
        .rsplit('\n')
        .next()
        .map(|l| l.chars().count())
        .unwrap_or(0)
        + 1;
    Position { line, column }
}

/// Finds the byte span of the key (or value) at `path` in the source, walking toml's spanned document.
fn locate(text: &str, path: &[Seg]) -> Option<std::ops::Range<usize>> {
    use toml::de::{DeTable, DeValue};
    let doc = DeTable::parse(text).ok()?;
    let mut table: &DeTable = doc.get_ref();
    let mut value: Option<&toml::Spanned<DeValue>> = None;
    let mut span = None;
    for seg in path {
        match seg {
            Seg::Key(k) => {
                if let Some(v) = value {
                    match v.get_ref() {
                        DeValue::Table(t) => table = t,
                        _ => return span,
                    }
                }
                let (key, v) = table.get_key_value(k.as_str())?;
                span = Some(key.span());
                value = Some(v);
            }
            Seg::Index(i) => match value?.get_ref() {
                DeValue::Array(a) => {
                    let v = a.get(*i)?;
                    span = Some(v.span());
                    value = Some(v);
                }
                _ => return span,
            },
        }
    }
    span
}

/// Extracts the key named in a serde message such as "unknown field `foo`, expected ..." or "missing field `bar`".
fn key_from_message(message: &str) -> Option<String> {
    let start = message.find('`')?;
    let rest = &message[start + 1..];
    let end = rest.find('`')?;
    Some(rest[..end].to_string())
}

/// The key of the `key = value` line holding a byte offset, for errors about a value.
fn key_on_line(text: &str, offset: usize) -> Option<String> {
    let offset = offset.min(text.len());
    let start = text[..offset].rfind('\n').map(|i| i + 1).unwrap_or(0);
    let line = text[start..].lines().next()?;
    let (key, _) = line.split_once('=')?;
    let key = key.trim();
    (!key.is_empty() && !key.starts_with('[')).then(|| key.to_string())
}

impl CampaignSpec {
    /// Parses and validates a campaign file. `file` is only used to name the file in errors.
    pub fn parse(file: &str, text: &str) -> Result<CampaignSpec, SpecError> {
        if text.len() > MAX_SPEC_BYTES {
            return Err(SpecError {
                file: file.to_string(),
                position: None,
                key: None,
                message: format!(
                    "file is {} bytes; at most {} are accepted",
                    text.len(),
                    MAX_SPEC_BYTES
                ),
            });
        }
        let parsed: CampaignFile = toml::from_str(text).map_err(|e| {
            let message = e.message().trim().to_string();
            let key =
                if message.starts_with("unknown field") || message.starts_with("missing field") {
                    key_from_message(&message)
                } else {
                    e.span().and_then(|s| key_on_line(text, s.start))
                };
            SpecError {
                file: file.to_string(),
                position: e.span().map(|s| line_col(text, s.start)),
                key,
                message,
            }
        })?;
        let spec = CampaignSpec { file: parsed };
        spec.validate().map_err(|(path, message)| SpecError {
            file: file.to_string(),
            position: locate(text, &path).map(|s| line_col(text, s.start)),
            key: Some(path_string(&path)),
            message,
        })?;
        Ok(spec)
    }

    pub fn name(&self) -> &str {
        &self.file.campaign.name
    }

    /// The one validation pass: every semantic rule, with the key path of the first violation.
    fn validate(&self) -> Result<(), (Vec<Seg>, String)> {
        let k = |parts: &[&str]| {
            parts
                .iter()
                .map(|p| Seg::Key(p.to_string()))
                .collect::<Vec<_>>()
        };
        let f = &self.file;
        let name = f.campaign.name.trim();
        if name.is_empty() || name.len() > 128 {
            return Err((
                k(&["campaign", "name"]),
                "must be 1 to 128 characters".into(),
            ));
        }
        if let Some(s) = &f.storage {
            validate_store_url(&s.artifacts).map_err(|m| (k(&["storage", "artifacts"]), m))?;
        }
        let r = &f.retry;
        if !(1..=100).contains(&r.max_attempts) {
            return Err((
                k(&["retry", "max_attempts"]),
                "must be between 1 and 100".into(),
            ));
        }
        if r.backoff_max_ms < r.backoff_initial_ms {
            return Err((
                k(&["retry", "backoff_max_ms"]),
                "must be at least backoff_initial_ms".into(),
            ));
        }
        if r.backoff_max_ms > 24 * 3_600_000 {
            return Err((
                k(&["retry", "backoff_max_ms"]),
                "must be at most one day".into(),
            ));
        }
        if let Some(c) = &f.collect {
            validate_collect(c)?;
        }
        if let Some(a) = &f.augment {
            if f.collect.is_none() {
                return Err((
                    k(&["augment"]),
                    "replays the experts of [collect]: add a [collect] section".into(),
                ));
            }
            let at = |key: &str| k(&["augment", key]);
            if a.episodes == 0 || a.episodes > 10_000 {
                return Err((at("episodes"), "must be between 1 and 10000".into()));
            }
            if a.episodes_per_shard == 0 || a.episodes_per_shard > a.episodes {
                return Err((
                    at("episodes_per_shard"),
                    "must be between 1 and `episodes`".into(),
                ));
            }
            if a.horizon == 0 || a.horizon > 1000 {
                return Err((at("horizon"), "must be between 1 and 1000".into()));
            }
            if !(1..=2).contains(&a.cameras) {
                return Err((
                    at("cameras"),
                    "must be 1 (left) or 2 (left and right)".into(),
                ));
            }
            if !(16..=512).contains(&a.resolution) {
                return Err((at("resolution"), "must be between 16 and 512 pixels".into()));
            }
            if a.max_random_joints > 8 {
                return Err((
                    at("max_random_joints"),
                    "must be at most 8 (the non-target joints)".into(),
                ));
            }
            if !(0.0..=1.0).contains(&a.action_noise) {
                return Err((
                    at("action_noise"),
                    "must be in [0, 1] (actions live in [-1, 1])".into(),
                ));
            }
            if !(0..=19).contains(&a.zstd_level) {
                return Err((
                    at("zstd_level"),
                    "must be 0 (uncompressed) to 19; 1-3 are fast, higher levels trade time for size".into(),
                ));
            }
            let frames = a.episodes_per_shard as u64
                * a.horizon as u64
                * a.cameras as u64
                * (a.resolution as u64).pow(2)
                * 3;
            if frames > 1 << 31 {
                return Err((
                    at("episodes_per_shard"),
                    format!(
                        "a shard would hold {} MiB of images: use smaller shards",
                        frames >> 20
                    ),
                ));
            }
        }
        let Some(bench) = &f.bench else {
            if f.collect.is_none() {
                return Err((
                    k(&["campaign"]),
                    "the campaign has no stage: add a [collect] or [bench] section".into(),
                ));
            }
            return Ok(());
        };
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
}

/// Resolves task names; absent means all 18.
pub fn collect_tasks(c: &CollectSection) -> Result<Vec<cacti_sim::Task>, (usize, String)> {
    let Some(names) = &c.tasks else {
        return Ok(cacti_sim::Task::ALL.to_vec());
    };
    let mut out = Vec::new();
    for (i, n) in names.iter().enumerate() {
        let Some(t) = cacti_sim::Task::ALL.iter().find(|t| t.name() == *n) else {
            let known: Vec<String> = cacti_sim::Task::ALL.iter().map(|t| t.name()).collect();
            return Err((
                i,
                format!("unknown task `{n}`: the tasks are {}", known.join(", ")),
            ));
        };
        if out.contains(t) {
            return Err((i, format!("task `{n}` is listed twice")));
        }
        out.push(*t);
    }
    Ok(out)
}

/// The expert recipe of a collect section: the preset with the `[collect.npg]` overrides and the filter applied.
pub fn expert_config(
    c: &CollectSection,
) -> Result<cacti_models::ExpertConfig, (Option<String>, String)> {
    let base = match c.preset {
        Preset::Reference => cacti_models::ExpertConfig::reference(),
        Preset::Fast => cacti_models::ExpertConfig::fast(),
    };
    let mut overrides = Vec::with_capacity(c.npg.len() + 1);
    for (key, value) in &c.npg {
        let json = serde_json::to_value(value).map_err(|e| (Some(key.clone()), e.to_string()))?;
        overrides.push((key.as_str(), json));
    }
    overrides.push(("success_filter", serde_json::json!(c.success_filter)));
    let cfg = base
        .with_overrides(overrides)
        .map_err(|e| (e.field, e.reason))?;
    Ok(cfg)
}

fn validate_collect(c: &CollectSection) -> Result<(), (Vec<Seg>, String)> {
    let at = |key: &str| vec![Seg::Key("collect".into()), Seg::Key(key.into())];
    if let Err((i, m)) = collect_tasks(c) {
        let mut p = at("tasks");
        p.push(Seg::Index(i));
        return Err((p, m));
    }
    if c.tasks.as_ref().is_some_and(|t| t.is_empty()) {
        return Err((
            at("tasks"),
            "lists no task (leave it out for all 18)".into(),
        ));
    }
    if c.train_layouts == 0 || c.train_layouts > 100_000 {
        return Err((at("train_layouts"), "must be between 1 and 100000".into()));
    }
    if c.heldout_layouts > 100_000 {
        return Err((at("heldout_layouts"), "must be at most 100000".into()));
    }
    if c.seeds == 0 || c.seeds > 100 {
        return Err((at("seeds"), "must be between 1 and 100".into()));
    }
    if !(0.0..=1.0).contains(&c.success_filter) {
        return Err((
            at("success_filter"),
            "must be a success rate in [0, 1]".into(),
        ));
    }
    if let Some(m) = c.max_attempts
        && !(1..=100).contains(&m)
    {
        return Err((at("max_attempts"), "must be between 1 and 100".into()));
    }
    if let Err((field, m)) = expert_config(c) {
        let mut p = at("npg");
        if let Some(f) = field.clone().filter(|f| c.npg.contains_key(f)) {
            p.push(Seg::Key(f));
        } else if let Some(f) = field {
            return Err((at("preset"), format!("recipe field `{f}`: {m}")));
        }
        return Err((p, m));
    }
    Ok(())
}

/// Checks that an artifact store URL has a scheme this system can open.
pub fn validate_store_url(url: &str) -> Result<(), String> {
    let parsed = url::Url::parse(url).map_err(|e| format!("`{url}` is not a URL: {e}"))?;
    match parsed.scheme() {
        "file" | "memory" | "s3" => Ok(()),
        other => Err(format!(
            "scheme `{other}` is not supported: use file://, s3:// or memory://"
        )),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const GOOD: &str = r#"
[campaign]
name = "t"

[[bench.stages]]
name = "a"
count = 10
work = "noop"

[[bench.stages]]
name = "b"
count = 5
work = "sleep"
duration_ms = 1
depends_on = ["a"]
"#;

    #[test]
    fn good_file_parses() {
        let s = CampaignSpec::parse("good.toml", GOOD).unwrap();
        assert_eq!(s.name(), "t");
        assert_eq!(s.file.bench.as_ref().unwrap().stages.len(), 2);
        assert_eq!(s.file.retry.max_attempts, 3);
    }

    #[test]
    fn unknown_key_names_line_column_and_key() {
        let text = GOOD.replace("work = \"noop\"", "work = \"noop\"\ncolour = 3");
        let e = CampaignSpec::parse("x.toml", &text).unwrap_err();
        assert_eq!(e.key.as_deref(), Some("colour"), "{e}");
        assert_eq!(e.position, Some(Position { line: 9, column: 1 }), "{e}");
        assert!(e.to_string().starts_with("x.toml:9:1: key `colour`"), "{e}");
    }

    #[test]
    fn syntax_error_has_position() {
        let e = CampaignSpec::parse("x.toml", "[campaign\nname = 1").unwrap_err();
        assert!(e.position.is_some(), "{e}");
    }

    #[test]
    fn unknown_dependency_is_located() {
        let text = GOOD.replace("depends_on = [\"a\"]", "depends_on = [\"zz\"]");
        let e = CampaignSpec::parse("x.toml", &text).unwrap_err();
        assert_eq!(e.key.as_deref(), Some("bench.stages[1].depends_on[0]"));
        assert_eq!(e.position.as_ref().unwrap().line, 15, "{e}");
        assert!(e.message.contains("zz"));
    }

    #[test]
    fn semantic_errors() {
        for (from, to, key) in [
            ("count = 10", "count = 0", "bench.stages[0].count"),
            ("name = \"b\"", "name = \"a\"", "bench.stages[1].name"),
            (
                "duration_ms = 1",
                "duration_ms = 1\nfail_prob = 2.0",
                "bench.stages[1].fail_prob",
            ),
            ("name = \"t\"", "name = \"\"", "campaign.name"),
        ] {
            let e = CampaignSpec::parse("x.toml", &GOOD.replace(from, to)).unwrap_err();
            assert_eq!(e.key.as_deref(), Some(key), "{e}");
            assert!(e.position.is_some(), "{e}");
        }
    }

    #[test]
    fn wrong_type_and_missing_section() {
        let e = CampaignSpec::parse("x.toml", &GOOD.replace("count = 10", "count = \"ten\""))
            .unwrap_err();
        assert!(e.position.is_some(), "{e}");
        let e = CampaignSpec::parse("x.toml", "[bench]\nstages = []\n").unwrap_err();
        assert_eq!(e.key.as_deref(), Some("campaign"), "{e}");
    }

    #[test]
    fn augment_zstd_level_is_checked() {
        let base = "[campaign]\nname = \"c\"\n[collect]\ntasks = [\"knob1_on\"]\ntrain_layouts = 1\n[augment]\n";
        let s = CampaignSpec::parse("c.toml", base).unwrap();
        assert_eq!(s.file.augment.as_ref().unwrap().zstd_level, 3);
        let e = CampaignSpec::parse("c.toml", &format!("{base}zstd_level = 25\n")).unwrap_err();
        assert_eq!(e.key.as_deref(), Some("augment.zstd_level"), "{e}");
    }

    #[test]
    fn collect_section() {
        let text = "[campaign]\nname = \"c\"\n[collect]\ntasks = [\"knob1_on\", \"light_on\"]\ntrain_layouts = 2\npreset = \"fast\"\n[collect.npg]\ntrajectories = 20\n";
        let s = CampaignSpec::parse("c.toml", text).unwrap();
        let c = s.file.collect.as_ref().unwrap();
        assert_eq!(collect_tasks(c).unwrap().len(), 2);
        let cfg = expert_config(c).unwrap();
        assert_eq!(cfg.trajectories, 20);
        assert_eq!(cfg.success_filter, 0.9);
        for (from, to, key) in [
            ("\"light_on\"]", "\"lights_on\"]", "collect.tasks[1]"),
            (
                "train_layouts = 2",
                "train_layouts = 0",
                "collect.train_layouts",
            ),
            (
                "trajectories = 20",
                "trajectories = 0",
                "collect.npg.trajectories",
            ),
            (
                "trajectories = 20",
                "trajectorys = 20",
                "collect.npg.trajectorys",
            ),
            ("preset = \"fast\"", "preset = \"slow\"", "preset"),
        ] {
            let e = CampaignSpec::parse("c.toml", &text.replace(from, to)).unwrap_err();
            assert_eq!(e.key.as_deref(), Some(key), "{e}");
            assert!(e.position.is_some(), "{e}");
        }
    }

    #[test]
    fn bad_store_url() {
        let text = format!("{GOOD}\n[storage]\nartifacts = \"ftp://x\"\n");
        let e = CampaignSpec::parse("x.toml", &text).unwrap_err();
        assert_eq!(e.key.as_deref(), Some("storage.artifacts"));
    }
}
