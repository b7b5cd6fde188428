//! The expert-training configuration (the campaign's `[collect]` NPG parameters): serde with
//! unknown fields refused, defaults equal to the reference recipe (mjrl NPG with CACTI's
//! settings), a faster demo-initialised preset, and validation naming the bad field.
//!
//! It lives in the vocabulary crate because both planes need it: the coordinator validates a campaign's recipe and
//! hashes its JSON into every expert's job id, the worker trains from it. Its serde
//! form is part of those ids: renaming, reordering or adding a field changes the id of every expert.

pub use crate::action::ActionMode;
use serde::{Deserialize, Serialize};

/// A field of [`ExpertConfig`] with a bad value.
#[derive(Debug, thiserror::Error, PartialEq)]
#[error("`{field}`: {reason}")]
pub struct ConfigError {
    pub field: &'static str,
    pub reason: String,
}

/// A recipe override that cannot be applied; `field` names it when one is to blame.
#[derive(Debug, thiserror::Error, PartialEq)]
#[error("{}{reason}", field.as_ref().map(|f| format!("`{f}`: ")).unwrap_or_default())]
pub struct OverrideError {
    pub field: Option<String>,
    pub reason: String,
}

/// Everything that decides how one expert is trained. Defaults are the reference recipe.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ExpertConfig {
    /// Spelled in snake_case here (`joint_velocity`), as campaign files and the experts' job ids always had it.
    #[serde(with = "crate::action::snake_case")]
    pub action_mode: ActionMode,
    /// Policy: tanh MLP hidden sizes.
    pub policy_hidden: Vec<usize>,
    pub init_log_std: f64,
    pub min_log_std: f64,
    /// Factor on the last layer's initial weights and biases.
    pub last_layer_scale: f64,
    /// Fixed observation normalisation (mean / std of the first data seen). The reference
    /// policy has none.
    pub obs_norm: bool,
    /// Value baseline: ReLU MLP hidden sizes, Adam learning rate, minibatch, epochs per fit.
    pub baseline_hidden: Vec<usize>,
    pub baseline_lr: f64,
    pub baseline_batch: usize,
    pub baseline_epochs: usize,
    /// Trajectories per NPG iteration.
    pub trajectories: usize,
    pub max_iterations: usize,
    pub gamma: f64,
    pub gae_lambda: f64,
    pub cg_iters: usize,
    pub cg_damping: f64,
    /// Normalised step size: alpha = sqrt(delta / g^T F^-1 g).
    pub delta: f64,
    /// Evaluation: rollouts with the mean action, every `eval_every` iterations.
    pub eval_rollouts: usize,
    /// Rollouts of the final evaluation, on episodes no decision saw: the success the filter
    /// reads. The reference uses `eval_rollouts` (30); more makes the filter's misjudgements
    /// of an expert rarer in both directions.
    pub final_rollouts: usize,
    pub eval_every: usize,
    /// Stop once evaluation success reaches this (confirmed on more episodes).
    pub stop_success: f64,
    /// Fresh attempts (new demos, candidates, training episodes, value baseline and final
    /// episodes) after an attempt whose expert the filter rejects; the first accepted one is
    /// returned. 0 = one attempt, the reference.
    pub restarts: usize,
    /// An expert is accepted at this evaluation success (the stage's filter).
    pub success_filter: f64,
    /// Demo-augmented initialisation (DAPG-style): scripted-controller episodes to record
    /// (0 = none, the reference), Gaussian noise on the executed actions (labels stay clean).
    pub demo_episodes: usize,
    pub demo_action_noise: f64,
    /// Behaviour cloning of the demos before NPG: epochs, Adam learning rate, minibatch.
    pub bc_epochs: usize,
    pub bc_lr: f64,
    pub bc_batch: usize,
    /// Behaviour-cloned candidates (different initialisations and shuffles) tried one after
    /// another until one evaluates at `stop_success`; the best is kept.
    pub bc_candidates: usize,
    /// DAgger after behaviour cloning: rounds of `dagger_episodes` learner-driven episodes
    /// labelled by the scripted controller, each followed by `dagger_epochs` on all data.
    pub dagger_rounds: usize,
    pub dagger_episodes: usize,
    pub dagger_epochs: usize,
    /// Log std set after behaviour cloning (None = keep `init_log_std`).
    pub bc_log_std: Option<f64>,
    /// DAPG demo term in the NPG gradient: weight lambda0 * lambda1^iteration (0 = off).
    pub dapg_lambda0: f64,
    pub dapg_lambda1: f64,
}

impl Default for ExpertConfig {
    fn default() -> Self {
        ExpertConfig {
            action_mode: ActionMode::JointVelocity,
            policy_hidden: vec![64, 64],
            init_log_std: -0.1,
            min_log_std: -1.0,
            last_layer_scale: 0.01,
            obs_norm: false,
            baseline_hidden: vec![128, 128],
            baseline_lr: 1e-3,
            baseline_batch: 64,
            baseline_epochs: 2,
            trajectories: 200,
            max_iterations: 501,
            gamma: 0.995,
            gae_lambda: 0.97,
            cg_iters: 10,
            cg_damping: 1e-4,
            delta: 0.05,
            eval_rollouts: 30,
            final_rollouts: 30,
            eval_every: 1,
            stop_success: 0.95,
            restarts: 0,
            success_filter: 0.90,
            demo_episodes: 0,
            demo_action_noise: 0.0,
            bc_epochs: 0,
            bc_lr: 1e-3,
            bc_batch: 64,
            bc_log_std: None,
            bc_candidates: 1,
            dagger_rounds: 0,
            dagger_episodes: 0,
            dagger_epochs: 0,
            dapg_lambda0: 0.0,
            dapg_lambda1: 0.95,
        }
    }
}

fn bad(field: &'static str, reason: impl Into<String>) -> ConfigError {
    ConfigError {
        field,
        reason: reason.into(),
    }
}

impl ExpertConfig {
    /// The reference recipe (same as `Default`).
    pub fn reference() -> ExpertConfig {
        ExpertConfig::default()
    }

    /// The fast preset: 100 scripted demos with action noise 0.1 (labels clean), behaviour
    /// cloning on normalised observations (up to 3 cloned candidates, best kept), then NPG with
    /// 80 trajectories per iteration, a smaller normalised step (delta 0.02 instead of 0.05: it
    /// fine-tunes a cloned policy), a lower exploration floor (log std -2 instead of -1) and the
    /// DAPG demo term, up to 30 iterations; evaluation every 2. The filter reads 100 final
    /// rollouts instead of 30, and an expert it rejects is trained again once from fresh draws.
    /// (Sim-10, 180 pairs: 179 accepted, median 11.2 core-s; 36 pairs, every task x training
    /// layouts 5-6: 36/36, median 11.7 core-s, every accepted expert >= 0.91 on 100 more
    /// episodes.)
    pub fn fast() -> ExpertConfig {
        ExpertConfig {
            obs_norm: true,
            min_log_std: -2.0,
            trajectories: 80,
            delta: 0.02,
            max_iterations: 30,
            eval_every: 2,
            final_rollouts: 100,
            restarts: 1,
            bc_candidates: 3,
            demo_episodes: 100,
            demo_action_noise: 0.1,
            bc_epochs: 80,
            bc_lr: 2e-3,
            bc_batch: 64,
            bc_log_std: Some(-2.0),
            dapg_lambda0: 0.1,
            dapg_lambda1: 0.95,
            ..ExpertConfig::default()
        }
    }

    /// This config with some fields replaced by JSON values (a campaign's `[collect.npg]`, a
    /// bench's `--set`), then validated. The error names the field: unknown (with the known
    /// ones listed), of the wrong type, or with a bad value.
    pub fn with_overrides<'a>(
        &self,
        overrides: impl IntoIterator<Item = (&'a str, serde_json::Value)>,
    ) -> Result<ExpertConfig, OverrideError> {
        let mut v = serde_json::to_value(self).expect("a config serialises");
        let obj = v.as_object_mut().expect("a config is a table");
        for (key, value) in overrides {
            let Some(slot) = obj.get_mut(key) else {
                let known: Vec<&str> = obj.keys().map(String::as_str).collect();
                return Err(OverrideError {
                    field: Some(key.to_string()),
                    reason: format!("unknown recipe field; known fields: {}", known.join(", ")),
                });
            };
            // check the type field by field, so the error names the field
            let mut one = serde_json::Map::new();
            one.insert(key.to_string(), value.clone());
            if let Err(e) = serde_json::from_value::<ExpertConfig>(serde_json::Value::Object(one)) {
                return Err(OverrideError {
                    field: Some(key.to_string()),
                    reason: e.to_string(),
                });
            }
            *slot = value;
        }
        let cfg: ExpertConfig = serde_json::from_value(v).map_err(|e| OverrideError {
            field: None,
            reason: e.to_string(),
        })?;
        cfg.validate().map_err(|e| OverrideError {
            field: Some(e.field.to_string()),
            reason: e.reason,
        })?;
        Ok(cfg)
    }

    /// Check every field; the error names the first bad one.
    pub fn validate(&self) -> Result<(), ConfigError> {
        let finite = |f: &'static str, v: f64| {
            if v.is_finite() {
                Ok(())
            } else {
                Err(bad(f, "must be finite"))
            }
        };
        let positive = |f: &'static str, v: f64| {
            finite(f, v)?;
            if v > 0.0 {
                Ok(())
            } else {
                Err(bad(f, "must be > 0"))
            }
        };
        let fraction = |f: &'static str, v: f64, zero_ok: bool| {
            finite(f, v)?;
            if (zero_ok && (0.0..=1.0).contains(&v)) || (!zero_ok && v > 0.0 && v <= 1.0) {
                Ok(())
            } else {
                Err(bad(f, "must be in (0, 1]"))
            }
        };
        let layers = |f: &'static str, v: &[usize]| {
            if v.is_empty() || v.contains(&0) || v.iter().any(|&h| h > 4096) {
                Err(bad(f, "needs 1+ hidden layers, each of 1..=4096 units"))
            } else {
                Ok(())
            }
        };
        layers("policy_hidden", &self.policy_hidden)?;
        layers("baseline_hidden", &self.baseline_hidden)?;
        finite("init_log_std", self.init_log_std)?;
        finite("min_log_std", self.min_log_std)?;
        positive("last_layer_scale", self.last_layer_scale)?;
        positive("baseline_lr", self.baseline_lr)?;
        if self.baseline_batch == 0 {
            return Err(bad("baseline_batch", "must be >= 1"));
        }
        if self.trajectories == 0 || self.trajectories > 100_000 {
            return Err(bad("trajectories", "must be in 1..=100000"));
        }
        if self.max_iterations > 100_000 {
            return Err(bad("max_iterations", "must be <= 100000"));
        }
        fraction("gamma", self.gamma, false)?;
        fraction("gae_lambda", self.gae_lambda, true)?;
        if self.cg_iters == 0 {
            return Err(bad("cg_iters", "must be >= 1"));
        }
        finite("cg_damping", self.cg_damping)?;
        if self.cg_damping < 0.0 {
            return Err(bad("cg_damping", "must be >= 0"));
        }
        positive("delta", self.delta)?;
        if self.eval_rollouts == 0 {
            return Err(bad("eval_rollouts", "must be >= 1"));
        }
        if self.final_rollouts == 0 || self.final_rollouts > 100_000 {
            return Err(bad("final_rollouts", "must be in 1..=100000"));
        }
        if self.eval_every == 0 {
            return Err(bad("eval_every", "must be >= 1"));
        }
        fraction("stop_success", self.stop_success, false)?;
        if self.restarts > 10 {
            return Err(bad("restarts", "must be in 0..=10"));
        }
        fraction("success_filter", self.success_filter, false)?;
        finite("demo_action_noise", self.demo_action_noise)?;
        if self.demo_action_noise < 0.0 {
            return Err(bad("demo_action_noise", "must be >= 0"));
        }
        if self.demo_episodes > 0 && self.action_mode != ActionMode::JointVelocity {
            return Err(bad(
                "demo_episodes",
                "scripted demos exist only for action_mode = joint_velocity",
            ));
        }
        positive("bc_lr", self.bc_lr)?;
        if self.bc_candidates == 0 || self.bc_candidates > 100 {
            return Err(bad("bc_candidates", "must be in 1..=100"));
        }
        if self.bc_batch == 0 {
            return Err(bad("bc_batch", "must be >= 1"));
        }
        if let Some(l) = self.bc_log_std {
            finite("bc_log_std", l)?;
        }
        finite("dapg_lambda0", self.dapg_lambda0)?;
        if self.dapg_lambda0 < 0.0 {
            return Err(bad("dapg_lambda0", "must be >= 0"));
        }
        fraction("dapg_lambda1", self.dapg_lambda1, true)?;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_are_the_reference_and_round_trip() {
        let c = ExpertConfig::default();
        assert_eq!(
            (c.trajectories, c.max_iterations, c.eval_rollouts),
            (200, 501, 30)
        );
        assert_eq!(
            (c.gamma, c.gae_lambda, c.delta, c.cg_damping),
            (0.995, 0.97, 0.05, 1e-4)
        );
        assert!(c.validate().is_ok());
        assert!(ExpertConfig::fast().validate().is_ok());
        let j = serde_json::to_string(&ExpertConfig::fast()).unwrap();
        assert_eq!(
            serde_json::from_str::<ExpertConfig>(&j).unwrap(),
            ExpertConfig::fast()
        );
        let partial: ExpertConfig = serde_json::from_str(r#"{"trajectories": 50}"#).unwrap();
        assert_eq!(partial.trajectories, 50);
        assert_eq!(partial.gamma, 0.995);
    }

    #[test]
    fn unknown_fields_and_bad_values_are_named() {
        assert!(serde_json::from_str::<ExpertConfig>(r#"{"trajectorys": 5}"#).is_err());
        let c = ExpertConfig {
            gamma: 1.5,
            ..Default::default()
        };
        assert_eq!(c.validate().unwrap_err().field, "gamma");
        let c = ExpertConfig {
            demo_episodes: 4,
            action_mode: ActionMode::EndEffectorDelta,
            ..Default::default()
        };
        assert_eq!(c.validate().unwrap_err().field, "demo_episodes");
        let c = ExpertConfig {
            policy_hidden: vec![],
            ..Default::default()
        };
        assert_eq!(c.validate().unwrap_err().field, "policy_hidden");
    }

    #[test]
    fn overrides_replace_fields_and_name_bad_ones() {
        let base = ExpertConfig::fast();
        let c = base
            .with_overrides([("trajectories", serde_json::json!(12))])
            .unwrap();
        assert_eq!(c.trajectories, 12);
        assert_eq!(c.demo_episodes, base.demo_episodes);
        let e = base
            .with_overrides([("trajectorys", serde_json::json!(12))])
            .unwrap_err();
        assert_eq!(e.field.as_deref(), Some("trajectorys"));
        assert!(e.reason.contains("known fields"), "{e}");
        let e = base
            .with_overrides([("trajectories", serde_json::json!("many"))])
            .unwrap_err();
        assert_eq!(e.field.as_deref(), Some("trajectories"));
        let e = base
            .with_overrides([("gamma", serde_json::json!(2.0))])
            .unwrap_err();
        assert_eq!(e.field.as_deref(), Some("gamma"));
    }
}
