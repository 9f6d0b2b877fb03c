//! The network topology of ALGORITHMS.md §8 as a [`NetSpec`] with seeded random weights:
//! for tests and benchmarks before a trained network exists.
//!
//! Encoder: five blocks of conv3x3-BN-ReLU layers, 2x2 max-pool after each of the first
//! three; blocks 1-4 brought to 1/4 resolution (block 1 by a 4x4 max-pool, block 2 by a 2x2
//! max-pool, block 3 as is, block 4 by nearest upsampling x2), concatenated, into block 5.
//! Two decoders (`occ`, `cost`): transposed conv stride 2 -BN-ReLU, conv3x3-BN-ReLU,
//! transposed conv stride 2 -BN-ReLU, conv3x3-BN-ReLU, then a conv to the horizons with a
//! bias and no activation. Outputs: `occ/head` (occupancy logits), `cost/head` (residual
//! cost), `[1, horizons, H, W]`. H and W must be multiples of 8.

use crate::spec::{BatchNorm, Conv2d, ConvTranspose2d, NetSpec, Node, Op};

/// Sizes of the network.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Topology {
    /// Input `[1, in_channels, height, width]`.
    pub in_channels: usize,
    /// Input rows (a multiple of 8).
    pub height: usize,
    /// Input columns (a multiple of 8).
    pub width: usize,
    /// Whether the input is `u8` (then a [`Op::CastF32`] node `cast` comes first).
    pub input_u8: bool,
    /// Conv layers per encoder block.
    pub block_layers: [usize; 5],
    /// Channels per encoder block.
    pub block_channels: [usize; 5],
    /// Channels of the two decoder stages (after each transposed conv).
    pub decoder_channels: [usize; 2],
    /// Output channels of each head (horizons).
    pub out_channels: usize,
    /// Kernel of the transposed convs: 2 (padding 0) or 4 (padding 1), both exactly x2.
    pub up_kernel: usize,
    /// Kernel of the heads (1 or 3; padding keeps the size).
    pub head_kernel: usize,
}

impl Topology {
    /// ALGORITHMS.md §8: blocks [2, 2, 3, 6, 5] x [32, 64, 128, 256, 256], decoders 128, 64.
    pub fn paper(in_channels: usize, height: usize, width: usize, out_channels: usize) -> Self {
        Topology {
            in_channels,
            height,
            width,
            input_u8: true,
            block_layers: [2, 2, 3, 6, 5],
            block_channels: [32, 64, 128, 256, 256],
            decoder_channels: [128, 64],
            out_channels,
            up_kernel: 2,
            head_kernel: 3,
        }
    }

    /// The same topology with few channels, for fast tests.
    pub fn tiny(in_channels: usize, height: usize, width: usize, out_channels: usize) -> Self {
        Topology {
            block_channels: [4, 4, 6, 8, 8],
            decoder_channels: [6, 4],
            ..Topology::paper(in_channels, height, width, out_channels)
        }
    }
}

/// SplitMix64: a small deterministic generator (no dependency).
#[derive(Debug, Clone)]
pub struct Rng(u64);

impl Rng {
    /// A generator from `seed`.
    pub fn new(seed: u64) -> Self {
        Rng(seed)
    }

    /// Next 64 random bits.
    pub fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    /// Uniform in `[lo, hi)`.
    pub fn uniform(&mut self, lo: f32, hi: f32) -> f32 {
        let u = (self.next_u64() >> 40) as f32 / (1u64 << 24) as f32;
        lo + (hi - lo) * u
    }

    /// `n` values uniform in `[-a, a)`.
    pub fn symmetric(&mut self, n: usize, a: f32) -> Vec<f32> {
        (0..n).map(|_| self.uniform(-a, a)).collect()
    }
}

/// Random eval-mode batch norm statistics around the identity.
pub fn random_bn(rng: &mut Rng, channels: usize) -> BatchNorm {
    BatchNorm {
        gamma: (0..channels).map(|_| rng.uniform(0.5, 1.5)).collect(),
        beta: rng.symmetric(channels, 0.2),
        mean: rng.symmetric(channels, 0.2),
        var: (0..channels).map(|_| rng.uniform(0.5, 2.0)).collect(),
        eps: 1e-5,
    }
}

/// A conv with He-uniform weights (`a = sqrt(6 / fan_in)`) and, if `bias`, a small bias.
pub fn random_conv(
    rng: &mut Rng,
    in_channels: usize,
    out_channels: usize,
    kernel: usize,
    stride: usize,
    padding: usize,
    bias: bool,
) -> Conv2d {
    let fan_in = in_channels * kernel * kernel;
    let a = (6.0 / fan_in.max(1) as f32).sqrt();
    Conv2d {
        in_channels,
        out_channels,
        kernel: [kernel, kernel],
        stride: [stride, stride],
        padding: [padding, padding],
        weight: rng.symmetric(out_channels * fan_in, a),
        bias: bias.then(|| rng.symmetric(out_channels, 0.1)),
    }
}

/// A transposed conv with He-uniform weights (fan in `in * k * k / stride^2`, the inputs
/// that reach one output).
pub fn random_conv_transpose(
    rng: &mut Rng,
    in_channels: usize,
    out_channels: usize,
    kernel: usize,
    stride: usize,
    padding: usize,
    bias: bool,
) -> ConvTranspose2d {
    let fan_in = (in_channels * kernel * kernel / (stride * stride)).max(1);
    let a = (6.0 / fan_in as f32).sqrt();
    ConvTranspose2d {
        in_channels,
        out_channels,
        kernel: [kernel, kernel],
        stride: [stride, stride],
        padding: [padding, padding],
        weight: rng.symmetric(in_channels * out_channels * kernel * kernel, a),
        bias: bias.then(|| rng.symmetric(out_channels, 0.1)),
    }
}

struct Net {
    rng: Rng,
    nodes: Vec<Node>,
}

impl Net {
    fn push(&mut self, name: String, op: Op, inputs: Vec<String>) -> String {
        self.nodes.push(Node {
            name: name.clone(),
            op,
            inputs,
        });
        name
    }

    fn conv_bn_relu(&mut self, name: String, x: String, cin: usize, cout: usize) -> String {
        let conv = random_conv(&mut self.rng, cin, cout, 3, 1, 1, false);
        let bn = Some(random_bn(&mut self.rng, cout));
        self.push(
            name,
            Op::Conv {
                conv,
                bn,
                relu: true,
            },
            vec![x],
        )
    }

    fn up(&mut self, name: String, x: String, cin: usize, cout: usize, kernel: usize) -> String {
        let pad = kernel.saturating_sub(2) / 2;
        let conv = random_conv_transpose(&mut self.rng, cin, cout, kernel, 2, pad, false);
        let bn = Some(random_bn(&mut self.rng, cout));
        self.push(
            name,
            Op::ConvTranspose {
                conv,
                bn,
                relu: true,
            },
            vec![x],
        )
    }
}

/// The §8 network of `topology` with weights drawn from `seed`. Node names: `cast`,
/// `enc{b}.{l}`, `pool{b}`, `enc1/q` (pool 4), `enc2/q` (pool 2), `enc4/q` (upsample 2),
/// `cat`, `{occ,cost}/up1`, `/conv1`, `/up2`, `/conv2`, `/head`. Input `bev`.
pub fn network(topology: &Topology, seed: u64) -> NetSpec {
    let t = topology;
    let mut net = Net {
        rng: Rng::new(seed),
        nodes: Vec::new(),
    };
    let mut x = "bev".to_string();
    if t.input_u8 {
        x = net.push("cast".to_string(), Op::CastF32, vec![x]);
    }
    let mut cin = t.in_channels;
    let mut block_out: Vec<String> = Vec::new();
    for b in 0..5 {
        if b == 4 {
            // Blocks 1-4 at 1/4 resolution, concatenated.
            let b1 = net.push(
                "enc1/q".to_string(),
                Op::MaxPool { size: 4 },
                vec![block_out[0].clone()],
            );
            let b2 = net.push(
                "enc2/q".to_string(),
                Op::MaxPool { size: 2 },
                vec![block_out[1].clone()],
            );
            let b4 = net.push(
                "enc4/q".to_string(),
                Op::UpsampleNearest { factor: 2 },
                vec![block_out[3].clone()],
            );
            x = net.push(
                "cat".to_string(),
                Op::Concat,
                vec![b1, b2, block_out[2].clone(), b4],
            );
            cin = t.block_channels[..4].iter().sum();
        }
        for l in 0..t.block_layers[b] {
            let cout = t.block_channels[b];
            x = net.conv_bn_relu(format!("enc{}.{l}", b + 1), x, cin, cout);
            cin = cout;
        }
        block_out.push(x.clone());
        if b < 3 {
            x = net.push(format!("pool{}", b + 1), Op::MaxPool { size: 2 }, vec![x]);
        }
    }
    let trunk = x;
    let mut outputs = Vec::new();
    for head in ["occ", "cost"] {
        let [d1, d2] = t.decoder_channels;
        let mut y = net.up(format!("{head}/up1"), trunk.clone(), cin, d1, t.up_kernel);
        y = net.conv_bn_relu(format!("{head}/conv1"), y, d1, d1);
        y = net.up(format!("{head}/up2"), y, d1, d2, t.up_kernel);
        y = net.conv_bn_relu(format!("{head}/conv2"), y, d2, d2);
        let k = t.head_kernel;
        let conv = random_conv(&mut net.rng, d2, t.out_channels, k, 1, k / 2, true);
        let name = net.push(
            format!("{head}/head"),
            Op::Conv {
                conv,
                bn: None,
                relu: false,
            },
            vec![y],
        );
        outputs.push(name);
    }
    NetSpec {
        input: "bev".to_string(),
        input_shape: [1, t.in_channels, t.height, t.width],
        input_u8: t.input_u8,
        nodes: net.nodes,
        outputs,
        metadata: Vec::new(),
    }
}
