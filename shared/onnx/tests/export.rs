//! The exporter against the reference forward: tiny graphs per op, the §8 topology with
//! random weights, and the forecaster's loader on the cpu grid.
//!
//! Tolerance: for each output tensor, `max|tract - reference| / max(1e-6, max|reference|)`
//! (`occ_onnx::reference::max_relative_error`) must be at most 1e-4.
#![allow(clippy::unwrap_used)] // test helpers outside #[test] fns

use std::path::Path;

use occ_forecaster::{Backend, InputType, OnnxForecaster};
use occ_geom::{Grid, Profile};
use occ_onnx::fold::{fold_conv, fold_conv_transpose};
use occ_onnx::reference::{forward, forward_u8, max_relative_error};
use occ_onnx::synthetic::{self, Rng, Topology, random_bn, random_conv, random_conv_transpose};
use occ_onnx::{
    BatchNorm, Conv2d, ConvTranspose2d, NetSpec, Node, OPSET, OnnxError, Op, to_model_proto,
    write_onnx,
};
use tract_onnx::pb;
use tract_onnx::prelude::*;

const TOL: f64 = 1e-4;

fn node(name: &str, op: Op, inputs: &[&str]) -> Node {
    Node {
        name: name.to_string(),
        op,
        inputs: inputs.iter().map(|s| s.to_string()).collect(),
    }
}

fn spec(input_shape: [usize; 4], nodes: Vec<Node>, outputs: &[&str]) -> NetSpec {
    NetSpec {
        input: "x".to_string(),
        input_shape,
        input_u8: false,
        nodes,
        outputs: outputs.iter().map(|s| s.to_string()).collect(),
        metadata: vec![("occ.test".to_string(), "1".to_string())],
    }
}

fn conv_op(conv: Conv2d, bn: Option<BatchNorm>, relu: bool) -> Op {
    Op::Conv { conv, bn, relu }
}

fn random_input(spec: &NetSpec, seed: u64) -> Vec<f32> {
    let [_, c, h, w] = spec.input_shape;
    let mut rng = Rng::new(seed);
    if spec.input_u8 {
        (0..c * h * w)
            .map(|_| (rng.next_u64() % 3) as f32)
            .collect()
    } else {
        rng.symmetric(c * h * w, 1.0)
    }
}

/// Runs the ONNX file with tract as a plain user would; returns the outputs and their shapes.
fn run_tract(
    path: &Path,
    spec: &NetSpec,
    input: &[f32],
) -> TractResult<Vec<(Vec<usize>, Vec<f32>)>> {
    let plan = tract_onnx::onnx()
        .model_for_path(path)?
        .into_optimized()?
        .into_runnable()?;
    let tensor = if spec.input_u8 {
        let bytes: Vec<u8> = input.iter().map(|&v| v as u8).collect();
        Tensor::from_shape(&spec.input_shape, &bytes)?
    } else {
        Tensor::from_shape(&spec.input_shape, input)?
    };
    let outs = plan.run(tvec!(tensor.into()))?;
    outs.iter()
        .map(|t| {
            let view = t.try_as_plain_ram()?;
            Ok((t.shape().to_vec(), view.as_slice::<f32>()?.to_vec()))
        })
        .collect()
}

/// Exports `spec`, runs it with tract and checks every output against the reference.
fn assert_parity(spec: &NetSpec, seed: u64) {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("net.onnx");
    write_onnx(spec, &path).unwrap();
    let input = random_input(spec, seed);
    let want = forward(spec, &input).unwrap();
    let got = run_tract(&path, spec, &input).unwrap();
    let shapes = spec.output_shapes().unwrap();
    assert_eq!(got.len(), want.len());
    for (k, ((gs, g), w)) in got.iter().zip(&want).enumerate() {
        assert_eq!(gs[..], shapes[k][..], "output {k} shape");
        let err = max_relative_error(g, w);
        assert!(
            err <= TOL,
            "output {k} {:?}: relative error {err:e} > {TOL:e}",
            spec.outputs[k]
        );
        assert!(w.iter().any(|&v| v != 0.0), "output {k} is all zeros");
    }
}

#[test]
fn metadata_round_trips_and_a_non_model_is_refused() {
    let mut rng = Rng::new(9);
    let s = spec(
        [1, 2, 8, 8],
        vec![node(
            "c",
            conv_op(random_conv(&mut rng, 2, 3, 3, 1, 1, true), None, false),
            &["x"],
        )],
        &["c"],
    );
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("m.onnx");
    write_onnx(&s, &path).unwrap();
    assert_eq!(
        occ_onnx::read_metadata(&path).unwrap(),
        vec![("occ.test".to_string(), "1".to_string())]
    );
    let junk = dir.path().join("junk.onnx");
    std::fs::write(&junk, b"\xff\xff\xff\xffnot protobuf").unwrap();
    let err = occ_onnx::read_metadata(&junk).unwrap_err().to_string();
    assert!(
        err.contains("junk.onnx") && err.contains("not an ONNX model"),
        "{err}"
    );
}

#[test]
fn conv_variants_match_reference() {
    let mut rng = Rng::new(1);
    let shape = [1, 3, 32, 24];
    let mut cases = vec![
        (random_conv(&mut rng, 3, 5, 3, 1, 1, true), None, true),
        (
            random_conv(&mut rng, 3, 5, 3, 2, 1, false),
            Some(random_bn(&mut rng, 5)),
            true,
        ),
        (
            random_conv(&mut rng, 3, 4, 1, 1, 0, true),
            Some(random_bn(&mut rng, 4)),
            false,
        ),
        (random_conv(&mut rng, 3, 2, 3, 1, 0, true), None, false),
    ];
    // Non-square kernel, stride and padding.
    let mut odd = random_conv(&mut rng, 3, 4, 3, 1, 1, true);
    odd.kernel = [5, 3];
    odd.stride = [2, 1];
    odd.padding = [2, 0];
    odd.weight = rng.symmetric(4 * 3 * 5 * 3, 0.5);
    cases.push((odd, Some(random_bn(&mut rng, 4)), true));
    for (i, (conv, bn, relu)) in cases.into_iter().enumerate() {
        let s = spec(
            shape,
            vec![node("y", conv_op(conv, bn, relu), &["x"])],
            &["y"],
        );
        assert_parity(&s, 10 + i as u64);
    }
}

#[test]
fn conv_transpose_stride_2_matches_reference() {
    let mut rng = Rng::new(2);
    let shape = [1, 4, 16, 12];
    // (kernel, padding, expected output height for 16 rows)
    for (i, (k, p, bias, want_h)) in [
        (2, 0, false, 32),
        (3, 1, true, 31),
        (4, 1, false, 32),
        (3, 0, true, 33),
    ]
    .into_iter()
    .enumerate()
    {
        let conv = random_conv_transpose(&mut rng, 4, 3, k, 2, p, bias);
        let op = Op::ConvTranspose {
            conv,
            bn: Some(random_bn(&mut rng, 3)),
            relu: i % 2 == 0,
        };
        let s = spec(shape, vec![node("up", op, &["x"])], &["up"]);
        assert_eq!(s.output_shapes().unwrap()[0][2], want_h, "k={k} p={p}");
        assert_parity(&s, 20 + i as u64);
    }
}

#[test]
fn max_pool_2_and_4_match_reference() {
    for (i, (size, h, w)) in [(2, 32, 24), (4, 32, 24), (4, 30, 22), (2, 7, 5)]
        .into_iter()
        .enumerate()
    {
        let s = spec(
            [1, 3, h, w],
            vec![node("p", Op::MaxPool { size }, &["x"])],
            &["p"],
        );
        assert_eq!(s.output_shapes().unwrap()[0], [1, 3, h / size, w / size]);
        assert_parity(&s, 30 + i as u64);
    }
}

#[test]
fn upsample_nearest_matches_reference_and_repeats_values() {
    for (i, factor) in [2, 3].into_iter().enumerate() {
        let s = spec(
            [1, 2, 8, 6],
            vec![node("u", Op::UpsampleNearest { factor }, &["x"])],
            &["u"],
        );
        assert_parity(&s, 40 + i as u64);
    }
    // By hand: each value repeated 2x2.
    let s = spec(
        [1, 1, 1, 2],
        vec![node("u", Op::UpsampleNearest { factor: 2 }, &["x"])],
        &["u"],
    );
    let out = forward(&s, &[1.0, 2.0]).unwrap();
    assert_eq!(out[0], vec![1.0, 1.0, 2.0, 2.0, 1.0, 1.0, 2.0, 2.0]);
}

#[test]
fn concat_of_four_and_two_outputs_match_reference() {
    let mut rng = Rng::new(5);
    let nodes = vec![
        node(
            "a",
            conv_op(random_conv(&mut rng, 3, 2, 3, 1, 1, true), None, true),
            &["x"],
        ),
        node(
            "b",
            conv_op(random_conv(&mut rng, 3, 4, 1, 1, 0, false), None, false),
            &["x"],
        ),
        node("p", Op::MaxPool { size: 2 }, &["x"]),
        node("pu", Op::UpsampleNearest { factor: 2 }, &["p"]),
        node("cat", Op::Concat, &["x", "a", "b", "pu"]),
        node(
            "y",
            conv_op(random_conv(&mut rng, 12, 2, 3, 1, 1, true), None, false),
            &["cat"],
        ),
    ];
    let s = spec([1, 3, 32, 24], nodes, &["y", "cat"]);
    assert_eq!(
        s.output_shapes().unwrap(),
        vec![[1, 2, 32, 24], [1, 12, 32, 24]]
    );
    assert_parity(&s, 50);
}

#[test]
fn u8_input_is_cast() {
    let mut rng = Rng::new(6);
    let mut s = spec(
        [1, 3, 16, 8],
        vec![
            node("f", Op::CastF32, &["x"]),
            node(
                "y",
                conv_op(random_conv(&mut rng, 3, 2, 3, 1, 1, true), None, true),
                &["f"],
            ),
        ],
        &["y"],
    );
    s.input_u8 = true;
    assert_parity(&s, 60);
    let proto = to_model_proto(&s).unwrap();
    let graph = proto.graph.unwrap();
    assert_eq!(graph.node[0].op_type, "Cast");
    match graph.input[0]
        .r#type
        .as_ref()
        .and_then(|t| t.value.as_ref())
    {
        Some(pb::type_proto::Value::TensorType(t)) => {
            assert_eq!(t.elem_type, pb::tensor_proto::DataType::Uint8 as i32);
        }
        other => panic!("input type {other:?}"),
    }
    // A value that is not a u8 is refused by the reference.
    let mut x = random_input(&s, 1);
    x[5] = 0.5;
    assert!(matches!(
        forward(&s, &x),
        Err(OnnxError::InputNotU8 { index: 5, .. })
    ));
}

#[test]
fn batch_norm_folding_is_exact() {
    // By hand, exactly representable: s = 3 / sqrt(3 + 1) = 1.5.
    let bn = BatchNorm {
        gamma: vec![3.0, 1.0],
        beta: vec![0.5, -1.0],
        mean: vec![1.0, 2.0],
        var: vec![3.0, 0.0],
        eps: 1.0,
    };
    let conv = Conv2d {
        in_channels: 1,
        out_channels: 2,
        kernel: [1, 1],
        stride: [1, 1],
        padding: [0, 0],
        weight: vec![2.0, 4.0],
        bias: Some(vec![1.0, 0.0]),
    };
    let f = fold_conv(&conv, &bn);
    assert_eq!(f.weight, vec![3.0, 4.0]);
    // b' = (b - mean) * s + beta: (1 - 1) * 1.5 + 0.5, (0 - 2) * 1 - 1.
    assert_eq!(f.bias, Some(vec![0.5, -3.0]));
    let ct = ConvTranspose2d {
        in_channels: 2,
        out_channels: 2,
        kernel: [1, 1],
        stride: [2, 2],
        padding: [0, 0],
        // [in, out, 1, 1]: the scale runs along `out`.
        weight: vec![2.0, 2.0, 4.0, 4.0],
        bias: None,
    };
    let f = fold_conv_transpose(&ct, &bn);
    assert_eq!(f.weight, vec![3.0, 2.0, 6.0, 4.0]);
    assert_eq!(f.bias, Some(vec![-1.0, -3.0]));

    // The exporter writes exactly the folded spec, and folding does not change the function.
    let s = synthetic::network(&Topology::tiny(3, 16, 8, 2), 7);
    let folded = s.folded();
    assert!(folded.nodes.iter().all(|n| !matches!(
        &n.op,
        Op::Conv { bn: Some(_), .. } | Op::ConvTranspose { bn: Some(_), .. }
    )));
    assert_eq!(
        to_model_proto(&s).unwrap(),
        to_model_proto(&folded).unwrap()
    );
    let x = random_input(&s, 3);
    for (a, b) in forward(&s, &x)
        .unwrap()
        .iter()
        .zip(&forward(&folded, &x).unwrap())
    {
        assert!(max_relative_error(a, b) <= 1e-6);
    }
}

#[test]
fn full_network_of_section_8_matches_reference() {
    for (seed, u8_input) in [(11, false), (12, true)] {
        let mut topo = Topology::tiny(6, 32, 24, 3);
        topo.input_u8 = u8_input;
        let s = synthetic::network(&topo, seed);
        assert_eq!(s.output_shapes().unwrap(), vec![[1, 3, 32, 24]; 2]);
        assert_parity(&s, seed);
    }
    // Kernel-4 transposed convs and 1x1 heads, too.
    let mut topo = Topology::tiny(4, 16, 24, 2);
    topo.up_kernel = 4;
    topo.head_kernel = 1;
    assert_parity(&synthetic::network(&topo, 13), 13);
}

#[test]
fn paper_topology_has_the_paper_size() {
    let grid = Grid::profile(Profile::Reference);
    let topo = Topology::paper(
        grid.input_channels(),
        grid.length,
        grid.width,
        grid.horizons(),
    );
    assert_eq!(topo.in_channels, 540);
    let s = synthetic::network(&topo, 1);
    let [t, l, w] = grid.forecast_shape();
    assert_eq!(s.output_shapes().unwrap(), vec![[1, t, l, w]; 2]);
    let shapes = s.node_shapes().unwrap();
    let cat = s.nodes.iter().position(|n| n.name == "cat").unwrap();
    assert_eq!(shapes[cat], [1, 480, l / 4, w / 4]);
    // ALGORITHMS.md: about 8.4 M with 3x3 transposed convs; kernel-2 ones make it ~8.0 M.
    let params = s.parameter_count();
    assert!((7_900_000..8_100_000).contains(&params), "{params}");
}

/// Exports the network for `profile`'s grid, loads it with the forecaster's ONNX backend
/// (`u8` input, and `f32` input if `both_inputs`) and compares its forecast with the
/// reference.
fn forecaster_matches_reference(
    profile: Profile,
    both_inputs: bool,
    topo_of: impl Fn(&Grid) -> Topology,
) {
    let grid = Grid::profile(profile);
    let dir = tempfile::tempdir().unwrap();
    let [c, l, w] = grid.input_shape();
    let mut rng = Rng::new(99);
    let input: Vec<u8> = (0..c * l * w)
        .map(|_| u8::from(rng.next_u64().is_multiple_of(4)))
        .collect();
    let variants = [(true, InputType::U8), (false, InputType::F32)];
    for (u8_input, want_type) in variants.into_iter().take(if both_inputs { 2 } else { 1 }) {
        let mut topo = topo_of(&grid);
        topo.input_u8 = u8_input;
        let s = synthetic::network(&topo, 5);
        let path = dir
            .path()
            .join(format!("{}_{u8_input}.onnx", profile.name()));
        write_onnx(&s, &path).unwrap();
        let mut f = OnnxForecaster::load(&path, &grid, 2).unwrap();
        assert_eq!(f.input_type(), want_type);
        let n = grid.horizons() * grid.cells();
        let (mut logits, mut cost) = (vec![f32::NAN; n], vec![f32::NAN; n]);
        f.forecast(&input, &mut logits, &mut cost).unwrap();
        let want = forward_u8(&s, &input).unwrap();
        for (k, got) in [logits, cost].iter().enumerate() {
            let err = max_relative_error(got, &want[k]);
            assert!(
                err <= TOL,
                "{} output {k}: relative error {err:e}",
                profile.name()
            );
        }
    }
}

#[test]
fn forecaster_loads_the_export_for_the_cpu_grid() {
    forecaster_matches_reference(Profile::Cpu, true, |g| Topology {
        block_layers: [2, 1, 1, 1, 1],
        block_channels: [2, 2, 2, 2, 2],
        decoder_channels: [2, 2],
        ..Topology::tiny(g.input_channels(), g.length, g.width, g.horizons())
    });
}

#[test]
fn invalid_specs_are_refused_naming_the_node() {
    let mut rng = Rng::new(8);
    let good = || {
        let mut rng = Rng::new(8);
        spec(
            [1, 3, 8, 8],
            vec![
                node(
                    "a",
                    conv_op(random_conv(&mut rng, 3, 4, 3, 1, 1, true), None, true),
                    &["x"],
                ),
                node("p", Op::MaxPool { size: 2 }, &["a"]),
                node("cat", Op::Concat, &["a", "x"]),
            ],
            &["cat"],
        )
    };
    good().validate().unwrap();
    let expect = |s: NetSpec, words: &[&str]| {
        let e = s.validate().unwrap_err().to_string();
        for w in words {
            assert!(e.contains(w), "{e:?} lacks {w:?}");
        }
        assert!(to_model_proto(&s).is_err());
        assert!(forward(&s, &vec![0.0; 3 * 64]).is_err());
    };
    let mut s = good();
    s.nodes[1].inputs = vec!["nope".to_string()];
    expect(s, &["node 1 \"p\"", "\"nope\""]);

    let mut s = good();
    if let Op::Conv { conv, .. } = &mut s.nodes[0].op {
        conv.weight.pop();
    }
    expect(s, &["node 0 \"a\"", "weight", "107", "108"]);

    let mut s = good();
    s.nodes[0].op = conv_op(random_conv(&mut rng, 5, 4, 3, 1, 1, true), None, true);
    expect(s, &["\"a\"", "3 channels", "takes 5"]);

    let mut s = good();
    s.nodes[2].inputs = vec!["a".to_string(), "p".to_string()];
    expect(s, &["node 2 \"cat\"", "8x8", "4x4"]);

    let mut s = good();
    s.input_u8 = true;
    expect(s, &["\"a\"", "u8", "CastF32"]);

    let mut s = good();
    s.nodes[1].name = "a".to_string();
    expect(s, &["node 1 \"a\"", "already taken"]);

    let mut s = good();
    s.outputs.push("ghost".to_string());
    expect(s, &["output 1 \"ghost\""]);

    let mut s = good();
    if let Op::Conv { bn, .. } = &mut s.nodes[0].op {
        let mut b = random_bn(&mut rng, 4);
        b.var[2] = f32::NAN;
        *bn = Some(b);
    }
    expect(s, &["\"a\"", "var[2]"]);

    let mut s = good();
    s.nodes[2] = node("cat", Op::Concat, &["a"]);
    expect(s, &["\"cat\"", "two or more"]);

    // A node named like a tensor the exporter generates for another node.
    let mut s = good();
    s.nodes[1].name = "a/weight".to_string();
    s.nodes[2].inputs = vec!["a".to_string(), "x".to_string()];
    s.validate().unwrap();
    let e = to_model_proto(&s).unwrap_err().to_string();
    assert!(
        e.contains("\"a/weight\"") && e.contains("already taken"),
        "{e}"
    );

    // The reference checks the input length.
    assert!(matches!(
        forward(&good(), &[0.0; 5]),
        Err(OnnxError::InputLength {
            expected: 192,
            got: 5,
            ..
        })
    ));
}

#[test]
fn model_proto_declares_opset_shapes_and_raw_weights() {
    let s = synthetic::network(&Topology::tiny(6, 32, 24, 3), 3);
    let proto = to_model_proto(&s).unwrap();
    assert_eq!(proto.opset_import[0].version, OPSET);
    let graph = proto.graph.unwrap();
    let dims = |v: &pb::ValueInfoProto| -> Vec<i64> {
        match v.r#type.as_ref().and_then(|t| t.value.as_ref()) {
            Some(pb::type_proto::Value::TensorType(t)) => t
                .shape
                .as_ref()
                .unwrap()
                .dim
                .iter()
                .map(|d| match d.value {
                    Some(pb::tensor_shape_proto::dimension::Value::DimValue(v)) => v,
                    _ => -1,
                })
                .collect(),
            _ => vec![],
        }
    };
    assert_eq!(graph.input[0].name, "bev");
    assert_eq!(dims(&graph.input[0]), vec![1, 6, 32, 24]);
    let outs: Vec<&str> = graph.output.iter().map(|o| o.name.as_str()).collect();
    assert_eq!(outs, vec!["occ/head", "cost/head"]);
    for o in &graph.output {
        assert_eq!(dims(o), vec![1, 3, 32, 24]);
    }
    // Every weight is stored once, as raw little-endian f32.
    let stored: usize = graph.initializer.iter().map(|t| t.raw_data.len() / 4).sum();
    let scales = graph
        .initializer
        .iter()
        .filter(|t| t.name.ends_with("/scales"))
        .count();
    let bn_channels: usize = s
        .nodes
        .iter()
        .map(|n| match &n.op {
            Op::Conv { bn: Some(b), .. } | Op::ConvTranspose { bn: Some(b), .. } => b.gamma.len(),
            _ => 0,
        })
        .sum();
    // Folding turns gamma and beta into one bias per channel.
    assert_eq!(stored, s.parameter_count() - bn_channels + 4 * scales);
    let resize = graph.node.iter().find(|n| n.op_type == "Resize").unwrap();
    let attr = |name: &str| {
        resize
            .attribute
            .iter()
            .find(|a| a.name == name)
            .map(|a| String::from_utf8_lossy(&a.s).to_string())
    };
    assert_eq!(attr("mode").as_deref(), Some("nearest"));
    assert_eq!(
        attr("coordinate_transformation_mode").as_deref(),
        Some("asymmetric")
    );
    assert_eq!(attr("nearest_mode").as_deref(), Some("floor"));
}

fn reference_grid_topology(g: &Grid) -> Topology {
    Topology {
        block_layers: [1, 1, 1, 1, 1],
        block_channels: [1, 1, 1, 1, 1],
        decoder_channels: [1, 1],
        ..Topology::tiny(g.input_channels(), g.length, g.width, g.horizons())
    }
}

/// The reference grid (540 input channels, 704 x 400): the forecaster's loader accepts the
/// export, `u8` and `f32` input alike (loading only; running it is the ignored test below).
#[test]
fn forecaster_loads_the_export_for_the_reference_grid() {
    let grid = Grid::profile(Profile::Reference);
    let dir = tempfile::tempdir().unwrap();
    for (u8_input, want_type) in [(true, InputType::U8), (false, InputType::F32)] {
        let mut topo = reference_grid_topology(&grid);
        topo.input_u8 = u8_input;
        let s = synthetic::network(&topo, 5);
        let path = dir.path().join(format!("reference_{u8_input}.onnx"));
        write_onnx(&s, &path).unwrap();
        let f = OnnxForecaster::load(&path, &grid, 1).unwrap();
        assert_eq!(f.input_type(), want_type);
    }
}

/// The forecast on the reference grid equals the reference forward. About 4-5 s on 2 idle
/// cores (a 540-channel 3x3 conv at 704 x 400 in the naive forward, and in tract), so it is
/// left out of the default run: `cargo test -p occ-onnx -- --ignored`.
#[test]
#[ignore = "about 5 s: run with --ignored"]
fn forecaster_matches_reference_on_the_reference_grid() {
    forecaster_matches_reference(Profile::Reference, false, reference_grid_topology);
}

#[test]
fn logit_offsets_shift_the_first_output_per_channel_and_nothing_else() {
    use occ_onnx::calibrate::{OFFSETS_METADATA, apply_logit_offsets, recorded_offsets};
    let topo = Topology::tiny(3, 16, 8, 3);
    let mut s = synthetic::network(&topo, 21);
    s.metadata = vec![("occ.variant".to_string(), "ours".to_string())];
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("net.onnx");
    write_onnx(&s, &path).unwrap();
    let bytes = std::fs::read(&path).unwrap();
    let offsets = [-0.5f32, 0.25, 1.0];
    let shifted = apply_logit_offsets(&bytes, &offsets, false).unwrap();
    // twice, and the metadata keeps the sum
    let twice = apply_logit_offsets(&shifted, &offsets, false).unwrap();
    let cal = dir.path().join("cal.onnx");
    std::fs::write(&cal, &twice).unwrap();
    let meta = occ_onnx::read_metadata(&cal).unwrap();
    assert_eq!(recorded_offsets(&meta).unwrap(), vec![-1.0, 0.5, 2.0]);
    for kv in &s.metadata {
        assert!(meta.contains(kv), "metadata {kv:?} kept");
    }
    assert_eq!(
        meta.iter().filter(|(k, _)| k == OFFSETS_METADATA).count(),
        1
    );

    let input = random_input(&s, 5);
    let base = run_tract(&path, &s, &input).unwrap();
    let got = run_tract(&cal, &s, &input).unwrap();
    let plane = topo.height * topo.width;
    for (c, chunk) in got[0].1.chunks_exact(plane).enumerate() {
        for (g, b) in chunk.iter().zip(&base[0].1[c * plane..]) {
            assert!(
                (g - b - 2.0 * offsets[c]).abs() < 1e-4,
                "channel {c}: {g} vs {b}"
            );
        }
    }
    assert_eq!(got[1].1, base[1].1, "the cost output must not move");
    // a freespace head moves the other way
    let ff = apply_logit_offsets(&bytes, &offsets, true).unwrap();
    std::fs::write(&cal, &ff).unwrap();
    let got = run_tract(&cal, &s, &input).unwrap();
    assert!((got[0].1[0] - base[0].1[0] + offsets[0]).abs() < 1e-4);
    // refusals: the wrong count, a non-finite offset, not a model
    let e = apply_logit_offsets(&bytes, &[0.0; 2], false).unwrap_err();
    assert!(
        e.to_string().contains("2 offsets for a head of 3 horizons"),
        "{e}"
    );
    assert!(apply_logit_offsets(&bytes, &[f32::NAN, 0.0, 0.0], false).is_err());
    assert!(apply_logit_offsets(b"not onnx", &offsets, false).is_err());
}
