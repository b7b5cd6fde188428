//! One module per campaign stage: its section of the campaign file (the TOML shape), its validation and its planning.
//! `spec.rs` keeps the file-level parsing and the file:line:column location of errors; `plan.rs` the job-id hashing
//! and the assembly of the DAG; everything that is one stage's own lives in that stage's module here.
//!
//! A stage module exposes
//! - its section type (`serde`, `#[serde(deny_unknown_fields)]`, defaults as functions),
//! - `validate(section, &CampaignFile) -> Result<(), (Vec<Seg>, String)>`: the first violation, as the key path from
//!   the top of the file (`key_path(&["compress", "encoders"])`, then `Seg::Index` / `Seg::Key`) and a message;
//!   `spec.rs` turns the path into file:line:column,
//! - `plan(section, &CampaignFile, &mut PlanCtx)`: `ctx.begin_stage(name)`, then `ctx.add_job(..)` per job; jobs of
//!   earlier stages are found with `ctx.jobs_of_kind(kind)` (their params with `ctx.params(ix)`), and a job's id is
//!   derived from its kind, its params and its dependencies' ids, so never put anything run-dependent in params,
//! - the kind names of its jobs as constants (`pub const EMBED: &str = "embed";`).
//!
//! Adding a stage (say `compress`): write `stage/compress.rs` as above, add `pub mod compress;` below, the field
//! `compress: Option<compress::CompressSection>` to `CampaignFile` in `spec.rs` with
//! `#[serde(default, skip_serializing_if = "Option::is_none")]` (the campaign id hashes the parsed file's JSON: a
//! field that serializes as `null` when absent would change the id of every existing campaign), and one line in
//! each of [`validate`] and [`plan`] below, in stage order (a stage plans after the stages whose jobs it depends
//! on). The pinned-id test in `plan.rs` shows that the stages already there plan the same jobs.

pub mod augment;
pub mod bench;
pub mod collect;
pub mod compress;
pub mod eval;
pub mod train;

use crate::plan::{Gate, PlannedJob, job_id};
use crate::spec::{CampaignFile, Seg, key_path};

/// The registered stages' validation, in stage order; the first violation wins.
pub(crate) fn validate(f: &CampaignFile) -> Result<(), (Vec<Seg>, String)> {
    if let Some(c) = &f.collect {
        collect::validate(c, f)?;
    }
    if let Some(a) = &f.augment {
        augment::validate(a, f)?;
    }
    if let Some(c) = &f.compress {
        compress::validate(c, f)?;
    }
    if let Some(t) = &f.train {
        train::validate(t, f)?;
    }
    if let Some(e) = &f.eval {
        eval::validate(e, f)?;
    }
    if let Some(b) = &f.bench {
        bench::validate(b, f)?;
    }
    if f.collect.is_none() && f.bench.is_none() {
        return Err((
            key_path(&["campaign"]),
            "the campaign has no stage: add a [collect] or [bench] section".into(),
        ));
    }
    Ok(())
}

/// The registered stages' planning, in stage order. The file has been validated, so every reference resolves.
pub(crate) fn plan(f: &CampaignFile, ctx: &mut PlanCtx) {
    if let Some(c) = &f.collect {
        collect::plan(c, f, ctx);
    }
    if let Some(a) = &f.augment {
        augment::plan(a, f, ctx);
    }
    if let Some(c) = &f.compress {
        compress::plan(c, f, ctx);
    }
    if let Some(t) = &f.train {
        train::plan(t, f, ctx);
    }
    if let Some(e) = &f.eval {
        eval::plan(e, f, ctx);
    }
    if let Some(b) = &f.bench {
        bench::plan(b, f, ctx);
    }
}

/// What the stages plan into: the stage names and the jobs so far, and the campaign's default attempt limit.
#[derive(Debug, Default)]
pub struct PlanCtx {
    /// `[retry] max_attempts`: a job's attempts unless its stage says otherwise.
    pub default_attempts: u32,
    pub stages: Vec<String>,
    pub jobs: Vec<PlannedJob>,
}

impl PlanCtx {
    pub fn new(default_attempts: u32) -> PlanCtx {
        PlanCtx {
            default_attempts,
            ..Default::default()
        }
    }

    /// Starts a stage; its jobs are added with the index returned.
    pub fn begin_stage(&mut self, name: &str) -> u16 {
        self.stages.push(name.to_string());
        (self.stages.len() - 1) as u16
    }

    /// Adds a job whose id is derived from (kind, params, its dependencies' ids); returns its index.
    pub fn add_job(
        &mut self,
        stage: u16,
        kind: &str,
        params_json: String,
        deps: Vec<u32>,
        max_attempts: u32,
        gate: Option<Gate>,
    ) -> u32 {
        let dep_ids: Vec<&str> = deps
            .iter()
            .map(|&d| self.jobs[d as usize].id.as_str())
            .collect();
        let id = job_id(kind, &params_json, &dep_ids);
        self.jobs.push(PlannedJob {
            id,
            kind: kind.to_string(),
            stage,
            params_json,
            deps,
            max_attempts,
            gate,
        });
        (self.jobs.len() - 1) as u32
    }

    /// Indices of the jobs planned so far of one kind, in planning order.
    pub fn jobs_of_kind(&self, kind: &str) -> Vec<u32> {
        (0..self.jobs.len() as u32)
            .filter(|&i| self.jobs[i as usize].kind == kind)
            .collect()
    }

    /// Indices of the jobs of one stage (by index), in planning order.
    pub fn jobs_of_stage(&self, stage: u16) -> Vec<u32> {
        (0..self.jobs.len() as u32)
            .filter(|&i| self.jobs[i as usize].stage == stage)
            .collect()
    }

    /// A planned job's parameters as JSON.
    pub fn params(&self, ix: u32) -> serde_json::Value {
        serde_json::from_str(&self.jobs[ix as usize].params_json).unwrap_or_default()
    }
}

/// A name of the campaign's own (an encoder, a variant): letters, digits, `-` and `_`.
pub fn valid_name(s: &str) -> bool {
    !s.is_empty()
        && s.len() <= 64
        && s.bytes()
            .all(|b| b.is_ascii_alphanumeric() || b == b'-' || b == b'_')
}

/// A recipe struct with the fields of a TOML table replaced: an unknown field or a value of the wrong type is an
/// error naming the field (the struct's own `validate` then checks the values).
pub fn with_overrides<T: serde::Serialize + serde::de::DeserializeOwned>(
    base: &T,
    table: &toml::Table,
) -> Result<T, (Option<String>, String)> {
    let mut obj = match serde_json::to_value(base) {
        Ok(serde_json::Value::Object(m)) => m,
        _ => return Err((None, "recipe is not a table".into())),
    };
    for (key, value) in table {
        // a field the base leaves out of its serialization (at its default) is known if the type takes it
        let takes = || {
            let mut one = obj.clone();
            serde_json::to_value(value).ok().is_some_and(|v| {
                one.insert(key.clone(), v);
                serde_json::from_value::<T>(serde_json::Value::Object(one)).is_ok()
            })
        };
        if !obj.contains_key(key) && !takes() {
            let mut known: Vec<&str> = obj.keys().map(String::as_str).collect();
            known.sort_unstable();
            return Err((
                Some(key.clone()),
                format!("unknown field (known: {})", known.join(", ")),
            ));
        }
        let v = serde_json::to_value(value).map_err(|e| (Some(key.clone()), e.to_string()))?;
        let mut one = obj.clone();
        one.insert(key.clone(), v.clone());
        if let Err(e) = serde_json::from_value::<T>(serde_json::Value::Object(one)) {
            return Err((Some(key.clone()), e.to_string()));
        }
        obj.insert(key.clone(), v);
    }
    serde_json::from_value(serde_json::Value::Object(obj)).map_err(|e| (None, e.to_string()))
}

#[cfg(test)]
mod tests {
    use super::with_overrides;
    use cacti_proto::learn::BcConfig;

    #[test]
    fn an_override_may_name_a_field_the_defaults_leave_out_and_an_unknown_one_is_refused() {
        // `embedding_noise` is not serialized at its default (0), so job keys stay as they were without it
        let base = BcConfig::default();
        assert!(
            !serde_json::to_string(&base)
                .unwrap()
                .contains("embedding_noise")
        );
        let t: toml::Table = toml::from_str("embedding_noise = 0.5\nepochs = 3").unwrap();
        let c = with_overrides(&base, &t).unwrap();
        assert_eq!((c.embedding_noise, c.epochs), (0.5, 3));
        let t: toml::Table = toml::from_str("embedding_nois = 0.5").unwrap();
        let (field, msg) = with_overrides(&base, &t).unwrap_err();
        assert_eq!(field.as_deref(), Some("embedding_nois"));
        assert!(
            msg.contains("unknown field") && msg.contains("epochs"),
            "{msg}"
        );
    }
}
