//! A decision threshold per horizon, written into an exported model: an offset added to the
//! bias of the convolution that produces the first output (the occupancy logits).
//!
//! Since the raymax is a running maximum, adding `b` to every occupancy logit of a horizon
//! shifts every cell's freespace logit by `-b`; thresholding the shifted forecast at 0.5 is
//! thresholding the original at `sigmoid(b)`. Ranking (AP) is unchanged; F1 at 0.5, BCE
//! and the planner's occupancy cost change. For a model whose head holds freespace logits
//! (`occ.variant = ff`) the offset is subtracted instead. The offsets applied so far are
//! kept, summed, in the metadata key [`OFFSETS_METADATA`].

use prost::Message;
use tract_onnx::pb;
use tract_onnx::pb::tensor_proto::DataType;

use crate::error::OnnxError;

/// Metadata key of the per-horizon occupancy-logit offsets a model carries (comma-separated).
pub const OFFSETS_METADATA: &str = "occ.logit_offsets";

/// The offsets recorded in `metadata` under [`OFFSETS_METADATA`] (none: all 0).
pub fn recorded_offsets(metadata: &[(String, String)]) -> Option<Vec<f32>> {
    let (_, value) = metadata.iter().find(|(k, _)| k == OFFSETS_METADATA)?;
    value.split(',').map(|v| v.trim().parse().ok()).collect()
}

fn spec_error(reason: impl Into<String>) -> OnnxError {
    OnnxError::Spec {
        reason: reason.into(),
    }
}

/// The little-endian `f32` values of an initializer, from `raw_data` or `float_data`.
fn f32_values(t: &pb::TensorProto) -> Result<Vec<f32>, OnnxError> {
    if t.data_type != DataType::Float as i32 {
        return Err(spec_error(format!("initializer {:?} is not f32", t.name)));
    }
    if !t.raw_data.is_empty() {
        if !t.raw_data.len().is_multiple_of(4) {
            return Err(spec_error(format!(
                "initializer {:?} has {} raw bytes, not a multiple of 4",
                t.name,
                t.raw_data.len()
            )));
        }
        return Ok(t
            .raw_data
            .chunks_exact(4)
            .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
            .collect());
    }
    Ok(t.float_data.clone())
}

/// `model` (the bytes of an `.onnx` file) with `offsets_logit[h]` added to horizon `h`'s
/// occupancy logit, one offset per channel of the first output. `freespace_head`: the head
/// holds freespace logits (FF), so the bias moves by `-offset`.
///
/// # Errors
/// [`OnnxError::Spec`] when the bytes are not an ONNX model, the first output is not made
/// by a `Conv` with a bias initializer, or the offsets do not match its channels or are not
/// finite.
pub fn apply_logit_offsets(
    model: &[u8],
    offsets_logit: &[f32],
    freespace_head: bool,
) -> Result<Vec<u8>, OnnxError> {
    if let Some(bad) = offsets_logit.iter().find(|v| !v.is_finite()) {
        return Err(spec_error(format!("offset {bad} is not finite")));
    }
    let mut proto =
        pb::ModelProto::decode(model).map_err(|e| spec_error(format!("not an ONNX model: {e}")))?;
    let graph = proto
        .graph
        .as_mut()
        .ok_or_else(|| spec_error("the model has no graph"))?;
    let output = graph
        .output
        .first()
        .map(|o| o.name.clone())
        .ok_or_else(|| spec_error("the model has no output"))?;
    let node = graph
        .node
        .iter()
        .find(|n| n.output.contains(&output))
        .ok_or_else(|| spec_error(format!("no node produces the output {output:?}")))?;
    if node.op_type != "Conv" {
        return Err(spec_error(format!(
            "the output {output:?} is made by a {} node, not by the head's Conv",
            node.op_type
        )));
    }
    let bias_name = node
        .input
        .get(2)
        .cloned()
        .ok_or_else(|| spec_error(format!("the Conv making {output:?} has no bias")))?;
    let bias = graph
        .initializer
        .iter_mut()
        .find(|t| t.name == bias_name)
        .ok_or_else(|| spec_error(format!("the bias {bias_name:?} is not an initializer")))?;
    let mut values = f32_values(bias)?;
    if values.len() != offsets_logit.len() {
        return Err(spec_error(format!(
            "{} offsets for a head of {} horizons",
            offsets_logit.len(),
            values.len()
        )));
    }
    let sign = if freespace_head { -1.0 } else { 1.0 };
    for (v, &o) in values.iter_mut().zip(offsets_logit) {
        *v += sign * o;
    }
    bias.float_data.clear();
    bias.raw_data = values.iter().flat_map(|v| v.to_le_bytes()).collect();

    let metadata: Vec<(String, String)> = proto
        .metadata_props
        .iter()
        .map(|p| (p.key.clone(), p.value.clone()))
        .collect();
    let before = recorded_offsets(&metadata).unwrap_or_else(|| vec![0.0; offsets_logit.len()]);
    let total: Vec<String> = offsets_logit
        .iter()
        .zip(before.iter().chain(std::iter::repeat(&0.0)))
        .map(|(o, b)| format!("{}", o + b))
        .collect();
    proto.metadata_props.retain(|p| p.key != OFFSETS_METADATA);
    proto.metadata_props.push(pb::StringStringEntryProto {
        key: OFFSETS_METADATA.to_string(),
        value: total.join(","),
    });
    Ok(proto.encode_to_vec())
}
