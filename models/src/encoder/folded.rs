//! A convolution as the frozen inference engine runs it (batch norm folded into its weights and bias) and the
//! shape of the NHWC group of images it runs on: the types the engine (`infer`) and its depthwise kernel share.

use super::arch::ConvKind;

/// A conv with its batch norm folded in: `w` is `[k, k, cin] x cout` row-major (the im2col order), or for a
/// depthwise conv `[k, k] x c`; `b` the bias.
#[derive(Clone, Debug)]
pub(crate) struct FConv {
    pub kind: ConvKind,
    pub k: usize,
    pub stride: usize,
    pub pad: usize,
    pub pad_end: usize,
    pub cin: usize,
    pub cout: usize,
    pub w: Vec<f32>,
    pub b: Vec<f32>,
    /// a 3x3 stride-1 conv with channels in blocks of 16: Winograd applies
    pub wino: bool,
    /// its F(2x2, 3x3) and F(4x4, 3x3) weights, made on first use
    pub wino2: std::sync::OnceLock<Vec<f32>>,
    pub wino4: std::sync::OnceLock<Vec<f32>>,
}

impl FConv {
    pub(crate) fn out_side(&self, n: usize) -> usize {
        (n + self.pad + self.pad_end - self.k) / self.stride + 1
    }
}

/// A group of `g` NHWC images of `h x w`.
#[derive(Clone, Copy, Debug)]
pub(crate) struct Shape {
    pub g: usize,
    pub h: usize,
    pub w: usize,
}
