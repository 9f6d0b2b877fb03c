//! The ONNX writer: a [`NetSpec`] as an ONNX `ModelProto` (opset 13), built with the
//! protobuf types tract-onnx exposes and encoded with prost.
//!
//! Each node becomes:
//! - `Conv` / `ConvTranspose`: batch norm folded in ([`crate::fold`]); weight and bias as
//!   initializers `{name}/weight`, `{name}/bias` (little-endian `f32` `raw_data`); the
//!   output is `{name}`, or `{name}/conv` followed by a `Relu` writing `{name}`.
//! - `MaxPool`: `kernel_shape = strides = [size, size]`, no padding, `ceil_mode = 0`.
//! - `UpsampleNearest`: `Resize` with `mode = nearest`, `coordinate_transformation_mode =
//!   asymmetric`, `nearest_mode = floor`, an empty `roi` and a `scales` initializer
//!   `{name}/scales = [1, 1, f, f]`.
//! - `Concat`: `axis = 1`. `CastF32`: `Cast` with `to = FLOAT`.
//!
//! The graph input is `spec.input`, `f32` or `u8`, `[1, C, H, W]`; the outputs are
//! `spec.outputs`, `f32`, with the shapes [`NetSpec::output_shapes`] infers.

use std::collections::HashSet;
use std::path::Path;

use prost::Message;
use tract_onnx::pb;
use tract_onnx::pb::attribute_proto::AttributeType;
use tract_onnx::pb::tensor_proto::DataType;

use crate::check::ElemType;
use crate::error::OnnxError;
use crate::spec::{NetSpec, Op};

/// The ONNX operator set written.
pub const OPSET: i64 = 13;
/// The ONNX IR version written (opset 13 needs at least 7).
pub const IR_VERSION: i64 = 7;
/// `producer_name` of the written models.
pub const PRODUCER: &str = "occ-onnx";

fn dims_i64(dims: &[usize]) -> Vec<i64> {
    dims.iter().map(|&d| d as i64).collect()
}

fn value_info(name: &str, elem: DataType, shape: &[usize]) -> pb::ValueInfoProto {
    use pb::tensor_shape_proto::{Dimension, dimension::Value};
    let dim = shape
        .iter()
        .map(|&d| Dimension {
            denotation: String::new(),
            value: Some(Value::DimValue(d as i64)),
        })
        .collect();
    pb::ValueInfoProto {
        name: name.to_string(),
        r#type: Some(pb::TypeProto {
            denotation: String::new(),
            value: Some(pb::type_proto::Value::TensorType(pb::type_proto::Tensor {
                elem_type: elem as i32,
                shape: Some(pb::TensorShapeProto { dim }),
            })),
        }),
        doc_string: String::new(),
    }
}

fn f32_initializer(name: &str, dims: &[usize], data: &[f32]) -> pb::TensorProto {
    pb::TensorProto {
        name: name.to_string(),
        dims: dims_i64(dims),
        data_type: DataType::Float as i32,
        raw_data: data.iter().flat_map(|v| v.to_le_bytes()).collect(),
        ..Default::default()
    }
}

fn ints(name: &str, values: &[usize]) -> pb::AttributeProto {
    pb::AttributeProto {
        name: name.to_string(),
        r#type: AttributeType::Ints as i32,
        ints: dims_i64(values),
        ..Default::default()
    }
}

fn int(name: &str, value: i64) -> pb::AttributeProto {
    pb::AttributeProto {
        name: name.to_string(),
        r#type: AttributeType::Int as i32,
        i: value,
        ..Default::default()
    }
}

fn string(name: &str, value: &str) -> pb::AttributeProto {
    pb::AttributeProto {
        name: name.to_string(),
        r#type: AttributeType::String as i32,
        s: value.as_bytes().to_vec(),
        ..Default::default()
    }
}

fn node(
    op_type: &str,
    inputs: Vec<String>,
    output: &str,
    attribute: Vec<pb::AttributeProto>,
) -> pb::NodeProto {
    pb::NodeProto {
        op_type: op_type.to_string(),
        name: output.to_string(),
        input: inputs,
        output: vec![output.to_string()],
        attribute,
        ..Default::default()
    }
}

/// Conv attributes: kernel, strides, symmetric pads `[ph, pw, ph, pw]`, no dilation, one
/// group.
/// What [`Builder::conv_node`] writes for a convolution or a transposed convolution.
struct ConvParts<'a> {
    op_type: &'static str,
    /// The weight's shape in ONNX's layout for `op_type`.
    weight_dims: [usize; 4],
    weight: &'a [f32],
    bias: Option<&'a [f32]>,
    out_channels: usize,
    attrs: Vec<pb::AttributeProto>,
    relu: bool,
}

fn conv_attrs(
    kernel: [usize; 2],
    stride: [usize; 2],
    padding: [usize; 2],
) -> Vec<pb::AttributeProto> {
    vec![
        ints("kernel_shape", &kernel),
        ints("strides", &stride),
        ints("pads", &[padding[0], padding[1], padding[0], padding[1]]),
        ints("dilations", &[1, 1]),
        int("group", 1),
    ]
}

/// Collects nodes and initializers, refusing a tensor name used twice (a node named like
/// another's generated `/weight`, say).
struct Builder {
    nodes: Vec<pb::NodeProto>,
    initializers: Vec<pb::TensorProto>,
    taken: HashSet<String>,
}

impl Builder {
    fn claim(&mut self, index: usize, node: &str, tensor: &str) -> Result<(), OnnxError> {
        if self.taken.insert(tensor.to_string()) {
            Ok(())
        } else {
            Err(OnnxError::Node {
                index,
                node: node.to_string(),
                reason: format!(
                    "the ONNX tensor name {tensor:?} it needs is already taken (rename the node)"
                ),
            })
        }
    }

    fn initializer(
        &mut self,
        index: usize,
        node: &str,
        tensor: String,
        dims: &[usize],
        data: &[f32],
    ) -> Result<String, OnnxError> {
        self.claim(index, node, &tensor)?;
        self.initializers.push(f32_initializer(&tensor, dims, data));
        Ok(tensor)
    }

    /// A `Conv` or `ConvTranspose` node with its weight and bias initializers and, when
    /// asked, the ReLU after it.
    fn conv_node(
        &mut self,
        index: usize,
        name: &str,
        mut inputs: Vec<String>,
        parts: ConvParts<'_>,
    ) -> Result<(), OnnxError> {
        inputs.push(self.initializer(
            index,
            name,
            format!("{name}/weight"),
            &parts.weight_dims,
            parts.weight,
        )?);
        if let Some(bias) = parts.bias {
            inputs.push(self.initializer(
                index,
                name,
                format!("{name}/bias"),
                &[parts.out_channels],
                bias,
            )?);
        }
        let ConvParts {
            op_type,
            attrs,
            relu,
            ..
        } = parts;
        self.with_relu(index, name, relu, |out| node(op_type, inputs, out, attrs))
    }

    /// Pushes `main` (writing `name`, or `name/conv` when a ReLU follows) and the ReLU.
    fn with_relu(
        &mut self,
        index: usize,
        name: &str,
        relu: bool,
        build: impl FnOnce(&str) -> pb::NodeProto,
    ) -> Result<(), OnnxError> {
        if relu {
            let pre = format!("{name}/conv");
            self.claim(index, name, &pre)?;
            self.nodes.push(build(&pre));
            self.nodes.push(node("Relu", vec![pre], name, vec![]));
        } else {
            self.nodes.push(build(name));
        }
        Ok(())
    }
}

/// The spec as an ONNX model (opset [`OPSET`]), batch norm folded. Validates the spec first.
pub fn to_model_proto(spec: &NetSpec) -> Result<pb::ModelProto, OnnxError> {
    let checked = spec.check()?;
    let folded = spec.folded();
    let mut b = Builder {
        nodes: Vec::new(),
        initializers: Vec::new(),
        taken: HashSet::new(),
    };
    b.taken.insert(spec.input.clone());
    for n in &folded.nodes {
        b.taken.insert(n.name.clone());
    }
    for (index, n) in folded.nodes.iter().enumerate() {
        let name = n.name.as_str();
        let inputs = n.inputs.clone();
        match &n.op {
            Op::Conv { conv, relu, .. } => {
                let [kh, kw] = conv.kernel;
                let parts = ConvParts {
                    op_type: "Conv",
                    weight_dims: [conv.out_channels, conv.in_channels, kh, kw],
                    weight: &conv.weight,
                    bias: conv.bias.as_deref(),
                    out_channels: conv.out_channels,
                    attrs: conv_attrs(conv.kernel, conv.stride, conv.padding),
                    relu: *relu,
                };
                b.conv_node(index, name, inputs, parts)?;
            }
            Op::ConvTranspose { conv, relu, .. } => {
                let [kh, kw] = conv.kernel;
                let parts = ConvParts {
                    op_type: "ConvTranspose",
                    weight_dims: [conv.in_channels, conv.out_channels, kh, kw],
                    weight: &conv.weight,
                    bias: conv.bias.as_deref(),
                    out_channels: conv.out_channels,
                    attrs: conv_attrs(conv.kernel, conv.stride, conv.padding),
                    relu: *relu,
                };
                b.conv_node(index, name, inputs, parts)?;
            }
            Op::MaxPool { size } => b.nodes.push(node(
                "MaxPool",
                inputs,
                name,
                vec![
                    ints("kernel_shape", &[*size, *size]),
                    ints("strides", &[*size, *size]),
                    ints("pads", &[0, 0, 0, 0]),
                    int("ceil_mode", 0),
                ],
            )),
            Op::UpsampleNearest { factor } => {
                let f = *factor as f32;
                let scales = b.initializer(
                    index,
                    name,
                    format!("{name}/scales"),
                    &[4],
                    &[1.0, 1.0, f, f],
                )?;
                let mut ins = inputs;
                ins.push(String::new()); // no roi
                ins.push(scales);
                b.nodes.push(node(
                    "Resize",
                    ins,
                    name,
                    vec![
                        string("mode", "nearest"),
                        string("coordinate_transformation_mode", "asymmetric"),
                        string("nearest_mode", "floor"),
                    ],
                ));
            }
            Op::Concat => b
                .nodes
                .push(node("Concat", inputs, name, vec![int("axis", 1)])),
            Op::CastF32 => b.nodes.push(node(
                "Cast",
                inputs,
                name,
                vec![int("to", DataType::Float as i64)],
            )),
        }
    }
    let input_elem = match checked.input.elem {
        ElemType::F32 => DataType::Float,
        ElemType::U8 => DataType::Uint8,
    };
    let mut output = Vec::with_capacity(spec.outputs.len());
    for o in &spec.outputs {
        let info = checked.info(o).ok_or_else(|| OnnxError::Spec {
            reason: format!("output {o:?} names no node"),
        })?;
        output.push(value_info(o, DataType::Float, &info.shape));
    }
    let graph = pb::GraphProto {
        name: "occ".to_string(),
        node: b.nodes,
        initializer: b.initializers,
        input: vec![value_info(&spec.input, input_elem, &spec.input_shape)],
        output,
        ..Default::default()
    };
    Ok(pb::ModelProto {
        ir_version: IR_VERSION,
        producer_name: PRODUCER.to_string(),
        producer_version: env!("CARGO_PKG_VERSION").to_string(),
        opset_import: vec![pb::OperatorSetIdProto {
            domain: String::new(),
            version: OPSET,
        }],
        graph: Some(graph),
        metadata_props: spec
            .metadata
            .iter()
            .map(|(key, value)| pb::StringStringEntryProto {
                key: key.clone(),
                value: value.clone(),
            })
            .collect(),
        ..Default::default()
    })
}

/// The `metadata_props` of an ONNX file (what [`NetSpec::metadata`] wrote).
///
/// # Errors
/// [`OnnxError::Read`] naming the file if it cannot be read or is not an ONNX model.
pub fn read_metadata(path: &Path) -> Result<Vec<(String, String)>, OnnxError> {
    let read = |reason: String| OnnxError::Read {
        path: path.to_path_buf(),
        reason,
    };
    let bytes = std::fs::read(path).map_err(|e| read(e.to_string()))?;
    let model = pb::ModelProto::decode(bytes.as_slice())
        .map_err(|e| read(format!("not an ONNX model: {e}")))?;
    Ok(model
        .metadata_props
        .into_iter()
        .map(|p| (p.key, p.value))
        .collect())
}

/// The spec's ONNX model, encoded (the bytes of an `.onnx` file).
pub fn to_onnx_bytes(spec: &NetSpec) -> Result<Vec<u8>, OnnxError> {
    Ok(to_model_proto(spec)?.encode_to_vec())
}

/// Writes the spec as an ONNX file at `path` (validated, batch norm folded, opset
/// [`OPSET`]).
pub fn write_onnx(spec: &NetSpec, path: &Path) -> Result<(), OnnxError> {
    let bytes = to_onnx_bytes(spec)?;
    std::fs::write(path, bytes).map_err(|e| OnnxError::Write {
        path: path.to_path_buf(),
        reason: e.to_string(),
    })
}
