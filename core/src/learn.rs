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
    /// Standard deviation of Gaussian noise added to the (standardized) embedding inputs of every training
    /// minibatch, visual variants only: the policy then leans on an embedding only as far as it stands out of that
    /// noise. 0 (the default) adds none.
    #[serde(skip_serializing_if = "is_zero")]
    pub embedding_noise: f64,
    /// The same for the simulator-state inputs of the state-based variant (its 54 state values, not the
    /// context): a policy that must act well from a slightly wrong state strays less in closed loop. 0 (the
    /// default) adds none.
    #[serde(skip_serializing_if = "is_zero")]
    pub state_noise: f64,
    /// The probability that a training row's embedding inputs are all set to their training mean (their
    /// standardized zero), visual variants only: modality dropout, so the policy keeps what the context and the
    /// proprioception alone give it and leans on the cameras only where they add to it. 0 (the default) drops none.
    #[serde(skip_serializing_if = "is_zero")]
    pub camera_dropout: f64,
}

fn is_zero(v: &f64) -> bool {
    *v == 0.0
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
            embedding_noise: 0.0,
            camera_dropout: 0.0,
            state_noise: 0.0,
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
        if !(0.0..=10.0).contains(&self.embedding_noise) {
            return bad("embedding_noise", "must be in [0, 10]");
        }
        if !(0.0..=10.0).contains(&self.state_noise) {
            return bad("state_noise", "must be in [0, 10]");
        }
        if !(0.0..1.0).contains(&self.camera_dropout) {
            return bad(
                "camera_dropout",
                "must be in [0, 1): the probability a row's embeddings are dropped",
            );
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

/// MoCo v2 hyperparameters. `Default` is the small-data variant (K 4096, m 0.99, T 0.1);
/// [`MocoConfig::reference`] the paper's recipe (K 65536, m 0.999, T 0.2).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct MocoConfig {
    /// Negatives in the queue (K).
    pub queue: usize,
    /// Momentum of the key encoder (m).
    pub momentum: f64,
    /// InfoNCE temperature (T).
    pub temperature: f64,
    /// Output of the projection head.
    pub proj_dim: usize,
    pub epochs: usize,
    pub batch: usize,
    /// Peak learning rate (cosine schedule to 0 over all steps).
    pub lr: f64,
    pub weight_decay: f64,
    /// SGD momentum.
    pub sgd_momentum: f64,
    /// Random resized crop: area fraction range.
    pub crop_scale: [f64; 2],
    /// Colour jitter strengths: brightness, contrast, saturation, hue.
    pub jitter: [f64; 4],
    pub jitter_p: f64,
    pub grayscale_p: f64,
    pub blur_p: f64,
    pub flip_p: f64,
    /// Training crop resolution (square).
    pub input: usize,
    /// Batch norm statistics per group of this many parts of the batch; the key encoder sees the batch
    /// shuffled across groups (MoCo's shuffle BN, one group per GPU there).
    pub shuffle_bn_groups: usize,
    /// Supervised encoder only: the frozen encoder outputs its head's state estimate (the standardized simulator
    /// state it learned to regress, dimensions that were constant over its frames set to 0) instead of the
    /// pooled features, so a policy on it reads the state the frames show and nothing of their looks.
    pub head_output: bool,
    /// Supervised encoder only: which parts of the simulator state the head regresses.
    #[serde(skip_serializing_if = "StateTargets::is_all")]
    pub state_targets: StateTargets,
    /// Train until the loss flattens: with a window W > 0, `epochs` is the most the training may take, and it stops
    /// after the first epoch where the mean loss of the last W epochs is within [`FLAT_TOLERANCE`] of the mean of
    /// the W before them. 0 (the default) trains exactly `epochs`.
    #[serde(skip_serializing_if = "no_window")]
    pub flat_window: usize,
}

/// The relative improvement of a window's mean loss over the window before it under which a loss is flat.
pub const FLAT_TOLERANCE: f64 = 0.005;

fn no_window(n: &usize) -> bool {
    *n == 0
}

impl MocoConfig {
    /// Whether a training with these per-epoch losses so far has flattened ([`MocoConfig::flat_window`]).
    pub fn flattened(&self, epoch_losses: &[f64]) -> bool {
        let w = self.flat_window;
        if w == 0 || epoch_losses.len() < 2 * w {
            return false;
        }
        let n = epoch_losses.len();
        let mean = |s: &[f64]| s.iter().sum::<f64>() / s.len() as f64;
        let (before, last) = (
            mean(&epoch_losses[n - 2 * w..n - w]),
            mean(&epoch_losses[n - w..]),
        );
        last > before - FLAT_TOLERANCE * before.abs()
    }
}

/// What a supervised encoder's head learns to read from a frame.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum StateTargets {
    /// The whole observation (54 values), velocities and the task's goal errors included, which no still frame
    /// shows (the encoders of the 2026-12-17/18 runs).
    #[default]
    All,
    /// What a frame shows whatever the task: robot q, the 15 object DoFs, the TCP position (27 values; the sim's
    /// `VISIBLE_STATE`).
    Visible,
    /// `visible` and where every object joint's handle is from the TCP (9 x 3 more, 54 values; the sim's
    /// `Env::handle_offsets`): the geometry the state policy reads for its target (the handle's offset), for every
    /// handle, since a frame does not say which one is the task's.
    Handles,
    /// Only the 15 object DoFs (the sim's `OBJECT_STATE`): what a frame shows that the policy's proprioception (the
    /// robot's q, hence its TCP) and context do not, so the head spends nothing on the robot.
    Objects,
}

impl StateTargets {
    pub fn is_all(&self) -> bool {
        *self == StateTargets::All
    }

    /// Where the 15 object DoFs sit in the targets (and so in a `head_output` encoder's estimate per camera).
    pub fn object_dofs_at(&self) -> usize {
        match self {
            StateTargets::All => 18,
            StateTargets::Visible | StateTargets::Handles => 9,
            StateTargets::Objects => 0,
        }
    }
}

impl Default for MocoConfig {
    fn default() -> Self {
        MocoConfig {
            queue: 4096,
            momentum: 0.99,
            temperature: 0.1,
            proj_dim: 128,
            epochs: 10,
            batch: 128,
            lr: 0.06,
            weight_decay: 1e-4,
            sgd_momentum: 0.9,
            crop_scale: [0.2, 1.0],
            jitter: [0.4, 0.4, 0.4, 0.1],
            jitter_p: 0.8,
            grayscale_p: 0.2,
            blur_p: 0.5,
            flip_p: 0.5,
            input: 64,
            shuffle_bn_groups: 4,
            head_output: false,
            state_targets: StateTargets::All,
            flat_window: 0,
        }
    }
}

impl MocoConfig {
    /// The supervised encoder's defaults (`weights = "state"`): its head regresses the simulator state, so a view
    /// must show the whole scene where the frame does. Mild crops (80-100% of the area, which keep every object in
    /// place within a few pixels) instead of MoCo's 20-100%, which cut the target's handle out of most views and
    /// moved the rest; no flips (a mirrored frame shows another state); colour jitter, grayscale and some blur kept,
    /// since they are what teaches features to ignore the looks. 30 epochs at lr 0.3 (the split's best schedule).
    /// The head regresses only the state a frame shows ([`StateTargets::Visible`]).
    pub fn supervised() -> Self {
        MocoConfig {
            state_targets: StateTargets::Visible,
            epochs: 30,
            lr: 0.3,
            crop_scale: [0.8, 1.0],
            blur_p: 0.2,
            flip_p: 0.0,
            ..MocoConfig::default()
        }
    }

    /// MoCo v2 as published: K 65536, m 0.999, T 0.2, 200 epochs of batch 256 at lr 0.03, 224 px crops.
    pub fn reference() -> Self {
        MocoConfig {
            queue: 65536,
            momentum: 0.999,
            temperature: 0.2,
            epochs: 200,
            batch: 256,
            lr: 0.03,
            input: 224,
            shuffle_bn_groups: 8,
            ..MocoConfig::default()
        }
    }

    /// Checks every field; the error names the field and says what is wrong.
    pub fn validate(&self) -> Result<(), (String, String)> {
        fn e(f: &str, m: impl Into<String>) -> Result<(), (String, String)> {
            Err((f.to_string(), m.into()))
        }
        let prob = |v: f64| v.is_finite() && (0.0..=1.0).contains(&v);
        if self.queue == 0 || self.queue > 1 << 20 {
            return e("queue", "must be within 1..=1048576");
        }
        if !(self.momentum.is_finite() && self.momentum >= 0.0 && self.momentum < 1.0) {
            return e("momentum", "must be in [0, 1)");
        }
        if !(self.temperature.is_finite() && self.temperature > 0.0 && self.temperature <= 10.0) {
            return e("temperature", "must be in (0, 10]");
        }
        if self.proj_dim == 0 || self.proj_dim > 4096 {
            return e("proj_dim", "must be within 1..=4096");
        }
        if self.epochs == 0 || self.epochs > 10_000 {
            return e("epochs", "must be within 1..=10000");
        }
        if self.flat_window > 0 && 2 * self.flat_window > self.epochs {
            return e(
                "flat_window",
                "needs two windows of epochs to compare: at most epochs / 2 (epochs is the most it may take)",
            );
        }
        if self.batch < 2 || self.batch > 4096 {
            return e("batch", "must be within 2..=4096");
        }
        if !(self.lr.is_finite() && self.lr > 0.0 && self.lr <= 10.0) {
            return e("lr", "must be in (0, 10]");
        }
        if !(self.weight_decay.is_finite() && (0.0..=1.0).contains(&self.weight_decay)) {
            return e("weight_decay", "must be in [0, 1]");
        }
        if !(self.sgd_momentum.is_finite() && self.sgd_momentum >= 0.0 && self.sgd_momentum < 1.0) {
            return e("sgd_momentum", "must be in [0, 1)");
        }
        let [a, b] = self.crop_scale;
        if !(a.is_finite() && b.is_finite() && a > 0.0 && a <= b && b <= 1.0) {
            return e("crop_scale", "must be [lo, hi] with 0 < lo <= hi <= 1");
        }
        if self.jitter.iter().any(|v| !v.is_finite() || *v < 0.0) {
            return e("jitter", "strengths must be finite and >= 0");
        }
        if self.jitter[0] > 1.0 || self.jitter[1] > 1.0 || self.jitter[2] > 1.0 {
            return e("jitter", "brightness, contrast and saturation must be <= 1");
        }
        if self.jitter[3] > 0.5 {
            return e("jitter", "hue must be <= 0.5");
        }
        for (f, v) in [
            ("jitter_p", self.jitter_p),
            ("grayscale_p", self.grayscale_p),
            ("blur_p", self.blur_p),
            ("flip_p", self.flip_p),
        ] {
            if !prob(v) {
                return e(f, "must be a probability in [0, 1]");
            }
        }
        if self.input < 32 || self.input > 512 {
            return e("input", "must be within 32..=512 (resnet18 needs >= 64)");
        }
        if self.shuffle_bn_groups == 0 || self.batch % self.shuffle_bn_groups != 0 {
            return e("shuffle_bn_groups", "must be >= 1 and divide batch");
        }
        if self.batch / self.shuffle_bn_groups < 2 {
            return e("shuffle_bn_groups", "each group needs at least 2 images");
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_loss_is_flat_when_a_windows_mean_stops_falling() {
        let cfg = MocoConfig {
            flat_window: 2,
            ..MocoConfig::default()
        };
        assert!(
            !cfg.flattened(&[6.0, 5.0, 4.0]),
            "too few epochs to compare two windows"
        );
        assert!(!cfg.flattened(&[6.0, 5.0, 4.0, 3.0]), "still falling");
        assert!(
            cfg.flattened(&[3.0, 3.0, 3.0, 2.995]),
            "within the tolerance"
        );
        assert!(
            !MocoConfig::default().flattened(&[1.0; 10]),
            "off by default: trains every epoch"
        );
        // off by default, so a recipe that does not ask for it serializes as before (job ids)
        assert!(
            !serde_json::to_string(&MocoConfig::default())
                .unwrap()
                .contains("flat_window")
        );
        let bad = MocoConfig {
            flat_window: 6,
            epochs: 10,
            ..MocoConfig::default()
        };
        assert_eq!(bad.validate().unwrap_err().0, "flat_window");
    }
}
