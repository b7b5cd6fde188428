//! The architectures as data: their convolutions (each followed by a batch norm), how they connect, and the
//! checkpoint's tensor names and shapes derived from that. The inference engine, the trainer, the random
//! initialisation and the checkpoint reader all walk this one description.

use crate::rng::{Rng, mix};

/// An encoder architecture: the vocabulary crate's type (job parameters name it); its layers are here.
pub use cacti_core::params::Arch;

/// Channels of the small encoder: stem, then each stride-2 stage.
pub const SMALL_CHANNELS: [usize; 4] = [32, 48, 96, 256];

/// The keypoint encoder's stem, its three stages and its keypoint maps: (output channels, stride).
pub const KEYPOINT_LAYERS: [(usize, usize); 5] = [(32, 4), (48, 1), (64, 2), (64, 1), (64, 1)];

/// How a feature map becomes the output vector (the vocabulary crate's type).
pub use cacti_core::params::Pool;

/// The activation after a batch norm.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) enum Act {
    Relu,
    /// `min(max(x, 0), 6)`: EfficientNet-Lite's
    Relu6,
}

/// Each architecture's layers (the description every other part of the encoder walks).
pub(crate) trait Layers {
    fn topology(self) -> Topology;
}

impl Layers for Arch {
    fn topology(self) -> Topology {
        match self {
            Arch::Small => small_topology(),
            Arch::Resnet18 => resnet18_topology(),
            Arch::Keypoints => keypoint_topology(),
            Arch::EfficientnetLite0 => lite0_topology(),
        }
    }
}

/// How a convolution's inputs connect to its outputs.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) enum ConvKind {
    /// every input channel to every output channel (weight `[cout, cin, k, k]`)
    Dense,
    /// each channel alone (`cin == cout`, weight `[c, 1, k, k]`, torch's `groups = c`)
    Depthwise,
}

/// One convolution without bias followed by a batch norm (`.weight`, `.bias`, `.running_mean`, `.running_var`).
#[derive(Clone, Debug)]
pub(crate) struct ConvDesc {
    pub kind: ConvKind,
    pub cin: usize,
    pub cout: usize,
    pub k: usize,
    pub stride: usize,
    /// zero padding before the first row and column
    pub pad: usize,
    /// zero padding after the last row and column (TensorFlow's "same" padding is asymmetric at stride 2)
    pub pad_end: usize,
    /// Index of the weight tensor in the spec; the four batch-norm tensors follow it.
    pub first: usize,
}

#[derive(Clone, Debug)]
pub(crate) enum Unit {
    /// conv + bn + ReLU
    Plain(ConvDesc),
    /// torchvision's BasicBlock: relu(bn2(conv2(relu(bn1(conv1 x)))) + shortcut), the shortcut being
    /// `downsample` (1x1 conv + bn) where the shape changes.
    Residual {
        c1: ConvDesc,
        c2: ConvDesc,
        down: Option<ConvDesc>,
    },
    /// conv + bn without ReLU: the keypoint maps a spatial softmax reads
    Linear(ConvDesc),
    /// MobileNetV2's inverted residual as EfficientNet-Lite has it (MBConv, no squeeze-excitation): the 1x1
    /// expansion (absent at expansion ratio 1), the depthwise conv, both with the activation, then the 1x1
    /// projection without one; the input added back when `skip` (stride 1, same channels).
    MbConv {
        expand: Option<ConvDesc>,
        depthwise: ConvDesc,
        project: ConvDesc,
        skip: bool,
    },
}

#[derive(Clone, Debug)]
pub(crate) struct Topology {
    /// conv + bn + ReLU on the normalised input
    pub stem: ConvDesc,
    /// a 3x3 stride-2 max pool (padding 1) after the stem
    pub maxpool: bool,
    pub units: Vec<Unit>,
    pub pool: Pool,
    /// after the stem and every plain unit (and inside MBConv blocks)
    pub act: Act,
    pub bn_eps: f32,
    /// names and shapes of every tensor, in checkpoint order
    pub spec: Vec<(String, Vec<usize>)>,
}

struct Builder {
    spec: Vec<(String, Vec<usize>)>,
}

impl Builder {
    fn conv(
        &mut self,
        conv: &str,
        bn: &str,
        cin: usize,
        cout: usize,
        k: usize,
        stride: usize,
        pad: usize,
    ) -> ConvDesc {
        self.push(ConvKind::Dense, conv, bn, cin, cout, k, stride, (pad, pad))
    }

    #[allow(clippy::too_many_arguments)]
    fn push(
        &mut self,
        kind: ConvKind,
        conv: &str,
        bn: &str,
        cin: usize,
        cout: usize,
        k: usize,
        stride: usize,
        (pad, pad_end): (usize, usize),
    ) -> ConvDesc {
        let first = self.spec.len();
        let per_out = match kind {
            ConvKind::Dense => cin,
            ConvKind::Depthwise => 1,
        };
        self.spec
            .push((conv.to_string(), vec![cout, per_out, k, k]));
        for s in BN_SUFFIXES {
            self.spec.push((format!("{bn}.{s}"), vec![cout]));
        }
        ConvDesc {
            kind,
            cin,
            cout,
            k,
            stride,
            pad,
            pad_end,
            first,
        }
    }

    /// A conv with TensorFlow's "same" padding for inputs whose side is a multiple of 32: stride 1 pads
    /// `(k - 1) / 2` on both sides; stride 2 pads `k - 2` in all, the smaller half first (3x3: 0 then 1; 5x5: 1
    /// then 2), as `efficientnet-lite-pytorch`'s static padding does.
    #[allow(clippy::too_many_arguments)]
    fn same(
        &mut self,
        kind: ConvKind,
        conv: &str,
        bn: &str,
        cin: usize,
        cout: usize,
        k: usize,
        stride: usize,
    ) -> ConvDesc {
        let total = match stride {
            1 => k - 1,
            _ => k - 2,
        };
        let pads = (total / 2, total - total / 2);
        self.push(kind, conv, bn, cin, cout, k, stride, pads)
    }
}

/// The batch-norm tensors of a checkpoint, in order after the conv weight.
pub(crate) const BN_SUFFIXES: [&str; 4] = ["weight", "bias", "running_mean", "running_var"];

/// torchvision's batch-norm epsilon (the trainable architectures').
pub(crate) const BN_EPS: f32 = 1e-5;

/// EfficientNet-Lite's stages: (repeats, kernel, stride of the first block, expansion, output channels), after
/// its 32-channel stem (`efficientnet_lite_builder.py`'s `r1_k3_s11_e1_i32_o16` ... `r1_k3_s11_e6_i192_o320`).
const LITE0_STAGES: [(usize, usize, usize, usize, usize); 7] = [
    (1, 3, 1, 1, 16),
    (2, 3, 2, 6, 24),
    (2, 5, 2, 6, 40),
    (3, 3, 2, 6, 80),
    (3, 5, 1, 6, 112),
    (4, 5, 2, 6, 192),
    (1, 3, 1, 6, 320),
];

fn lite0_topology() -> Topology {
    use ConvKind::{Dense, Depthwise};
    let mut b = Builder { spec: Vec::new() };
    let stem = b.same(Dense, "_conv_stem.weight", "_bn0", 3, 32, 3, 2);
    let mut units = Vec::new();
    let mut cin = 32;
    for (repeats, k, stride, e, cout) in LITE0_STAGES {
        for r in 0..repeats {
            let p = format!("_blocks.{}", units.len());
            let s = if r == 0 { stride } else { 1 };
            let mid = cin * e;
            let expand = (e != 1).then(|| {
                b.same(
                    Dense,
                    &format!("{p}._expand_conv.weight"),
                    &format!("{p}._bn0"),
                    cin,
                    mid,
                    1,
                    1,
                )
            });
            let depthwise = b.same(
                Depthwise,
                &format!("{p}._depthwise_conv.weight"),
                &format!("{p}._bn1"),
                mid,
                mid,
                k,
                s,
            );
            let project = b.same(
                Dense,
                &format!("{p}._project_conv.weight"),
                &format!("{p}._bn2"),
                mid,
                cout,
                1,
                1,
            );
            units.push(Unit::MbConv {
                expand,
                depthwise,
                project,
                skip: s == 1 && cin == cout,
            });
            cin = cout;
        }
    }
    units.push(Unit::Plain(b.same(
        Dense,
        "_conv_head.weight",
        "_bn1",
        cin,
        1280,
        1,
        1,
    )));
    Topology {
        stem,
        maxpool: false,
        units,
        pool: Pool::Average,
        act: Act::Relu6,
        bn_eps: 1e-3,
        spec: b.spec,
    }
}

fn small_topology() -> Topology {
    let mut b = Builder { spec: Vec::new() };
    let c = SMALL_CHANNELS;
    let stem = b.conv("stem.conv.weight", "stem.bn", 3, c[0], 4, 4, 0);
    let mut units = Vec::new();
    for i in 1..4 {
        units.push(Unit::Plain(b.conv(
            &format!("stage{i}.conv.weight"),
            &format!("stage{i}.bn"),
            c[i - 1],
            c[i],
            3,
            2,
            1,
        )));
    }
    Topology {
        stem,
        maxpool: false,
        units,
        pool: Pool::Average,
        act: Act::Relu,
        bn_eps: BN_EPS,
        spec: b.spec,
    }
}

fn keypoint_topology() -> Topology {
    let mut b = Builder { spec: Vec::new() };
    let l = KEYPOINT_LAYERS;
    let stem = b.conv("stem.conv.weight", "stem.bn", 3, l[0].0, l[0].1, l[0].1, 0);
    let mut units = Vec::new();
    for i in 1..l.len() {
        let last = i == l.len() - 1;
        let (conv, bn) = if last {
            (
                "keypoints.conv.weight".to_string(),
                "keypoints.bn".to_string(),
            )
        } else {
            (format!("stage{i}.conv.weight"), format!("stage{i}.bn"))
        };
        let c = b.conv(&conv, &bn, l[i - 1].0, l[i].0, 3, l[i].1, 1);
        units.push(if last {
            Unit::Linear(c)
        } else {
            Unit::Plain(c)
        });
    }
    Topology {
        stem,
        maxpool: false,
        units,
        pool: Pool::SpatialSoftmax,
        act: Act::Relu,
        bn_eps: BN_EPS,
        spec: b.spec,
    }
}

fn resnet18_topology() -> Topology {
    let mut b = Builder { spec: Vec::new() };
    let stem = b.conv("conv1.weight", "bn1", 3, 64, 7, 2, 3);
    let mut units = Vec::new();
    for (li, cin, cout, stride) in [
        (1, 64, 64, 1),
        (2, 64, 128, 2),
        (3, 128, 256, 2),
        (4, 256, 512, 2),
    ] {
        for blk in 0..2 {
            let bin = if blk == 0 { cin } else { cout };
            let s = if blk == 0 { stride } else { 1 };
            let p = format!("layer{li}.{blk}");
            let c1 = b.conv(
                &format!("{p}.conv1.weight"),
                &format!("{p}.bn1"),
                bin,
                cout,
                3,
                s,
                1,
            );
            let c2 = b.conv(
                &format!("{p}.conv2.weight"),
                &format!("{p}.bn2"),
                cout,
                cout,
                3,
                1,
                1,
            );
            let down = (s != 1 || bin != cout).then(|| {
                b.conv(
                    &format!("{p}.downsample.0.weight"),
                    &format!("{p}.downsample.1"),
                    bin,
                    cout,
                    1,
                    s,
                    0,
                )
            });
            units.push(Unit::Residual { c1, c2, down });
        }
    }
    Topology {
        stem,
        maxpool: true,
        units,
        pool: Pool::Average,
        act: Act::Relu,
        bn_eps: BN_EPS,
        spec: b.spec,
    }
}

impl Topology {
    /// Every conv in forward order (stem, then per unit c1, c2, downsample).
    pub fn convs(&self) -> Vec<&ConvDesc> {
        let mut v = vec![&self.stem];
        for u in &self.units {
            match u {
                Unit::Plain(c) | Unit::Linear(c) => v.push(c),
                Unit::Residual { c1, c2, down } => {
                    v.push(c1);
                    v.push(c2);
                    if let Some(d) = down {
                        v.push(d);
                    }
                }
                Unit::MbConv {
                    expand,
                    depthwise,
                    project,
                    ..
                } => {
                    v.extend(expand);
                    v.push(depthwise);
                    v.push(project);
                }
            }
        }
        v
    }

    /// Output channels of each unit (the stem first).
    #[cfg(test)]
    pub fn unit_channels(&self) -> Vec<usize> {
        let mut v = vec![self.stem.cout];
        for u in &self.units {
            v.push(match u {
                Unit::Plain(c) | Unit::Linear(c) => c.cout,
                Unit::Residual { c2, .. } => c2.cout,
                Unit::MbConv { project, .. } => project.cout,
            });
        }
        v
    }

    /// Seeded random parameters: conv weights Kaiming-normal (fan-out, as torchvision), batch norm the
    /// identity (weight 1, bias 0, running mean 0, running var 1).
    pub fn random_params(&self, seed: u64) -> Vec<Vec<f32>> {
        let mut params: Vec<Vec<f32>> = self
            .spec
            .iter()
            .map(|(_, s)| vec![0.0; s.iter().product()])
            .collect();
        for c in self.convs() {
            let fan_out = match c.kind {
                ConvKind::Dense => c.cout * c.k * c.k,
                ConvKind::Depthwise => c.k * c.k,
            };
            let std = (2.0 / fan_out as f64).sqrt();
            let mut rng = Rng::new(mix(&[seed, c.first as u64, 0x00e1_c0de]));
            for v in params[c.first].iter_mut() {
                *v = (rng.normal() * std) as f32;
            }
            params[c.first + 1].fill(1.0);
            params[c.first + 4].fill(1.0);
        }
        params
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The vocabulary crate states each architecture's output size without linking the layers: they agree.
    #[test]
    fn the_vocabularys_output_sizes_are_the_layers_own() {
        assert_eq!(Arch::Small.dim(), SMALL_CHANNELS[3]);
        assert_eq!(Arch::Keypoints.dim(), 2 * KEYPOINT_LAYERS[4].0);
        assert_eq!(Arch::Resnet18.dim(), 512);
        assert_eq!(Arch::EfficientnetLite0.dim(), 1280);
        for arch in Arch::ALL {
            let ch = arch.topology().unit_channels();
            assert_eq!(ch.len(), arch.units(), "{arch}");
            for (i, c) in ch.into_iter().enumerate() {
                assert_eq!(arch.channels(i + 1), Some(c), "{arch} unit {}", i + 1);
            }
            assert_eq!(arch.channels(arch.units() + 1), None);
        }
    }

    /// EfficientNet-Lite0's checkpoint layout: 247 tensors (the wheel's 296 less its 49 `num_batches_tracked`
    /// and the 2 of `_fc`, which the encoder does not use), 15 expansions, the head's 1280 x 320.
    #[test]
    fn lite0_has_the_checkpoints_tensors() {
        let t = Arch::EfficientnetLite0.topology();
        assert_eq!(t.spec.len() + 49 + 2, 296);
        assert_eq!(t.units.len(), 17);
        let expansions = t
            .spec
            .iter()
            .filter(|(n, _)| n.ends_with("_expand_conv.weight"))
            .count();
        assert_eq!(expansions, 15);
        let head = t
            .spec
            .iter()
            .find(|(n, _)| n == "_conv_head.weight")
            .expect("head");
        assert_eq!(head.1, vec![1280, 320, 1, 1]);
        let dw = t
            .spec
            .iter()
            .find(|(n, _)| n == "_blocks.15._depthwise_conv.weight")
            .expect("dw");
        assert_eq!(dw.1, vec![1152, 1, 3, 3]);
    }
}
