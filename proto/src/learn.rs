//! Hyperparameters of the stage 3-4 learners (MoCo encoders, the BC policy) as the campaign file states them:
//! plain serde structs with defaults and a validation pass, shared by the coordinator (which checks a campaign
//! before planning it) and the models (which train with them), so both read one definition.

use serde::{Deserialize, Serialize};

/// Training hyperparameters of the BC policy (the `[train]` section's network and optimizer fields).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct BcConfig {
    /// Hidden layer widths (ReLU).
    pub hidden: Vec<usize>,
    pub epochs: usize,
    pub batch: usize,
    /// Peak learning rate (AdamW).
    pub lr: f64,
    pub weight_decay: f64,
    /// Fraction of the steps spent warming the learning rate up linearly.
    pub warmup: f64,
    /// Final learning rate as a fraction of the peak (cosine decay).
    pub final_lr_frac: f64,
    /// Fraction of whole episodes held out for the validation loss.
    pub val_fraction: f64,
    /// Memory for rows kept at once; beyond it shards are streamed in windows.
    pub buffer_mb: usize,
    pub log_sigma_init: f64,
}

impl Default for BcConfig {
    fn default() -> Self {
        BcConfig {
            hidden: vec![512, 512, 512],
            epochs: 40,
            batch: 256,
            lr: 1e-3,
            weight_decay: 1e-4,
            warmup: 0.02,
            final_lr_frac: 0.02,
            val_fraction: 0.05,
            buffer_mb: 2048,
            log_sigma_init: -1.0,
        }
    }
}

impl BcConfig {
    /// Checks every field; the error names the field and says what is wrong.
    pub fn validate(&self) -> Result<(), (String, String)> {
        let bad = |f: &str, m: &str| Err((f.to_string(), m.to_string()));
        if self.hidden.is_empty() || self.hidden.len() > 8 {
            return bad("hidden", "must list 1 to 8 layer widths");
        }
        if self.hidden.iter().any(|&h| h == 0 || h > 8192) {
            return bad("hidden", "each width must be in 1..=8192");
        }
        if self.epochs == 0 || self.epochs > 100_000 {
            return bad("epochs", "must be in 1..=100000");
        }
        if self.batch == 0 || self.batch > 1 << 20 {
            return bad("batch", "must be in 1..=1048576");
        }
        if !(self.lr > 0.0 && self.lr <= 1.0) {
            return bad("lr", "must be in (0, 1]");
        }
        if !(0.0..=1.0).contains(&self.weight_decay) {
            return bad("weight_decay", "must be in [0, 1]");
        }
        if !(0.0..1.0).contains(&self.warmup) {
            return bad("warmup", "must be in [0, 1)");
        }
        if !(0.0..=1.0).contains(&self.final_lr_frac) {
            return bad("final_lr_frac", "must be in [0, 1]");
        }
        if !(0.0..0.9).contains(&self.val_fraction) {
            return bad("val_fraction", "must be in [0, 0.9)");
        }
        if self.buffer_mb == 0 {
            return bad("buffer_mb", "must be at least 1");
        }
        if !(-10.0..=2.0).contains(&self.log_sigma_init) {
            return bad("log_sigma_init", "must be in [-10, 2]");
        }
        Ok(())
    }

    /// The learning rate at a step of a run of `total` steps.
    pub fn lr_at(&self, step: usize, total: usize) -> f64 {
        let total = total.max(1) as f64;
        let s = step as f64;
        let warm = (self.warmup * total).max(1.0);
        if s < warm {
            return self.lr * (s + 1.0) / warm;
        }
        let p = ((s - warm) / (total - warm).max(1.0)).clamp(0.0, 1.0);
        let lo = self.lr * self.final_lr_frac;
        lo + (self.lr - lo) * 0.5 * (1.0 + (std::f64::consts::PI * p).cos())
    }
}
