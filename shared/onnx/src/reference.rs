//! A plain Rust forward pass over the IR, the test oracle: eval mode, batch norm applied
//! as written (not folded), loops over every output value, sums in `f64`.

use std::borrow::Cow;

use crate::check::Checked;
use crate::error::OnnxError;
use crate::spec::{BatchNorm, Conv2d, ConvTranspose2d, NetSpec, Op};

/// A `[C, H, W]` tensor (batch 1), row-major; the graph input is borrowed.
#[derive(Debug, Clone)]
struct Tensor<'a> {
    c: usize,
    h: usize,
    w: usize,
    data: Cow<'a, [f32]>,
}

/// The output positions `lo..hi` whose input `o * stride + k - pad` lies in `0..n_in`.
fn valid_outputs(k: usize, pad: usize, stride: usize, n_in: usize, n_out: usize) -> (usize, usize) {
    let lo = pad.saturating_sub(k).div_ceil(stride);
    let hi = if n_in + pad > k {
        ((n_in - 1 + pad - k) / stride + 1).min(n_out)
    } else {
        0
    };
    (lo.min(hi), hi)
}

fn conv(x: &Tensor, conv: &Conv2d, out_shape: [usize; 4]) -> Vec<f64> {
    let [_, oc, oh, ow] = out_shape;
    let [kh, kw] = conv.kernel;
    let [sh, sw] = conv.stride;
    let [ph, pw] = conv.padding;
    let mut out = vec![0.0f64; oc * oh * ow];
    for o in 0..oc {
        let plane = &mut out[o * oh * ow..(o + 1) * oh * ow];
        let b = conv.bias.as_ref().map_or(0.0, |b| f64::from(b[o]));
        plane.fill(b);
        for i in 0..conv.in_channels {
            let xin = &x.data[i * x.h * x.w..(i + 1) * x.h * x.w];
            for ky in 0..kh {
                for kx in 0..kw {
                    let wv =
                        f64::from(conv.weight[((o * conv.in_channels + i) * kh + ky) * kw + kx]);
                    for oy in 0..oh {
                        // iy = oy * sh + ky - ph
                        let Some(iy) = (oy * sh + ky).checked_sub(ph).filter(|&v| v < x.h) else {
                            continue;
                        };
                        let row = &xin[iy * x.w..(iy + 1) * x.w];
                        let orow = &mut plane[oy * ow..(oy + 1) * ow];
                        let (lo, hi) = valid_outputs(kx, pw, sw, x.w, ow);
                        if lo == hi {
                            continue;
                        }
                        if sw == 1 {
                            let src = &row[lo + kx - pw..hi + kx - pw];
                            for (acc, &v) in orow[lo..hi].iter_mut().zip(src) {
                                *acc += wv * f64::from(v);
                            }
                        } else {
                            for (ox, acc) in orow.iter_mut().enumerate().take(hi).skip(lo) {
                                *acc += wv * f64::from(row[ox * sw + kx - pw]);
                            }
                        }
                    }
                }
            }
        }
    }
    out
}

fn conv_transpose(x: &Tensor, conv: &ConvTranspose2d, out_shape: [usize; 4]) -> Vec<f64> {
    let [_, oc, oh, ow] = out_shape;
    let [kh, kw] = conv.kernel;
    let [sh, sw] = conv.stride;
    let [ph, pw] = conv.padding;
    let mut out = vec![0.0f64; oc * oh * ow];
    for o in 0..oc {
        let plane = &mut out[o * oh * ow..(o + 1) * oh * ow];
        let b = conv.bias.as_ref().map_or(0.0, |b| f64::from(b[o]));
        plane.fill(b);
        for i in 0..conv.in_channels {
            let xin = &x.data[i * x.h * x.w..(i + 1) * x.h * x.w];
            for ky in 0..kh {
                for kx in 0..kw {
                    let wv = f64::from(conv.weight[((i * oc + o) * kh + ky) * kw + kx]);
                    for iy in 0..x.h {
                        // oy = iy * sh + ky - ph
                        let Some(oy) = (iy * sh + ky).checked_sub(ph).filter(|&v| v < oh) else {
                            continue;
                        };
                        for ix in 0..x.w {
                            if let Some(ox) = (ix * sw + kx).checked_sub(pw).filter(|&v| v < ow) {
                                plane[oy * ow + ox] += wv * f64::from(xin[iy * x.w + ix]);
                            }
                        }
                    }
                }
            }
        }
    }
    out
}

/// Batch norm (eval mode, unfolded), then ReLU, then rounding to `f32`.
fn finish(
    mut y: Vec<f64>,
    bn: Option<&BatchNorm>,
    relu: bool,
    shape: [usize; 4],
) -> Tensor<'static> {
    let [_, c, h, w] = shape;
    if let Some(bn) = bn {
        for (ch, plane) in y.chunks_mut(h * w).enumerate() {
            let inv = 1.0 / (f64::from(bn.var[ch]) + f64::from(bn.eps)).sqrt();
            for v in plane {
                *v = (*v - f64::from(bn.mean[ch])) * inv * f64::from(bn.gamma[ch])
                    + f64::from(bn.beta[ch]);
            }
        }
    }
    if relu {
        for v in &mut y {
            *v = v.max(0.0);
        }
    }
    Tensor {
        c,
        h,
        w,
        data: Cow::Owned(y.into_iter().map(|v| v as f32).collect()),
    }
}

fn max_pool(x: &Tensor, size: usize) -> Tensor<'static> {
    let (oh, ow) = (x.h / size, x.w / size);
    let mut data = Vec::with_capacity(x.c * oh * ow);
    for c in 0..x.c {
        for oy in 0..oh {
            for ox in 0..ow {
                let mut m = f32::NEG_INFINITY;
                for dy in 0..size {
                    for dx in 0..size {
                        m = m.max(x.data[(c * x.h + oy * size + dy) * x.w + ox * size + dx]);
                    }
                }
                data.push(m);
            }
        }
    }
    Tensor {
        c: x.c,
        h: oh,
        w: ow,
        data: Cow::Owned(data),
    }
}

fn upsample(x: &Tensor, f: usize) -> Tensor<'static> {
    let (oh, ow) = (x.h * f, x.w * f);
    let mut data = Vec::with_capacity(x.c * oh * ow);
    for c in 0..x.c {
        for oy in 0..oh {
            for ox in 0..ow {
                data.push(x.data[(c * x.h + oy / f) * x.w + ox / f]);
            }
        }
    }
    Tensor {
        c: x.c,
        h: oh,
        w: ow,
        data: Cow::Owned(data),
    }
}

fn internal(index: usize, node: &str, reason: &str) -> OnnxError {
    OnnxError::Node {
        index,
        node: node.to_string(),
        reason: reason.to_string(),
    }
}

/// Runs the spec on `input` (`[1, C, H, W]` row-major; for a `u8` spec, `f32` values that
/// are whole numbers in 0..=255). Returns each output, in `spec.outputs` order, row-major
/// `[1, C, H, W]`. Validates the spec first.
pub fn forward(spec: &NetSpec, input: &[f32]) -> Result<Vec<Vec<f32>>, OnnxError> {
    let checked: Checked = spec.check()?;
    let [_, c, h, w] = spec.input_shape;
    if input.len() != c * h * w {
        return Err(OnnxError::InputLength {
            expected: c * h * w,
            got: input.len(),
            shape: spec.input_shape,
        });
    }
    if spec.input_u8
        && let Some(index) = input
            .iter()
            .position(|&v| !(0.0..=255.0).contains(&v) || v.fract() != 0.0)
    {
        return Err(OnnxError::InputNotU8 {
            index,
            value: input[index],
        });
    }
    let graph_input = Tensor {
        c,
        h,
        w,
        data: Cow::Borrowed(input),
    };
    let mut values: Vec<Tensor> = Vec::with_capacity(spec.nodes.len());
    for (index, node) in spec.nodes.iter().enumerate() {
        let mut ins: Vec<&Tensor> = Vec::with_capacity(node.inputs.len());
        for name in &node.inputs {
            let t = match checked.names.get(name) {
                Some(None) => &graph_input,
                Some(Some(i)) => values
                    .get(*i)
                    .ok_or_else(|| internal(index, &node.name, "input computed later"))?,
                None => return Err(internal(index, &node.name, "unknown input")),
            };
            ins.push(t);
        }
        let shape = checked.nodes[index].shape;
        let first = *ins
            .first()
            .ok_or_else(|| internal(index, &node.name, "no input"))?;
        let out = match &node.op {
            Op::Conv { conv: c, bn, relu } => {
                finish(conv(first, c, shape), bn.as_ref(), *relu, shape)
            }
            Op::ConvTranspose { conv: c, bn, relu } => {
                finish(conv_transpose(first, c, shape), bn.as_ref(), *relu, shape)
            }
            Op::MaxPool { size } => max_pool(first, *size),
            Op::UpsampleNearest { factor } => upsample(first, *factor),
            Op::Concat => Tensor {
                c: shape[1],
                h: shape[2],
                w: shape[3],
                data: Cow::Owned(ins.iter().flat_map(|t| t.data.iter().copied()).collect()),
            },
            Op::CastF32 => first.clone(),
        };
        values.push(out);
    }
    spec.outputs
        .iter()
        .map(|o| match checked.names.get(o) {
            Some(Some(i)) => {
                values
                    .get(*i)
                    .map(|t| t.data.to_vec())
                    .ok_or_else(|| OnnxError::Spec {
                        reason: format!("output {o:?} was not computed"),
                    })
            }
            _ => Err(OnnxError::Spec {
                reason: format!("output {o:?} names no node"),
            }),
        })
        .collect()
}

/// [`forward`] on a `u8` input (cast to `f32`; works for `f32` and `u8` specs alike).
pub fn forward_u8(spec: &NetSpec, input: &[u8]) -> Result<Vec<Vec<f32>>, OnnxError> {
    let x: Vec<f32> = input.iter().map(|&v| f32::from(v)).collect();
    forward(spec, &x)
}

/// The tolerance measure of the parity tests: `max_i |got_i - want_i| / max(1e-6,
/// max_i |want_i|)`, the largest difference relative to the largest reference magnitude
/// of the tensor. Infinite when the lengths differ or any value is not finite.
pub fn max_relative_error(got: &[f32], want: &[f32]) -> f64 {
    if got.len() != want.len() {
        return f64::INFINITY;
    }
    let mut diff = 0.0f64;
    let mut scale = 1e-6f64;
    for (&g, &w) in got.iter().zip(want) {
        if !(g.is_finite() && w.is_finite()) {
            return f64::INFINITY;
        }
        diff = diff.max((f64::from(g) - f64::from(w)).abs());
        scale = scale.max(f64::from(w).abs());
    }
    diff / scale
}
