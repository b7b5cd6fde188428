//! The one validation pass that turns a campaign file's text into a [`CampaignSpec`] or a [`SpecError`] naming
//! file, line, column and the offending key: the TOML parsed into its shape (`section`), the file-level rules
//! (`[campaign]`, `[storage]`, `[retry]`), then each stage's own rules (`stage::*::validate`, in stage order), which
//! report a key path that `locate` turns into file:line:column.

use super::checks::validate_store_url;
pub use super::locate::{Position, SpecError};
use super::locate::{Seg, key_from_message, key_on_line, key_path, line_col, locate, path_string};
pub use super::section::CampaignFile;
use super::stage;
pub use super::stage::exec::{WorkingFiles, working_files};

/// Largest campaign file accepted (bytes).
pub const MAX_SPEC_BYTES: usize = 4 * 1024 * 1024;

/// A campaign file that passed validation.
#[derive(Debug, Clone, PartialEq)]
pub struct CampaignSpec {
    pub file: CampaignFile,
    /// The working files the `[[exec]]` stages name, with their hashes.
    pub files: WorkingFiles,
}

impl CampaignSpec {
    /// Parses and validates a campaign file that ships no working files. `file` only names the file in errors.
    pub fn parse(file: &str, text: &str) -> Result<CampaignSpec, SpecError> {
        Self::parse_with(file, text, &WorkingFiles::new())
    }

    /// Parses and validates a campaign file with the working files sent beside it (by path relative to it).
    pub fn parse_with(
        file: &str,
        text: &str,
        files: &WorkingFiles,
    ) -> Result<CampaignSpec, SpecError> {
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
        // only the files the exec stages name are kept (and hashed into the campaign)
        let named: std::collections::BTreeSet<&String> =
            parsed.exec.iter().flat_map(|e| e.files.iter()).collect();
        let kept = files
            .iter()
            .filter(|(p, _)| named.contains(p))
            .map(|(p, r)| (p.clone(), r.clone()))
            .collect();
        let spec = CampaignSpec {
            file: parsed,
            files: kept,
        };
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

    /// The one validation pass: the file-level rules, then each stage's, with the key path of the first violation.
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
        validate_stages(f)?;
        stage::exec::validate(f, &self.files)
    }
}

/// The stages' own rules, in stage order; the first violation wins.
fn validate_stages(f: &CampaignFile) -> Result<(), (Vec<Seg>, String)> {
    if let Some(c) = &f.collect {
        stage::collect::validate(c, f)?;
    }
    if let Some(a) = &f.augment {
        stage::augment::validate(a, f)?;
    }
    if f.recorded() {
        stage::recorded::validate(f)?;
    } else {
        if let Some(c) = &f.compress {
            stage::compress::validate(c, f)?;
        }
        if let Some(t) = &f.train {
            stage::train::validate(t, f)?;
        }
    }
    if let Some(e) = &f.eval {
        stage::eval::validate(e, f)?;
    }
    if let Some(b) = &f.bench {
        stage::bench::validate(b, f)?;
    }
    if f.collect.is_none() && f.bench.is_none() && f.exec.is_empty() {
        return Err((
            key_path(&["campaign"]),
            "the campaign has no stage: add a [collect], [bench] or [[exec]] section".into(),
        ));
    }
    Ok(())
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
