//! Batch norm folded into the convolution before it (eval mode).
//!
//! With `s[o] = gamma[o] / sqrt(var[o] + eps)`, `BN(conv(x))[o] = conv'(x)[o]` where
//! `w'[o, ..] = w[o, ..] * s[o]` and `b'[o] = (b[o] - mean[o]) * s[o] + beta[o]` (`b = 0`
//! without a bias). For a transposed convolution the output channel is the weight's second
//! axis. Computed in `f64`, rounded once to `f32`.

use crate::spec::{BatchNorm, Conv2d, ConvTranspose2d, NetSpec, Op};

/// Per output channel `(scale, shift)`: `BN(y) = y * scale + shift`, in `f64`.
fn scale_shift(bn: &BatchNorm) -> Vec<(f64, f64)> {
    bn.gamma
        .iter()
        .zip(&bn.beta)
        .zip(bn.mean.iter().zip(&bn.var))
        .map(|((&g, &b), (&m, &v))| {
            let s = f64::from(g) / (f64::from(v) + f64::from(bn.eps)).sqrt();
            (s, f64::from(b) - f64::from(m) * s)
        })
        .collect()
}

fn folded_bias(bias: Option<&[f32]>, ss: &[(f64, f64)]) -> Vec<f32> {
    ss.iter()
        .enumerate()
        .map(|(o, &(s, t))| {
            let b = bias.and_then(|b| b.get(o)).map_or(0.0, |&b| f64::from(b));
            (b * s + t) as f32
        })
        .collect()
}

/// `conv` followed by `bn`, as one convolution with a bias. The spec must be valid (lengths
/// agree); see [`NetSpec::validate`].
pub fn fold_conv(conv: &Conv2d, bn: &BatchNorm) -> Conv2d {
    let ss = scale_shift(bn);
    let per_out = conv.in_channels * conv.kernel[0] * conv.kernel[1];
    let weight = conv
        .weight
        .iter()
        .enumerate()
        .map(|(i, &w)| {
            let (s, _) = ss.get(i / per_out.max(1)).copied().unwrap_or((1.0, 0.0));
            (f64::from(w) * s) as f32
        })
        .collect();
    Conv2d {
        weight,
        bias: Some(folded_bias(conv.bias.as_deref(), &ss)),
        ..conv.clone()
    }
}

/// `conv` followed by `bn`, as one transposed convolution with a bias (weight
/// `[in, out, kh, kw]`: the scale runs along the second axis).
pub fn fold_conv_transpose(conv: &ConvTranspose2d, bn: &BatchNorm) -> ConvTranspose2d {
    let ss = scale_shift(bn);
    let plane = conv.kernel[0] * conv.kernel[1];
    let out = conv.out_channels;
    let weight = conv
        .weight
        .iter()
        .enumerate()
        .map(|(i, &w)| {
            let o = (i / plane.max(1)) % out.max(1);
            let (s, _) = ss.get(o).copied().unwrap_or((1.0, 0.0));
            (f64::from(w) * s) as f32
        })
        .collect();
    ConvTranspose2d {
        weight,
        bias: Some(folded_bias(conv.bias.as_deref(), &ss)),
        ..conv.clone()
    }
}

impl NetSpec {
    /// The same network with every batch norm folded into its convolution (`bn: None`);
    /// the exporter writes exactly this.
    pub fn folded(&self) -> NetSpec {
        let mut spec = self.clone();
        for node in &mut spec.nodes {
            match &mut node.op {
                Op::Conv { conv, bn, .. } => {
                    if let Some(b) = bn.take() {
                        *conv = fold_conv(conv, &b);
                    }
                }
                Op::ConvTranspose { conv, bn, .. } => {
                    if let Some(b) = bn.take() {
                        *conv = fold_conv_transpose(conv, &b);
                    }
                }
                _ => {}
            }
        }
        spec
    }
}
