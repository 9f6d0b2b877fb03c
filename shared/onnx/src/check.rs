//! Validation and shape inference over the IR: every node's inputs exist and come earlier,
//! arities, weight lengths and channel counts agree, spatial sizes stay positive and match
//! where they must (concat), and the outputs name nodes.

use std::collections::HashMap;

use crate::error::OnnxError;
use crate::spec::{BatchNorm, Conv2d, ConvTranspose2d, NetSpec, Node, Op};

/// Element type of a tensor in the graph.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ElemType {
    /// `f32`.
    F32,
    /// `u8` (only the graph input, when `NetSpec::input_u8`).
    U8,
}

/// A tensor's type and shape `[1, C, H, W]`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct TensorInfo {
    /// Element type.
    pub elem: ElemType,
    /// `[1, C, H, W]`.
    pub shape: [usize; 4],
}

/// A checked spec: the graph input's and every node's tensor, by position.
#[derive(Debug, Clone)]
pub(crate) struct Checked {
    pub(crate) input: TensorInfo,
    pub(crate) nodes: Vec<TensorInfo>,
    /// Tensor name -> `None` for the graph input, `Some(i)` for node `i`.
    pub(crate) names: HashMap<String, Option<usize>>,
}

impl Checked {
    pub(crate) fn info(&self, name: &str) -> Option<TensorInfo> {
        match self.names.get(name)? {
            None => Some(self.input),
            Some(i) => self.nodes.get(*i).copied(),
        }
    }
}

fn spec_err(reason: impl Into<String>) -> OnnxError {
    OnnxError::Spec {
        reason: reason.into(),
    }
}

fn check_values(what: &str, values: &[f32], expected: usize) -> Result<(), String> {
    if values.len() != expected {
        return Err(format!(
            "{what} has {} values, {expected} expected",
            values.len()
        ));
    }
    if let Some(i) = values.iter().position(|v| !v.is_finite()) {
        return Err(format!("{what}[{i}] is {} (not finite)", values[i]));
    }
    Ok(())
}

fn check_bn(bn: &BatchNorm, channels: usize) -> Result<(), String> {
    for (what, v) in [
        ("batch norm gamma", &bn.gamma),
        ("batch norm beta", &bn.beta),
        ("batch norm mean", &bn.mean),
        ("batch norm var", &bn.var),
    ] {
        check_values(what, v, channels)?;
    }
    if !(bn.eps.is_finite() && bn.eps >= 0.0) {
        return Err(format!(
            "batch norm eps is {}, must be finite and >= 0",
            bn.eps
        ));
    }
    if let Some(c) = bn
        .var
        .iter()
        .position(|&v| f64::from(v) + f64::from(bn.eps) <= 0.0)
    {
        return Err(format!(
            "batch norm var[{c}] + eps = {} must be > 0",
            f64::from(bn.var[c]) + f64::from(bn.eps)
        ));
    }
    Ok(())
}

fn check_geometry(kernel: [usize; 2], stride: [usize; 2]) -> Result<(), String> {
    if kernel.contains(&0) {
        return Err(format!("kernel {kernel:?} has a zero size"));
    }
    if stride.contains(&0) {
        return Err(format!("stride {stride:?} has a zero size"));
    }
    Ok(())
}

fn conv_shape(conv: &Conv2d, x: [usize; 4]) -> Result<[usize; 4], String> {
    check_geometry(conv.kernel, conv.stride)?;
    if conv.in_channels == 0 || conv.out_channels == 0 {
        return Err("zero in or out channels".to_string());
    }
    if x[1] != conv.in_channels {
        return Err(format!(
            "input has {} channels, the conv takes {}",
            x[1], conv.in_channels
        ));
    }
    let [kh, kw] = conv.kernel;
    check_values(
        "weight [out, in, kh, kw]",
        &conv.weight,
        conv.out_channels * conv.in_channels * kh * kw,
    )?;
    if let Some(b) = &conv.bias {
        check_values("bias", b, conv.out_channels)?;
    }
    let mut out = [1, conv.out_channels, 0, 0];
    for d in 0..2 {
        let padded = x[2 + d] + 2 * conv.padding[d];
        if padded < conv.kernel[d] {
            return Err(format!(
                "input {}x{} padded by {:?} is smaller than the kernel {:?}",
                x[2], x[3], conv.padding, conv.kernel
            ));
        }
        out[2 + d] = (padded - conv.kernel[d]) / conv.stride[d] + 1;
    }
    Ok(out)
}

fn conv_transpose_shape(conv: &ConvTranspose2d, x: [usize; 4]) -> Result<[usize; 4], String> {
    check_geometry(conv.kernel, conv.stride)?;
    if conv.in_channels == 0 || conv.out_channels == 0 {
        return Err("zero in or out channels".to_string());
    }
    if x[1] != conv.in_channels {
        return Err(format!(
            "input has {} channels, the transposed conv takes {}",
            x[1], conv.in_channels
        ));
    }
    let [kh, kw] = conv.kernel;
    check_values(
        "weight [in, out, kh, kw]",
        &conv.weight,
        conv.in_channels * conv.out_channels * kh * kw,
    )?;
    if let Some(b) = &conv.bias {
        check_values("bias", b, conv.out_channels)?;
    }
    let mut out = [1, conv.out_channels, 0, 0];
    for d in 0..2 {
        let full = (x[2 + d] - 1) * conv.stride[d] + conv.kernel[d];
        if full <= 2 * conv.padding[d] {
            return Err(format!(
                "output of input {}x{} with stride {:?} and kernel {:?} is empty after removing padding {:?}",
                x[2], x[3], conv.stride, conv.kernel, conv.padding
            ));
        }
        out[2 + d] = full - 2 * conv.padding[d];
    }
    Ok(out)
}

fn node_shape(node: &Node, ins: &[TensorInfo]) -> Result<TensorInfo, String> {
    let arity_one = || match ins {
        [x] => Ok(*x),
        _ => Err(format!("takes one input, has {}", ins.len())),
    };
    let want_f32 = |x: TensorInfo| {
        if x.elem == ElemType::F32 {
            Ok(x.shape)
        } else {
            Err("its input is u8: cast it to f32 first (Op::CastF32)".to_string())
        }
    };
    let f32_out = |shape| TensorInfo {
        elem: ElemType::F32,
        shape,
    };
    match &node.op {
        Op::Conv { conv, bn, .. } => {
            let s = conv_shape(conv, want_f32(arity_one()?)?)?;
            if let Some(bn) = bn {
                check_bn(bn, conv.out_channels)?;
            }
            Ok(f32_out(s))
        }
        Op::ConvTranspose { conv, bn, .. } => {
            let s = conv_transpose_shape(conv, want_f32(arity_one()?)?)?;
            if let Some(bn) = bn {
                check_bn(bn, conv.out_channels)?;
            }
            Ok(f32_out(s))
        }
        Op::MaxPool { size } => {
            let x = want_f32(arity_one()?)?;
            if *size == 0 {
                return Err("max-pool size 0".to_string());
            }
            if x[2] < *size || x[3] < *size {
                return Err(format!(
                    "input {}x{} is smaller than the max-pool window {size}",
                    x[2], x[3]
                ));
            }
            Ok(f32_out([1, x[1], x[2] / size, x[3] / size]))
        }
        Op::UpsampleNearest { factor } => {
            let x = want_f32(arity_one()?)?;
            if *factor == 0 {
                return Err("upsampling factor 0".to_string());
            }
            Ok(f32_out([1, x[1], x[2] * factor, x[3] * factor]))
        }
        Op::Concat => {
            if ins.len() < 2 {
                return Err(format!(
                    "concat takes two or more inputs, has {}",
                    ins.len()
                ));
            }
            let first = want_f32(ins[0])?;
            let mut channels = 0;
            for (k, x) in ins.iter().enumerate() {
                let s = want_f32(*x)?;
                if s[2..] != first[2..] {
                    return Err(format!(
                        "concat input {k} ({:?}) is {}x{}, input 0 ({:?}) is {}x{}",
                        node.inputs[k], s[2], s[3], node.inputs[0], first[2], first[3]
                    ));
                }
                channels += s[1];
            }
            Ok(f32_out([1, channels, first[2], first[3]]))
        }
        Op::CastF32 => Ok(f32_out(arity_one()?.shape)),
    }
}

impl NetSpec {
    /// Checks the spec and infers every tensor's shape.
    pub(crate) fn check(&self) -> Result<Checked, OnnxError> {
        if self.input.is_empty() {
            return Err(spec_err("the input has no name"));
        }
        let [n, c, h, w] = self.input_shape;
        if n != 1 || c == 0 || h == 0 || w == 0 {
            return Err(spec_err(format!(
                "input shape {:?} must be [1, C, H, W] with C, H, W > 0",
                self.input_shape
            )));
        }
        let input = TensorInfo {
            elem: if self.input_u8 {
                ElemType::U8
            } else {
                ElemType::F32
            },
            shape: self.input_shape,
        };
        let mut names: HashMap<String, Option<usize>> = HashMap::new();
        names.insert(self.input.clone(), None);
        let mut infos: Vec<TensorInfo> = Vec::with_capacity(self.nodes.len());
        for (index, node) in self.nodes.iter().enumerate() {
            let node_err = |reason: String| OnnxError::Node {
                index,
                node: node.name.clone(),
                reason,
            };
            if node.name.is_empty() {
                return Err(node_err("the node has no name".to_string()));
            }
            if names.contains_key(&node.name) {
                return Err(node_err(format!(
                    "name {:?} is already taken by the input or an earlier node",
                    node.name
                )));
            }
            let mut ins = Vec::with_capacity(node.inputs.len());
            for name in &node.inputs {
                let info = match names.get(name) {
                    None => {
                        return Err(node_err(format!(
                            "input {name:?} is neither the graph input {:?} nor an earlier node",
                            self.input
                        )));
                    }
                    Some(None) => input,
                    Some(Some(i)) => infos[*i],
                };
                ins.push(info);
            }
            let info = node_shape(node, &ins).map_err(node_err)?;
            infos.push(info);
            names.insert(node.name.clone(), Some(index));
        }
        if self.outputs.is_empty() {
            return Err(spec_err("no outputs"));
        }
        for (k, out) in self.outputs.iter().enumerate() {
            match names.get(out) {
                Some(Some(_)) => {}
                Some(None) => {
                    return Err(spec_err(format!(
                        "output {k} {out:?} is the graph input, not a node"
                    )));
                }
                None => return Err(spec_err(format!("output {k} {out:?} names no node"))),
            }
            if self.outputs[..k].contains(out) {
                return Err(spec_err(format!("output {k} {out:?} is listed twice")));
            }
        }
        Ok(Checked {
            input,
            nodes: infos,
            names,
        })
    }

    /// Checks the spec: every node's inputs are the graph input or earlier nodes, names are
    /// unique, arities, weight lengths and channel counts agree, weights are finite, spatial
    /// sizes stay positive and agree at each concat, and the outputs name distinct nodes.
    /// Errors name the node (its index and name) and what is wrong.
    pub fn validate(&self) -> Result<(), OnnxError> {
        self.check().map(|_| ())
    }

    /// The shape `[1, C, H, W]` of every node's output, in node order (validates the spec).
    pub fn node_shapes(&self) -> Result<Vec<[usize; 4]>, OnnxError> {
        Ok(self.check()?.nodes.iter().map(|t| t.shape).collect())
    }

    /// The shape `[1, C, H, W]` of each output, in `outputs` order (validates the spec).
    pub fn output_shapes(&self) -> Result<Vec<[usize; 4]>, OnnxError> {
        let checked = self.check()?;
        self.outputs
            .iter()
            .map(|o| {
                checked
                    .info(o)
                    .map(|t| t.shape)
                    .ok_or_else(|| spec_err(format!("output {o:?} names no node")))
            })
            .collect()
    }

    /// Trainable parameters: conv and transposed conv weights and biases, batch norm gamma
    /// and beta (not the running statistics), as PyTorch and burn count them.
    pub fn parameter_count(&self) -> usize {
        let bn_count =
            |bn: &Option<BatchNorm>| bn.as_ref().map_or(0, |bn| bn.gamma.len() + bn.beta.len());
        self.nodes
            .iter()
            .map(|n| match &n.op {
                Op::Conv { conv, bn, .. } => {
                    conv.weight.len() + conv.bias.as_ref().map_or(0, Vec::len) + bn_count(bn)
                }
                Op::ConvTranspose { conv, bn, .. } => {
                    conv.weight.len() + conv.bias.as_ref().map_or(0, Vec::len) + bn_count(bn)
                }
                _ => 0,
            })
            .sum()
    }
}
