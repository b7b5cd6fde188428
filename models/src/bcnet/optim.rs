//! AdamW fused into one pass over each parameter tensor (in place of candle-nn's fourteen tensor ops).

/// PyTorch's AdamW with candle-nn's defaults (betas 0.9 / 0.999, eps 1e-8, decoupled weight decay on every
/// tensor), over the flat parameter tensors in place: one pass per tensor and step, where candle-nn's `AdamW`
/// makes fourteen tensor operations, each a new buffer, per tensor (most of a step's time at these sizes).
pub(super) struct FusedAdamW {
    weight_decay: f64,
    m: Vec<Vec<f32>>,
    v: Vec<Vec<f32>>,
    t: i32,
}

impl FusedAdamW {
    pub(super) fn new(params: &[Vec<f32>], weight_decay: f64) -> FusedAdamW {
        FusedAdamW {
            weight_decay,
            m: params.iter().map(|p| vec![0.0; p.len()]).collect(),
            v: params.iter().map(|p| vec![0.0; p.len()]).collect(),
            t: 0,
        }
    }

    pub(super) fn step(&mut self, params: &mut [Vec<f32>], grads: &[Vec<f32>], lr: f64) {
        const B1: f64 = 0.9;
        const B2: f64 = 0.999;
        const EPS: f32 = 1e-8;
        self.t += 1;
        let scale_m = (1.0 / (1.0 - B1.powi(self.t))) as f32;
        let scale_v = (1.0 / (1.0 - B2.powi(self.t))) as f32;
        let decay = (1.0 - lr * self.weight_decay) as f32;
        let (b1, b2, lr) = (B1 as f32, B2 as f32, lr as f32);
        for ((p, g), (m, v)) in params
            .iter_mut()
            .zip(grads)
            .zip(self.m.iter_mut().zip(self.v.iter_mut()))
        {
            for (((p, &g), m), v) in p.iter_mut().zip(g).zip(m.iter_mut()).zip(v.iter_mut()) {
                *m = *m * b1 + g * (1.0 - b1);
                *v = *v * b2 + g * g * (1.0 - b2);
                let step = (*m * scale_m) / ((*v * scale_v).sqrt() + EPS);
                *p = *p * decay - step * lr;
            }
        }
    }
}
