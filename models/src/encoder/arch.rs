//! The two architectures as data: their convolutions (each followed by a batch norm), how they connect, and the
//! checkpoint's tensor names and shapes derived from that. The inference engine, the trainer, the random
//! initialisation and the checkpoint reader all walk this one description.

use crate::rng::{Rng, mix};

/// An encoder architecture: the vocabulary crate's type (job parameters name it); its layers are here.
pub use cacti_core::params::Arch;

/// Channels of the small encoder: stem, then each stride-2 stage.
pub const SMALL_CHANNELS: [usize; 4] = [32, 48, 96, 256];

/// The keypoint encoder's stem, its three stages and its keypoint maps: (output channels, stride).
pub const KEYPOINT_LAYERS: [(usize, usize); 5] = [(32, 4), (48, 1), (64, 2), (64, 1), (64, 1)];

/// How the last feature map becomes the output vector.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) enum Pool {
    /// the mean over positions, per channel
    Average,
    /// per channel, the softmax over positions and under it the expected x then y (pixel centres in [-1, 1]):
    /// all x first, then all y (2 x channels)
    SpatialSoftmax,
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
        }
    }
}

/// One convolution without bias (weight `[cout, cin, k, k]`) followed by a batch norm (`.weight`, `.bias`,
/// `.running_mean`, `.running_var`).
#[derive(Clone, Debug)]
pub(crate) struct ConvDesc {
    pub cin: usize,
    pub cout: usize,
    pub k: usize,
    pub stride: usize,
    pub pad: usize,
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
}

#[derive(Clone, Debug)]
pub(crate) struct Topology {
    /// conv + bn + ReLU on the normalised input
    pub stem: ConvDesc,
    /// a 3x3 stride-2 max pool (padding 1) after the stem
    pub maxpool: bool,
    pub units: Vec<Unit>,
    pub pool: Pool,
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
        let first = self.spec.len();
        self.spec.push((conv.to_string(), vec![cout, cin, k, k]));
        for s in BN_SUFFIXES {
            self.spec.push((format!("{bn}.{s}"), vec![cout]));
        }
        ConvDesc {
            cin,
            cout,
            k,
            stride,
            pad,
            first,
        }
    }
}

/// The batch-norm tensors of a checkpoint, in order after the conv weight.
pub(crate) const BN_SUFFIXES: [&str; 4] = ["weight", "bias", "running_mean", "running_var"];

/// torchvision's batch-norm epsilon.
pub(crate) const BN_EPS: f32 = 1e-5;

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
            }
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
            let std = (2.0 / (c.cout * c.k * c.k) as f64).sqrt();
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
    }
}
