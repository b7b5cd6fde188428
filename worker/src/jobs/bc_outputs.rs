//! What both BC trainings (`train_bc` on feature rows, `fine_tune` through the encoder) report: each epoch's
//! losses as the job's progress, and the loss curves as its metrics and its `curve` artifact.

use super::JobCtx;
use crate::error::JobError;
use cacti_models::bcnet::BcProgress;

/// Each epoch's losses as the job's progress and metrics; false once the job is cancelled.
pub fn bc_progress(ctx: &JobCtx) -> impl FnMut(&BcProgress) -> bool + '_ {
    move |b: &BcProgress| {
        let msg = format!(
            "epoch {}/{} train {:.5} val {:.5} ({:.0} rows/s)",
            b.epoch, b.epochs, b.train_loss, b.val_loss, b.rows_per_s
        );
        let step = b.epoch as i64;
        ctx.report(
            b.epoch as f64 / b.epochs as f64,
            &msg,
            &[
                ("bc_train_loss", step, b.train_loss),
                ("bc_val_loss", step, b.val_loss),
            ],
        );
        !ctx.is_cancelled()
    }
}

/// The loss curves as the job's metrics (per epoch; validation where there is one) and its `curve` artifact.
pub type Metrics = Vec<(String, i64, f64)>;
pub fn curve_outputs(train: &[f64], val: &[f64]) -> Result<(Metrics, Vec<u8>), JobError> {
    let mut metrics = Vec::new();
    for (e, (t, v)) in train.iter().zip(val).enumerate() {
        metrics.push(("bc_train_loss".to_string(), e as i64 + 1, *t));
        if v.is_finite() {
            metrics.push(("bc_val_loss".to_string(), e as i64 + 1, *v));
        }
    }
    let curve = serde_json::to_vec(&serde_json::json!({"train": train, "val": val}))
        .map_err(|e| JobError::Fatal(e.to_string()))?;
    Ok((metrics, curve))
}
