//! The forecaster backends on a tiny grid, with ONNX models the test writes itself.
#![allow(clippy::unwrap_used)] // test helpers outside #[test] fns

use std::path::Path;

use occ_forecaster::{
    Backend, ForecastError, InputType, OnnxForecaster, PERSISTENCE_LOGIT, Persistence, bench,
};
use occ_geom::{EgoBox, Grid, GridConfig};
use prost::Message;
use tract_onnx::pb;
use tract_onnx::pb::tensor_proto::DataType;

/// 16 columns x 12 rows x 3 height bins, 2 sweeps (6 input channels), 2 horizons.
fn tiny_grid() -> Grid {
    Grid::new(GridConfig {
        x_min_m: -3.2,
        x_max_m: 3.2,
        y_min_m: -2.4,
        y_max_m: 2.4,
        z_min_m: -2.0,
        z_max_m: 1.6,
        cell_m: 0.4,
        z_cell_m: 1.2,
        history: 2,
        history_stride: 1,
        sweep_period_ms: 100,
        horizons_ms: vec![0, 500],
        ego_box: EgoBox::REFERENCE,
    })
    .unwrap()
}

enum Dim {
    Fixed(i64),
    Param(&'static str),
}

fn value_info(name: &str, elem: DataType, dims: &[Dim]) -> pb::ValueInfoProto {
    use pb::tensor_shape_proto::{Dimension, dimension::Value};
    let dim = dims
        .iter()
        .map(|d| Dimension {
            denotation: String::new(),
            value: Some(match d {
                Dim::Fixed(v) => Value::DimValue(*v),
                Dim::Param(p) => Value::DimParam((*p).to_string()),
            }),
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

fn f32_tensor(name: &str, dims: &[i64], data: Vec<f32>) -> pb::TensorProto {
    pb::TensorProto {
        name: name.to_string(),
        dims: dims.to_vec(),
        data_type: DataType::Float as i32,
        float_data: data,
        ..Default::default()
    }
}

fn node(
    op: &str,
    inputs: &[&str],
    outputs: &[&str],
    attrs: Vec<pb::AttributeProto>,
) -> pb::NodeProto {
    pb::NodeProto {
        op_type: op.to_string(),
        name: format!("{op}_{}", outputs[0]),
        input: inputs.iter().map(|s| s.to_string()).collect(),
        output: outputs.iter().map(|s| s.to_string()).collect(),
        attribute: attrs,
        ..Default::default()
    }
}

/// The weights of one 1x1 conv head: `w[k][c]`, `b[k]`.
struct Head {
    w: Vec<Vec<f32>>,
    b: Vec<f32>,
}

fn head(out_ch: usize, in_ch: usize, seed: f32) -> Head {
    Head {
        w: (0..out_ch)
            .map(|k| {
                (0..in_ch)
                    .map(|c| seed * (k as f32 + 1.0) - 0.25 * c as f32)
                    .collect()
            })
            .collect(),
        b: (0..out_ch).map(|k| 0.5 * k as f32 - seed).collect(),
    }
}

struct Spec {
    input_elem: DataType,
    input_dims: Vec<Dim>,
    logits: Head,
    residual: Head,
}

/// A model: input `bev` -> (Cast to f32 if u8) -> two 1x1 Conv heads `logits`, `residual`.
fn write_model(path: &Path, spec: &Spec) {
    let in_ch = spec.logits.w[0].len() as i64;
    let mut nodes = Vec::new();
    let mut x = "bev";
    if spec.input_elem == DataType::Uint8 {
        nodes.push(node(
            "Cast",
            &["bev"],
            &["bev_f32"],
            vec![pb::AttributeProto {
                name: "to".to_string(),
                r#type: pb::attribute_proto::AttributeType::Int as i32,
                i: DataType::Float as i64,
                ..Default::default()
            }],
        ));
        x = "bev_f32";
    }
    let mut initializer = Vec::new();
    for (name, h) in [("logits", &spec.logits), ("residual", &spec.residual)] {
        let out_ch = h.w.len() as i64;
        let (wn, bn) = (format!("{name}_w"), format!("{name}_b"));
        initializer.push(f32_tensor(&wn, &[out_ch, in_ch, 1, 1], h.w.concat()));
        initializer.push(f32_tensor(&bn, &[out_ch], h.b.clone()));
        nodes.push(node("Conv", &[x, &wn, &bn], &[name], vec![]));
    }
    let graph = pb::GraphProto {
        name: "tiny".to_string(),
        node: nodes,
        initializer,
        input: vec![value_info("bev", spec.input_elem, &spec.input_dims)],
        output: vec![
            value_info("logits", DataType::Float, &[]),
            value_info("residual", DataType::Float, &[]),
        ],
        ..Default::default()
    };
    let model = pb::ModelProto {
        ir_version: 8,
        producer_name: "occ-forecaster-test".to_string(),
        opset_import: vec![pb::OperatorSetIdProto {
            domain: String::new(),
            version: 13,
        }],
        graph: Some(graph),
        ..Default::default()
    };
    std::fs::write(path, model.encode_to_vec()).unwrap();
}

fn good_spec(grid: &Grid, elem: DataType) -> Spec {
    let c = grid.input_channels();
    let t = grid.horizons();
    Spec {
        input_elem: elem,
        input_dims: vec![
            Dim::Param("N"),
            Dim::Fixed(c as i64),
            Dim::Fixed(grid.length as i64),
            Dim::Fixed(grid.width as i64),
        ],
        logits: head(t, c, 0.5),
        residual: head(t, c, -0.125),
    }
}

fn sample_input(grid: &Grid) -> Vec<u8> {
    let [c, l, w] = grid.input_shape();
    (0..c * l * w)
        .map(|i| ((i * 7 + i / 5) % 3) as u8)
        .collect()
}

/// `out[k, p] = sum_c w[k][c] * x[c, p] + b[k]`, by hand.
fn conv1x1(h: &Head, x: &[u8], cells: usize) -> Vec<f32> {
    let mut out = Vec::new();
    for (wk, bk) in h.w.iter().zip(&h.b) {
        for p in 0..cells {
            let s: f32 = wk
                .iter()
                .enumerate()
                .map(|(c, wc)| wc * f32::from(x[c * cells + p]))
                .sum();
            out.push(s + bk);
        }
    }
    out
}

fn run(backend: &mut dyn Backend, grid: &Grid, input: &[u8]) -> (Vec<f32>, Vec<f32>) {
    let [t, l, w] = grid.forecast_shape();
    let mut logits = vec![f32::NAN; t * l * w];
    let mut residual = vec![f32::NAN; t * l * w];
    backend.forecast(input, &mut logits, &mut residual).unwrap();
    (logits, residual)
}

fn assert_close(got: &[f32], want: &[f32]) {
    assert_eq!(got.len(), want.len());
    for (i, (g, w)) in got.iter().zip(want).enumerate() {
        assert!(
            (g - w).abs() <= 1e-4 * (1.0 + w.abs()),
            "value {i}: got {g}, want {w}"
        );
    }
}

#[test]
fn onnx_model_matches_hand_computation_f32_and_u8_and_threads() {
    let grid = tiny_grid();
    let dir = tempfile::tempdir().unwrap();
    let input = sample_input(&grid);
    for (elem, threads, want_type) in [
        (DataType::Float, 1, InputType::F32),
        (DataType::Float, 2, InputType::F32),
        (DataType::Uint8, 2, InputType::U8),
    ] {
        let path = dir.path().join(format!("m_{}_{threads}.onnx", elem as i32));
        let spec = good_spec(&grid, elem);
        write_model(&path, &spec);
        let mut f = OnnxForecaster::load(&path, &grid, threads).unwrap();
        assert_eq!(f.input_type(), want_type);
        assert_eq!(f.threads(), threads);
        let (logits, residual) = run(&mut f, &grid, &input);
        assert_close(&logits, &conv1x1(&spec.logits, &input, grid.cells()));
        assert_close(&residual, &conv1x1(&spec.residual, &input, grid.cells()));
        // The state is reused: a second run gives the same answer.
        let (logits2, _) = run(&mut f, &grid, &input);
        assert_eq!(logits, logits2);
        assert!(bench(&mut f, &grid, 3).unwrap() > 0.0);
    }
}

#[test]
fn wrong_output_shape_is_refused_with_both_shapes() {
    let grid = tiny_grid();
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("three_horizons.onnx");
    let mut spec = good_spec(&grid, DataType::Float);
    spec.residual = head(3, grid.input_channels(), 1.0);
    write_model(&path, &spec);
    let err = OnnxForecaster::load(&path, &grid, 1).unwrap_err();
    assert!(
        matches!(err, ForecastError::OutputShape { index: 1, .. }),
        "{err}"
    );
    let msg = err.to_string();
    assert!(
        msg.contains("[1, 3, 12, 16]") && msg.contains("[1, 2, 12, 16]"),
        "{msg}"
    );
}

#[test]
fn wrong_input_shape_is_refused_with_both_shapes() {
    let grid = tiny_grid();
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("wrong_width.onnx");
    let mut spec = good_spec(&grid, DataType::Float);
    spec.input_dims[3] = Dim::Fixed(17);
    write_model(&path, &spec);
    let err = OnnxForecaster::load(&path, &grid, 1).unwrap_err();
    assert!(matches!(err, ForecastError::InputShape { .. }), "{err}");
    let msg = err.to_string();
    assert!(
        msg.contains("[N, 6, 12, 17]") && msg.contains("[1, 6, 12, 16]"),
        "{msg}"
    );
}

#[test]
fn non_onnx_and_missing_files_are_reported() {
    let grid = tiny_grid();
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("notes.onnx");
    std::fs::write(&path, "this is a text file, not a model\n").unwrap();
    let err = OnnxForecaster::load(&path, &grid, 1).unwrap_err();
    assert!(matches!(err, ForecastError::NotOnnx { .. }), "{err}");
    assert!(err.to_string().contains("is not an ONNX model"), "{err}");

    let missing = dir.path().join("missing.onnx");
    let err = OnnxForecaster::load(&missing, &grid, 1).unwrap_err();
    assert!(matches!(err, ForecastError::Read { .. }), "{err}");
}

#[test]
fn persistence_carries_the_present_sweep_forward() {
    let grid = tiny_grid();
    let [c, l, w] = grid.input_shape();
    let cells = l * w;
    let h = grid.height;
    let mut input = vec![0_u8; c * cells];
    // A past-only cell (slot 0) must not show; present cells in two different bins do.
    let past_only = 5;
    let present_low = 3 * w + 4;
    let present_high = 11 * w + 15;
    input[past_only] = 1;
    input[h * cells + present_low] = 2; // slot 1, bin 0
    input[(h + h - 1) * cells + present_high] = 1; // slot 1, top bin
    let mut p = Persistence::new(&grid);
    let (logits, residual) = run(&mut p, &grid, &input);
    for t in 0..grid.horizons() {
        for cell in 0..cells {
            let want = if cell == present_low || cell == present_high {
                PERSISTENCE_LOGIT
            } else {
                -PERSISTENCE_LOGIT
            };
            assert_eq!(logits[t * cells + cell], want, "horizon {t} cell {cell}");
        }
    }
    assert!(residual.iter().all(|&r| r == 0.0));
    assert!(bench(&mut p, &grid, 5).unwrap() >= 0.0);
}

#[test]
fn persistence_leaves_out_the_road_where_the_mounting_puts_it() {
    let grid = tiny_grid(); // height bins centred at -1.4, -0.2 and 1.0 m
    let [c, l, w] = grid.input_shape();
    let cells = l * w;
    let h = grid.height;
    let mut input = vec![0_u8; c * cells];
    let (bin0, bin1, top) = (3 * w + 4, 5 * w + 6, 11 * w + 15);
    input[h * cells + bin0] = 1;
    input[(h + 1) * cells + bin1] = 1;
    input[(h + h - 1) * cells + top] = 1;
    let occupied =
        |logits: &[f32]| -> Vec<usize> { (0..cells).filter(|&k| logits[k] > 0.0).collect() };
    let mut p = Persistence::new(&grid);
    // mounted 1.84 m up (the default): the cutoff is at -1.5 m, every bin counts
    assert_eq!(
        occupied(&run(&mut p, &grid, &input).0),
        vec![bin0, bin1, top]
    );
    // 0.4 m up: the road is at -0.4 m, the cutoff at -0.06 m
    p.set_sensor_height_m(0.4);
    assert_eq!(occupied(&run(&mut p, &grid, &input).0), vec![top]);
    // an implausible height changes nothing
    p.set_sensor_height_m(-3.0);
    assert_eq!(occupied(&run(&mut p, &grid, &input).0), vec![top]);
}

#[test]
fn wrong_buffer_lengths_are_refused() {
    let grid = tiny_grid();
    let mut p = Persistence::new(&grid);
    let [t, l, w] = grid.forecast_shape();
    let mut logits = vec![0.0; t * l * w];
    let mut residual = vec![0.0; t * l * w - 1];
    let input = sample_input(&grid);
    let err = p.forecast(&input, &mut logits, &mut residual).unwrap_err();
    assert!(matches!(err, ForecastError::OutputLength { .. }), "{err}");
    let err = p
        .forecast(&input[1..], &mut logits, &mut residual)
        .unwrap_err();
    assert!(matches!(err, ForecastError::InputLength { .. }), "{err}");
}
