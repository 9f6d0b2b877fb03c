//! The ONNX backend: a model with the forecast contract, run by tract.
//!
//! Contract: one input `[1, T_in*H, L, W]` (`f32`, or `u8` if the model declares it), two
//! `f32` outputs, in this order, occupancy logits `[1, T_out, L, W]` and residual cost
//! `[1, T_out, L, W]`. A model that declares anything else, or whose computed output
//! shapes differ, is refused at load with both shapes in the message.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use occ_geom::Grid;
use prost::Message;
use tract_linalg::multithread::Executor;
use tract_onnx::pb;
use tract_onnx::prelude::*;
use tract_onnx::tract_hir::infer::{Factoid, ShapeFactoid};

/// Whether a declared input shape admits `expected`: same rank (or an open shape no longer
/// than it), and every dimension either unknown, symbolic (a named batch, say) or equal.
fn shape_admits(declared: &ShapeFactoid, expected: &[usize]) -> bool {
    let n = declared.dims().count();
    let rank_ok = if declared.is_open() {
        n <= expected.len()
    } else {
        n == expected.len()
    };
    rank_ok
        && declared.dims().zip(expected).all(|(d, &e)| {
            match d.concretize().and_then(|td| td.as_i64()) {
                Some(v) => usize::try_from(v) == Ok(e),
                None => true,
            }
        })
}

use crate::{Backend, ForecastError, check_lengths};

/// Element type of the model's input, as it declares it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum InputType {
    /// `f32`: the backend casts the voxelizer's `u8` counts to `f32` (0.0 / 1.0 ...).
    F32,
    /// `u8`: the voxelizer's tensor is fed as is (the model casts it itself).
    U8,
}

/// An ONNX forecaster: the optimised tract plan and its running state.
#[derive(Debug)]
pub struct OnnxForecaster {
    grid: Grid,
    input_type: InputType,
    input_shape: [usize; 4],
    state: TypedSimpleState,
    scratch: Vec<f32>,
    threads: usize,
}

fn shape_string<D: std::fmt::Display>(dims: impl IntoIterator<Item = D>) -> String {
    let dims: Vec<String> = dims.into_iter().map(|d| d.to_string()).collect();
    format!("[{}]", dims.join(", "))
}

fn factoid_string(shape: &ShapeFactoid) -> String {
    let mut dims: Vec<String> = shape.dims().map(|d| d.to_string()).collect();
    if shape.is_open() {
        dims.push("..".to_string());
    }
    format!("[{}]", dims.join(", "))
}

impl OnnxForecaster {
    /// Loads an ONNX model for `grid` and prepares it to run on `threads` threads (0 and 1
    /// mean single-threaded, on the caller's thread).
    ///
    /// The model must have one input and two outputs. The input may leave dimensions
    /// open (a symbolic batch, say): they are fixed to `[1, T_in*H, L, W]`; a declared
    /// dimension that differs is refused. The outputs, as tract computes them for that
    /// input, must be `f32` `[1, T_out, L, W]`.
    pub fn load(path: &Path, grid: &Grid, threads: usize) -> Result<Self, ForecastError> {
        let path_buf = path.to_path_buf();
        let bytes = std::fs::read(path).map_err(|e| ForecastError::Read {
            path: path_buf.clone(),
            reason: e.to_string(),
        })?;
        let not_onnx = |reason: String| ForecastError::NotOnnx {
            path: path_buf.clone(),
            reason,
        };
        let proto = pb::ModelProto::decode(bytes.as_slice())
            .map_err(|e| not_onnx(format!("protobuf decoding failed: {e}")))?;
        if proto.graph.is_none() {
            return Err(not_onnx("the file holds no graph".to_string()));
        }
        if proto.ir_version == 0 && proto.opset_import.is_empty() {
            return Err(not_onnx(
                "no IR version and no operator set: not an ONNX ModelProto".to_string(),
            ));
        }
        let model_err = |stage: &'static str, e: TractError| ForecastError::Model {
            path: path_buf.clone(),
            stage,
            reason: format!("{e:#}"),
        };
        let dir = path.parent().and_then(Path::to_str);
        let parsed = tract_onnx::onnx()
            .parse(&proto, dir)
            .map_err(|e| model_err("parse the graph", e))?;
        if !parsed.unresolved_inputs.is_empty() {
            return Err(ForecastError::Model {
                path: path_buf,
                stage: "resolve the graph's inputs",
                reason: format!("unresolved: {:?}", parsed.unresolved_inputs),
            });
        }
        let model = parsed.model;
        Self::from_inference_model(model, &path_buf, grid, threads)
    }

    fn from_inference_model(
        mut model: InferenceModel,
        path: &Path,
        grid: &Grid,
        threads: usize,
    ) -> Result<Self, ForecastError> {
        let path_buf: PathBuf = path.to_path_buf();
        let model_err = |stage: &'static str, e: TractError| ForecastError::Model {
            path: path_buf.clone(),
            stage,
            reason: format!("{e:#}"),
        };
        for (what, got) in [
            ("inputs", model.inputs.len()),
            ("outputs", model.outputs.len()),
        ] {
            let expected = if what == "inputs" { 1 } else { 2 };
            if got != expected {
                return Err(ForecastError::Arity {
                    path: path_buf,
                    what,
                    got,
                    expected,
                });
            }
        }

        let [c, l, w] = grid.input_shape();
        let input_shape = [1, c, l, w];
        let declared = model
            .input_fact(0)
            .map_err(|e| model_err("read the input", e))?
            .clone();
        let input_name = model
            .input_outlets()
            .ok()
            .and_then(|o| o.first())
            .map(|o| model.node(o.node).name.clone())
            .unwrap_or_default();
        let input_type = match declared.datum_type.concretize() {
            None | Some(DatumType::F32) => InputType::F32,
            Some(DatumType::U8) => InputType::U8,
            Some(other) => {
                return Err(ForecastError::DatumType {
                    path: path_buf,
                    what: format!("input {input_name:?}"),
                    got: format!("{other:?}"),
                    supported: "f32, u8",
                });
            }
        };
        if !shape_admits(&declared.shape, &input_shape) {
            return Err(ForecastError::InputShape {
                path: path_buf,
                name: input_name,
                model: factoid_string(&declared.shape),
                expected: shape_string(input_shape),
            });
        }
        let dt = match input_type {
            InputType::F32 => DatumType::F32,
            InputType::U8 => DatumType::U8,
        };
        model
            .set_input_fact(0, InferenceFact::dt_shape(dt, input_shape.iter().copied()))
            .map_err(|e| model_err("set the input shape", e))?;

        let typed = model
            .into_typed()
            .map_err(|e| model_err("analyse the graph", e))?;
        let [t, l, w] = grid.forecast_shape();
        let expected_out = [1, t, l, w];
        for (index, which) in [(0, "occupancy logits"), (1, "residual cost")] {
            let fact = typed
                .output_fact(index)
                .map_err(|e| model_err("read the outputs", e))?;
            let name = typed
                .outputs
                .get(index)
                .map(|o| typed.node(o.node).name.clone())
                .unwrap_or_default();
            if fact.shape.as_concrete() != Some(&expected_out[..]) {
                return Err(ForecastError::OutputShape {
                    path: path_buf,
                    index,
                    which,
                    name,
                    model: shape_string(fact.shape.iter()),
                    expected: shape_string(expected_out),
                });
            }
            if fact.datum_type != DatumType::F32 {
                return Err(ForecastError::DatumType {
                    path: path_buf,
                    what: format!("output {index} ({which}, {name:?})"),
                    got: format!("{:?}", fact.datum_type),
                    supported: "f32",
                });
            }
        }

        let optimized = typed
            .into_optimized()
            .map_err(|e| model_err("optimise the graph", e))?;
        let executor = executor(threads)?;
        let options = RunOptions {
            executor: Some(executor),
            ..RunOptions::default()
        };
        let plan = optimized
            .into_runnable_with_options(&options)
            .map_err(|e| model_err("plan the graph", e))?;
        let state = plan.spawn().map_err(|e| model_err("start a session", e))?;
        Ok(Self {
            grid: grid.clone(),
            input_type,
            input_shape,
            state,
            scratch: Vec::new(),
            threads: threads.max(1),
        })
    }

    /// The input element type the model declared.
    pub fn input_type(&self) -> InputType {
        self.input_type
    }

    /// Threads tract runs the model on.
    pub fn threads(&self) -> usize {
        self.threads
    }

    /// Runs one forecast on `input_u8` timing every node of tract's optimised plan: per
    /// operator name (`Conv`, `Deconv`, `MaxPool`, ...), the milliseconds spent and the
    /// node count, most expensive first. For `occ bench forecast --ops`.
    ///
    /// # Errors
    /// As [`Backend::forecast`].
    pub fn profile_ops(&mut self, input_u8: &[u8]) -> Result<Vec<OpTime>, ForecastError> {
        let tensor = self.input_tensor(input_u8)?;
        let mut by_op: std::collections::BTreeMap<String, (f64, usize)> = Default::default();
        self.state
            .run_plan_with_eval(tvec!(tensor.into()), |ctx, state, node, inputs| {
                let watch = occ_clock::Stopwatch::start();
                let out = tract_onnx::tract_core::plan::eval(ctx, state, node, inputs);
                let entry = by_op.entry(node.op().name().to_string()).or_default();
                entry.0 += watch.elapsed_s() * 1e3;
                entry.1 += 1;
                out
            })
            .map_err(|e| ForecastError::Run {
                reason: format!("{e:#}"),
            })?;
        let mut ops: Vec<OpTime> = by_op
            .into_iter()
            .map(|(op, (ms, nodes))| OpTime { op, ms, nodes })
            .collect();
        ops.sort_by(|a, b| b.ms.total_cmp(&a.ms));
        Ok(ops)
    }

    fn input_tensor(&mut self, input_u8: &[u8]) -> Result<Tensor, ForecastError> {
        let run_err = |e: TractError| ForecastError::Run {
            reason: format!("{e:#}"),
        };
        match self.input_type {
            InputType::U8 => Tensor::from_shape(&self.input_shape, input_u8),
            InputType::F32 => {
                self.scratch.clear();
                self.scratch.extend(input_u8.iter().map(|&v| f32::from(v)));
                Tensor::from_shape(&self.input_shape, &self.scratch)
            }
        }
        .map_err(run_err)
    }
}

/// Time spent in one kind of operator of a plan ([`OnnxForecaster::profile_ops`]).
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct OpTime {
    /// tract's operator name.
    pub op: String,
    /// Milliseconds, summed over its nodes.
    pub ms: f64,
    /// Nodes of the plan with this operator.
    pub nodes: usize,
}

/// The executor tract runs a plan on. tract-linalg (feature `multithread-mm`) threads
/// matrix products (conv included) and element-wise ops on a rayon pool; the plan carries
/// it in [`RunOptions::executor`], so two forecasters in one process keep their own pools
/// and the process-wide default (`set_default_executor`) is left alone.
fn executor(threads: usize) -> Result<Executor, ForecastError> {
    if threads <= 1 {
        return Ok(Executor::SingleThread);
    }
    rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .thread_name(|i| format!("occ-tract-{i}"))
        .build()
        .map(|pool| Executor::MultiThread(Arc::new(pool)))
        .map_err(|e| ForecastError::ThreadPool {
            threads,
            reason: e.to_string(),
        })
}

fn copy_output(value: &TValue, out: &mut [f32]) -> Result<(), ForecastError> {
    let run_err = |e: TractError| ForecastError::Run {
        reason: format!("{e:#}"),
    };
    let view = value.try_as_plain_ram().map_err(run_err)?;
    let data = view.as_slice::<f32>().map_err(run_err)?;
    if data.len() != out.len() {
        return Err(ForecastError::Run {
            reason: format!("output has {} values, {} expected", data.len(), out.len()),
        });
    }
    out.copy_from_slice(data);
    Ok(())
}

impl Backend for OnnxForecaster {
    fn forecast(
        &mut self,
        input_u8: &[u8],
        out_logits: &mut [f32],
        out_residual: &mut [f32],
    ) -> Result<(), ForecastError> {
        check_lengths(&self.grid, input_u8, out_logits, out_residual)?;
        let run_err = |e: TractError| ForecastError::Run {
            reason: format!("{e:#}"),
        };
        let tensor = self.input_tensor(input_u8)?;
        let outputs = self.state.run(tvec!(tensor.into())).map_err(run_err)?;
        match outputs.as_slice() {
            [logits, residual] => {
                copy_output(logits, out_logits)?;
                copy_output(residual, out_residual)
            }
            other => Err(ForecastError::Run {
                reason: format!("model returned {} outputs, 2 expected", other.len()),
            }),
        }
    }
}
