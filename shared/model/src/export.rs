//! The network as occ's export IR ([`occ_onnx::NetSpec`]), weights read out as plain f32.
//!
//! Node names: encoder layers `enc{b}_{l}` (block `b` in 1..=5), pools `pool{b}` (after
//! blocks 1-3), the resizes to 1/4 `enc1_q` (max-pool 4), `enc2_q` (max-pool 2), `enc4_q`
//! (nearest x2), `concat`; decoders `occ_up1 occ_conv1 occ_up2 occ_conv2` and
//! `cost_up1 cost_conv1 cost_up2 cost_conv2`; with the present-occupancy prior, `occ_skip`
//! and `cost_skip` (the decoder's output concatenated with the input); heads
//! `occupancy_logits` and `residual_cost` (the graph outputs).

use burn::module::Param;
use burn::nn::BatchNorm;
use burn::nn::conv::{Conv2d, ConvTranspose2d};
use burn::tensor::Tensor;
use occ_onnx::{NetSpec, Node, Op};

use crate::net::{ConvBnRelu, Decoder, UpBnRelu, tensor_to_vec};
use crate::{ForecastNet, ModelError};

/// Name of the graph input.
pub const INPUT_NAME: &str = "bev_input";
/// Name of the occupancy (or freespace, FF) logits output.
pub const OCCUPANCY_OUTPUT: &str = "occupancy_logits";
/// Name of the residual cost output.
pub const COST_OUTPUT: &str = "residual_cost";

/// The model's `metadata_props` key holding its variant (`ours`, `ff`, `il`).
pub const METADATA_VARIANT: &str = "occ.variant";
/// The model's `metadata_props` key holding its [`crate::ModelConfig`] as JSON.
pub const METADATA_CONFIG: &str = "occ.model_config";

impl ForecastNet {
    /// Describes the network in eval mode (batch norm with its running statistics) as a
    /// [`NetSpec`] with input `bev_input` of `input_shape` = `[1, C, H, W]` (f32) and outputs
    /// `occupancy_logits`, `residual_cost`.
    ///
    /// Weight layouts: convolutions `[out, in, kh, kw]` and transposed convolutions
    /// `[in, out, kh, kw]` are burn's own layouts, which are the IR's (no transpose).
    ///
    /// # Errors
    /// [`ModelError::InputShape`] if the shape does not fit the network (batch must be 1),
    /// [`ModelError::Burn`] if reading a weight back fails.
    pub fn to_spec(&self, input_shape: [usize; 4]) -> Result<NetSpec, ModelError> {
        self.check_input_shape(input_shape)?;
        if input_shape[0] != 1 {
            return Err(ModelError::InputShape {
                shape: input_shape,
                why: "the IR is batch 1".into(),
            });
        }
        let mut nodes = Vec::new();
        let mut prev = INPUT_NAME.to_string();
        let mut block_out = Vec::new();
        for (b, block) in self.blocks.iter().enumerate().take(4) {
            if b > 0 {
                let name = format!("pool{b}");
                nodes.push(node(&name, Op::MaxPool { size: 2 }, &[&prev]));
                prev = name;
            }
            for (l, layer) in block.layers.iter().enumerate() {
                let name = format!("enc{}_{l}", b + 1);
                nodes.push(node(&name, conv_bn_relu(layer)?, &[&prev]));
                prev = name;
            }
            block_out.push(prev.clone());
        }
        nodes.push(node("enc1_q", Op::MaxPool { size: 4 }, &[&block_out[0]]));
        nodes.push(node("enc2_q", Op::MaxPool { size: 2 }, &[&block_out[1]]));
        nodes.push(node(
            "enc4_q",
            Op::UpsampleNearest { factor: 2 },
            &[&block_out[3]],
        ));
        nodes.push(node(
            "concat",
            Op::Concat,
            &["enc1_q", "enc2_q", &block_out[2], "enc4_q"],
        ));
        prev = "concat".to_string();
        for (l, layer) in self.blocks[4].layers.iter().enumerate() {
            let name = format!("enc5_{l}");
            nodes.push(node(&name, conv_bn_relu(layer)?, &[&prev]));
            prev = name;
        }
        let skip = !self.config().present_prior.is_empty();
        decoder(
            &mut nodes,
            &self.occupancy,
            "occ",
            &prev,
            OCCUPANCY_OUTPUT,
            skip,
        )?;
        decoder(&mut nodes, &self.cost, "cost", &prev, COST_OUTPUT, skip)?;
        Ok(NetSpec {
            input: INPUT_NAME.to_string(),
            input_shape,
            input_u8: false,
            nodes,
            outputs: vec![OCCUPANCY_OUTPUT.to_string(), COST_OUTPUT.to_string()],
            metadata: vec![
                (
                    METADATA_VARIANT.to_string(),
                    self.config().variant.name().to_string(),
                ),
                (METADATA_CONFIG.to_string(), self.config().to_json()?),
            ],
        })
    }
}

fn node(name: &str, op: Op, inputs: &[&str]) -> Node {
    Node {
        name: name.to_string(),
        op,
        inputs: inputs.iter().map(|s| (*s).to_string()).collect(),
    }
}

fn decoder(
    nodes: &mut Vec<Node>,
    d: &Decoder,
    prefix: &str,
    input: &str,
    output: &str,
    skip: bool,
) -> Result<(), ModelError> {
    let names = ["up1", "conv1", "up2", "conv2", "skip"].map(|s| format!("{prefix}_{s}"));
    nodes.push(node(&names[0], up_bn_relu(&d.up1)?, &[input]));
    nodes.push(node(&names[1], conv_bn_relu(&d.conv1)?, &[&names[0]]));
    nodes.push(node(&names[2], up_bn_relu(&d.up2)?, &[&names[1]]));
    nodes.push(node(&names[3], conv_bn_relu(&d.conv2)?, &[&names[2]]));
    let head_input = if skip {
        // the present-occupancy prior: the read-out also sees the input voxels
        nodes.push(node(&names[4], Op::Concat, &[&names[3], INPUT_NAME]));
        &names[4]
    } else {
        &names[3]
    };
    nodes.push(node(
        output,
        Op::Conv {
            conv: conv(&d.head)?,
            bn: None,
            relu: false,
        },
        &[head_input],
    ));
    Ok(())
}

fn conv_bn_relu(layer: &ConvBnRelu) -> Result<Op, ModelError> {
    Ok(Op::Conv {
        conv: conv(&layer.conv)?,
        bn: Some(bn(&layer.bn)?),
        relu: true,
    })
}

fn up_bn_relu(layer: &UpBnRelu) -> Result<Op, ModelError> {
    Ok(Op::ConvTranspose {
        conv: conv_t(&layer.conv)?,
        bn: Some(bn(&layer.bn)?),
        relu: true,
    })
}

fn param_vec<const D: usize>(p: &Param<Tensor<D>>) -> Result<Vec<f32>, ModelError> {
    tensor_to_vec(p.val())
}

fn conv(c: &Conv2d) -> Result<occ_onnx::Conv2d, ModelError> {
    let [out_channels, in_channels, kh, kw] = c.weight.val().dims();
    let [(pt, pb), (pl, pr)] = padding_pairs(c)?;
    if pt != pb || pl != pr || c.groups != 1 || c.dilation != [1, 1] {
        return Err(ModelError::Burn(
            "conv with asymmetric padding, groups or dilation".into(),
        ));
    }
    Ok(occ_onnx::Conv2d {
        in_channels,
        out_channels,
        kernel: [kh, kw],
        stride: c.stride,
        padding: [pt, pl],
        weight: param_vec(&c.weight)?,
        bias: c.bias.as_ref().map(param_vec).transpose()?,
    })
}

fn padding_pairs(c: &Conv2d) -> Result<[(usize, usize); 2], ModelError> {
    match c.padding {
        burn::nn::PaddingConfig2d::Valid => Ok([(0, 0), (0, 0)]),
        burn::nn::PaddingConfig2d::Explicit(top, left, bottom, right) => {
            Ok([(top, bottom), (left, right)])
        }
        burn::nn::PaddingConfig2d::Same => Err(ModelError::Burn("conv with `Same` padding".into())),
    }
}

fn conv_t(c: &ConvTranspose2d) -> Result<occ_onnx::ConvTranspose2d, ModelError> {
    // burn: `[channels_in, channels_out / groups, kh, kw]`, the IR's `[in, out, kh, kw]`.
    let [in_channels, out_channels, kh, kw] = c.weight.val().dims();
    if c.groups != 1 || c.dilation != [1, 1] || c.padding_out != [0, 0] {
        return Err(ModelError::Burn(
            "transposed conv with groups, dilation or output padding".into(),
        ));
    }
    Ok(occ_onnx::ConvTranspose2d {
        in_channels,
        out_channels,
        kernel: [kh, kw],
        stride: c.stride,
        padding: c.padding,
        weight: param_vec(&c.weight)?,
        bias: c.bias.as_ref().map(param_vec).transpose()?,
    })
}

fn bn(b: &BatchNorm) -> Result<occ_onnx::BatchNorm, ModelError> {
    Ok(occ_onnx::BatchNorm {
        gamma: param_vec(&b.gamma)?,
        beta: param_vec(&b.beta)?,
        mean: tensor_to_vec(b.running_mean.value_sync())?,
        var: tensor_to_vec(b.running_var.value_sync())?,
        eps: b.epsilon as f32,
    })
}
