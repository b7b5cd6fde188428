//! The campaign file: its TOML shape (serde, unknown keys refused) and the one validation pass that turns a parsed
//! file into a `CampaignSpec` or a `SpecError` naming file, line, column and the offending key.
//!
//! The file-level sections (`[campaign]`, `[storage]`, `[retry]`) are checked here; each stage's section
//! (`[collect]`, `[augment]`, `[bench]`, ...) has its type and validation in its own module under `crate::stage`,
//! which reports a key path ([`Seg`]) that this module turns into file:line:column.

pub use crate::stage::augment::AugmentSection;
pub use crate::stage::bench::{BenchSection, BenchStage, BenchWork, DepPattern};
pub use crate::stage::collect::{CollectSection, Preset, collect_tasks, expert_config};
use serde::{Deserialize, Serialize};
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
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub compress: Option<crate::stage::compress::CompressSection>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub train: Option<crate::stage::train::TrainSection>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub eval: Option<crate::stage::eval::EvalSection>,
    #[serde(default)]
    pub bench: Option<BenchSection>,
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
pub(crate) enum Seg {
    Key(String),
    Index(usize),
}

/// The key path of nested table keys, e.g. `key_path(&["augment", "episodes"])`.
pub(crate) fn key_path(parts: &[&str]) -> Vec<Seg> {
    parts.iter().map(|p| Seg::Key(p.to_string())).collect()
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

    /// The one validation pass: the file-level rules, then each stage's (`crate::stage::validate`), with the key
    /// path of the first violation.
    fn validate(&self) -> Result<(), (Vec<Seg>, String)> {
        let k = key_path;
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
        crate::stage::validate(f)
    }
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
    fn bad_store_url() {
        let text = format!("{GOOD}\n[storage]\nartifacts = \"ftp://x\"\n");
        let e = CampaignSpec::parse("x.toml", &text).unwrap_err();
        assert_eq!(e.key.as_deref(), Some("storage.artifacts"));
    }
}
