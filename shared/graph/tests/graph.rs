//! The graph file: every error kind names its node and field, all errors come at once, the
//! deploy files validate, the hash is stable, the start order is right.

use std::path::{Path, PathBuf};

use occ_graph::{
    Backend, ErrorKind, GraphError, GraphErrors, MessageType, Mode, NodeKind, Pace, Source, check,
    load, parse,
};
use occ_msg::DType;

const FILE: &str = "test.toml";

/// A valid five-stage replay graph; tests append to it or replace parts of it.
const BASE: &str = r#"[graph]
name = "t"
mode = "replay"
grid = "cpu"

[[node]]
name = "ingest"
kind = "ingest"
outputs = [{ service = "sweep", message = "sweep" }]
[node.ingest]
source = "log"
pace = "realtime"

[[node]]
name = "voxelizer"
kind = "voxelizer"
inputs = [{ service = "sweep", message = "sweep" }]
outputs = [{ service = "bev_input", message = "bev_input" }]

[[node]]
name = "forecaster"
kind = "forecaster"
inputs = [{ service = "bev_input", message = "bev_input" }]
outputs = [{ service = "forecast", message = "forecast" }]

[[node]]
name = "scorer"
kind = "scorer"
inputs = [{ service = "forecast", message = "forecast" }, { service = "sweep", message = "sweep" }]
outputs = [{ service = "plan", message = "plan" }]

[[chain]]
name = "sweep_to_plan"
from = "ingest"
to = "scorer"
budget_ms = 100
"#;

fn errors(text: &str) -> GraphErrors {
    match parse(Path::new(FILE), text) {
        Ok(g) => panic!("expected errors, got a valid graph {g:?}"),
        Err(e) => e,
    }
}

/// The single error of `text` whose kind matches.
fn find(errs: &GraphErrors, pred: impl Fn(&ErrorKind) -> bool) -> GraphError {
    let hits: Vec<&GraphError> = errs.iter().filter(|e| pred(&e.kind)).collect();
    assert_eq!(hits.len(), 1, "expected one match in:\n{errs}");
    hits[0].clone()
}

fn line_of(text: &str, needle: &str) -> usize {
    text.lines()
        .position(|l| l.contains(needle))
        .map(|i| i + 1)
        .unwrap_or_else(|| panic!("{needle:?} not in text"))
}

fn assert_at(e: &GraphError, node: &str, field: &str, line: usize) {
    assert_eq!(e.node.as_deref(), Some(node), "{e}");
    assert_eq!(e.field.as_deref(), Some(field), "{e}");
    assert_eq!(e.location.map(|l| l.line), Some(line), "{e}");
    let shown = e.to_string();
    assert!(shown.starts_with(&format!("{FILE}:{line}:")), "{shown}");
    assert!(
        shown.contains(&format!("node '{node}': field '{field}': ")),
        "{shown}"
    );
}

#[test]
fn base_is_valid_with_defaults() {
    let g = parse(Path::new(FILE), BASE).unwrap();
    assert_eq!(g.name(), "t");
    assert_eq!(g.mode(), Mode::Replay);
    assert_eq!(g.nodes().len(), 4);
    let f = g.node("forecaster").unwrap();
    assert_eq!(f.binary, "occ-forecaster");
    assert_eq!(f.heartbeat_ms, 100);
    assert_eq!(f.heartbeat_timeout_ms, 1000);
    assert_eq!(f.forecaster.as_ref().unwrap().backend, Backend::Persistence);
    assert!(f.ingest.is_none());
    let i = g.node("ingest").unwrap().ingest.as_ref().unwrap();
    assert_eq!((i.source, i.pace), (Source::Log, Pace::Realtime));
    assert_eq!(
        g.transport_prefix(),
        format!("occ_{}_", &g.graph_hash_hex()[..8])
    );
}

#[test]
fn syntax_errors_carry_line_and_column() {
    let text = BASE.replace("name = \"voxelizer\"", "name = \"voxelizer");
    let errs = errors(&text);
    let e = &errs.errors[0];
    assert!(matches!(e.kind, ErrorKind::Syntax { .. }), "{errs}");
    let line = line_of(&text, "name = \"voxelizer");
    assert_eq!(e.location.map(|l| l.line), Some(line), "{errs}");
    assert!(e.to_string().starts_with(&format!("{FILE}:{line}:")), "{e}");
}

#[test]
fn unknown_fields_name_node_field_and_line() {
    let text = BASE.replace("pace = \"realtime\"", "pace = \"realtime\"\nspeed = 2");
    let errs = errors(&text);
    let e = find(&errs, |k| matches!(k, ErrorKind::Schema { .. }));
    assert_at(&e, "ingest", "ingest.speed", line_of(&text, "speed = 2"));
    assert!(e.to_string().contains("unknown field `speed`"), "{e}");

    // In an edge, and at the top level.
    let text = BASE.replace(
        "outputs = [{ service = \"plan\", message = \"plan\" }]",
        "outputs = [{ service = \"plan\", mesage = \"plan\" }]",
    ) + "\n[extra]\nx = 1\n";
    let errs = errors(&text);
    let e = find(
        &errs,
        |k| matches!(k, ErrorKind::Schema { message } if message.contains("mesage")),
    );
    assert_at(&e, "scorer", "outputs[0].mesage", line_of(&text, "mesage"));
    let e = find(
        &errs,
        |k| matches!(k, ErrorKind::Schema { message } if message.contains("extra")),
    );
    assert_eq!(e.field.as_deref(), Some("extra"));
    assert_eq!(e.location.map(|l| l.line), Some(line_of(&text, "[extra]")));
}

#[test]
fn wrong_types_are_reported_and_the_rest_still_checked() {
    let text = BASE.replace(
        "name = \"voxelizer\"\nkind = \"voxelizer\"",
        "name = \"voxelizer\"\nkind = \"voxelizer\"\nheartbeat_ms = \"fast\"\nready_timeout_ms = 0",
    );
    let errs = errors(&text);
    let e = find(&errs, |k| matches!(k, ErrorKind::Schema { .. }));
    assert_at(&e, "voxelizer", "heartbeat_ms", line_of(&text, "\"fast\""));
    let e = find(&errs, |k| matches!(k, ErrorKind::Zero));
    assert_at(
        &e,
        "voxelizer",
        "ready_timeout_ms",
        line_of(&text, "ready_timeout_ms = 0"),
    );
}

#[test]
fn unknown_kind() {
    let text = BASE.replace("kind = \"scorer\"", "kind = \"planner\"");
    let errs = errors(&text);
    let e = find(
        &errs,
        |k| matches!(k, ErrorKind::UnknownKind { kind } if kind == "planner"),
    );
    assert_at(&e, "scorer", "kind", line_of(&text, "\"planner\""));
}

#[test]
fn duplicate_node_name() {
    let text = BASE.replace("name = \"scorer\"", "name = \"voxelizer\"");
    let errs = errors(&text);
    let e = find(&errs, |k| matches!(k, ErrorKind::DuplicateNode { .. }));
    let second = text
        .lines()
        .enumerate()
        .filter(|(_, l)| *l == "name = \"voxelizer\"")
        .nth(1);
    assert_at(&e, "voxelizer", "name", second.unwrap().0 + 1);
    assert!(
        matches!(e.kind, ErrorKind::DuplicateNode { first_line, .. } if first_line == line_of(&text, "name = \"voxelizer\""))
    );
}

#[test]
fn input_without_producer() {
    let text = BASE.replace(
        "inputs = [{ service = \"bev_input\", message = \"bev_input\" }]",
        "inputs = [{ service = \"bev\", message = \"bev_input\" }]",
    );
    let errs = errors(&text);
    let e = find(
        &errs,
        |k| matches!(k, ErrorKind::NoProducer { service } if service == "bev"),
    );
    assert_at(
        &e,
        "forecaster",
        "inputs[0].service",
        line_of(&text, "service = \"bev\""),
    );
}

#[test]
fn consumed_with_another_message_type() {
    let text = BASE.replace(
        "{ service = \"sweep\", message = \"sweep\" }]\noutputs = [{ service = \"plan\"",
        "{ service = \"sweep\", message = \"bev_input\" }]\noutputs = [{ service = \"plan\"",
    );
    let errs = errors(&text);
    let e = find(&errs, |k| matches!(k, ErrorKind::MessageMismatch { .. }));
    assert_at(
        &e,
        "scorer",
        "inputs[1].message",
        line_of(&text, "\"sweep\", message = \"bev_input\""),
    );
    assert!(e.to_string().contains("produces it as \"sweep\""), "{e}");
}

#[test]
fn two_producers_of_one_service() {
    let text = BASE.replace(
        "outputs = [{ service = \"plan\", message = \"plan\" }]",
        "outputs = [{ service = \"plan\", message = \"plan\" }, { service = \"forecast\", message = \"metrics\" }]",
    );
    let errs = errors(&text);
    let e = find(
        &errs,
        |k| matches!(k, ErrorKind::TwoProducers { first, .. } if first == "forecaster"),
    );
    assert_at(
        &e,
        "scorer",
        "outputs[1].service",
        line_of(&text, "\"metrics\""),
    );
}

#[test]
fn kind_cannot_produce_message() {
    let text = BASE.replace(
        "outputs = [{ service = \"bev_input\", message = \"bev_input\" }]",
        "outputs = [{ service = \"bev_input\", message = \"bev_input\" }, { service = \"p2\", message = \"plan\" }]",
    );
    let errs = errors(&text);
    let e = find(&errs, |k| {
        matches!(
            k,
            ErrorKind::KindCannotProduce {
                kind: NodeKind::Voxelizer,
                ..
            }
        )
    });
    assert_at(
        &e,
        "voxelizer",
        "outputs[1].message",
        line_of(&text, "\"p2\""),
    );
}

#[test]
fn chain_with_missing_node_or_no_path() {
    let text = BASE.replace("to = \"scorer\"", "to = \"planner\"");
    let errs = errors(&text);
    let e = find(
        &errs,
        |k| matches!(k, ErrorKind::ChainMissingNode { node } if node == "planner"),
    );
    assert_eq!(e.chain.as_deref(), Some("sweep_to_plan"));
    assert_eq!(e.field.as_deref(), Some("to"));
    assert_eq!(
        e.location.map(|l| l.line),
        Some(line_of(&text, "\"planner\""))
    );
    assert!(
        e.to_string()
            .contains("chain 'sweep_to_plan': field 'to': "),
        "{e}"
    );

    let text = BASE.replace(
        "from = \"ingest\"\nto = \"scorer\"",
        "from = \"scorer\"\nto = \"ingest\"",
    );
    let errs = errors(&text);
    let e = find(&errs, |k| matches!(k, ErrorKind::ChainNoPath { .. }));
    assert_eq!(e.chain.as_deref(), Some("sweep_to_plan"));
    assert_eq!(e.field.as_deref(), Some("to"));
}

#[test]
fn cycles_are_refused_but_feedback_edges_in_train_are_not() {
    // voxelizer consumes the forecast: voxelizer -> forecaster -> voxelizer.
    let text = BASE.replace(
        "inputs = [{ service = \"sweep\", message = \"sweep\" }]\noutputs = [{ service = \"bev_input\"",
        "inputs = [{ service = \"sweep\", message = \"sweep\" }, { service = \"forecast\", message = \"forecast\" }]\noutputs = [{ service = \"bev_input\"",
    );
    let errs = errors(&text);
    let e = find(&errs, |k| matches!(k, ErrorKind::Cycle { .. }));
    let ErrorKind::Cycle { path } = &e.kind else {
        unreachable!()
    };
    assert_eq!(path, &["voxelizer", "forecaster", "voxelizer"]);
    assert_eq!(e.node.as_deref(), Some("voxelizer"));
    assert_eq!(e.field.as_deref(), Some("inputs[1]"));

    // Gradients back to the forecaster close a loop, which train mode allows.
    let train = BASE
        .replace("mode = \"replay\"", "mode = \"train\"")
        .replace("pace = \"realtime\"", "pace = \"lockstep\"")
        .replace(
            "inputs = [{ service = \"bev_input\", message = \"bev_input\" }]",
            "inputs = [{ service = \"bev_input\", message = \"bev_input\" }, { service = \"grad_cost\", message = \"grad_cost\" }]\nforecaster = { backend = \"trainable\" }",
        )
        .replace(
            "outputs = [{ service = \"plan\", message = \"plan\" }]",
            "outputs = [{ service = \"plan\", message = \"plan\" }, { service = \"grad_cost\", message = \"grad_cost\" }]",
        );
    let g = parse(Path::new(FILE), &train).unwrap_or_else(|e| panic!("{e}"));
    let order: Vec<&str> = g
        .topological_order()
        .iter()
        .map(|n| n.name.as_str())
        .collect();
    assert_eq!(order, ["ingest", "voxelizer", "forecaster", "scorer"]);

    // The same edges outside train mode are refused.
    let errs = errors(
        &train
            .replace("mode = \"train\"", "mode = \"replay\"")
            .replace("lockstep", "realtime")
            .replace("trainable", "persistence"),
    );
    let e = find(&errs, |k| {
        matches!(
            k,
            ErrorKind::FeedbackOutsideTrain {
                mode: Mode::Replay,
                ..
            }
        )
    });
    assert_eq!(e.node.as_deref(), Some("scorer"));
    assert_eq!(e.field.as_deref(), Some("outputs[1].message"));
}

#[test]
fn zero_heartbeat_and_backoff_below_cap() {
    let text = BASE.replace(
        "name = \"forecaster\"\nkind = \"forecaster\"",
        "name = \"forecaster\"\nkind = \"forecaster\"\nheartbeat_ms = 0\nbackoff_ms = 500\nbackoff_max_ms = 100",
    );
    let errs = errors(&text);
    let e = find(&errs, |k| matches!(k, ErrorKind::Zero));
    assert_at(
        &e,
        "forecaster",
        "heartbeat_ms",
        line_of(&text, "heartbeat_ms = 0"),
    );
    let e = find(&errs, |k| {
        matches!(
            k,
            ErrorKind::BackoffMaxBelowBackoff {
                backoff_ms: 500,
                backoff_max_ms: 100
            }
        )
    });
    assert_at(
        &e,
        "forecaster",
        "backoff_max_ms",
        line_of(&text, "backoff_max_ms = 100"),
    );
}

#[test]
fn log_names_in_the_ingest_section_are_kept_and_an_empty_one_is_refused() {
    let text = BASE.replace(
        "pace = \"realtime\"",
        "pace = \"realtime\"\npoints_topic = \"/velodyne_points\"\nsensor_frame = \"velodyne\"",
    );
    let g = parse(Path::new(FILE), &text).unwrap();
    let names = g.ingest_topics();
    assert_eq!(names.points_topic.as_deref(), Some("/velodyne_points"));
    assert_eq!(names.sensor_frame.as_deref(), Some("velodyne"));
    assert_eq!(names.tf_topic, None);
    assert_eq!(
        names.flags(),
        vec![
            ("--points-topic", "/velodyne_points"),
            ("--sensor-frame", "velodyne")
        ]
    );
    let text = BASE.replace(
        "pace = \"realtime\"",
        "pace = \"realtime\"\nworld_frame = \" \"",
    );
    let errs = errors(&text);
    let e = find(&errs, |k| matches!(k, ErrorKind::EmptyName));
    assert_at(
        &e,
        "ingest",
        "ingest.world_frame",
        line_of(&text, "world_frame = "),
    );
    let text = BASE.replace(
        "pace = \"realtime\"",
        "pace = \"realtime\"\nsensor_height_m = 0.4",
    );
    let g = parse(Path::new(FILE), &text).unwrap();
    let ingest = g.nodes().iter().find_map(|n| n.ingest.as_ref()).unwrap();
    assert_eq!(ingest.sensor_height_m, Some(0.4));
    let text = BASE.replace(
        "pace = \"realtime\"",
        "pace = \"realtime\"\nsensor_height_m = 40.0",
    );
    let errs = errors(&text);
    let e = find(
        &errs,
        |k| matches!(k, ErrorKind::SensorHeight { value } if *value == 40.0),
    );
    assert_at(
        &e,
        "ingest",
        "ingest.sensor_height_m",
        line_of(&text, "sensor_height_m = "),
    );
}

#[test]
fn poses_from_outside_are_named_and_bounded() {
    let with = |extra: &str| {
        BASE.replace(
            "pace = \"realtime\"",
            &format!("pace = \"realtime\"\n{extra}"),
        )
    };
    let g = parse(
        Path::new(FILE),
        &with("pose_service = \"pose\"\npose_max_age_ms = 150"),
    )
    .unwrap();
    let ingest = g.nodes().iter().find_map(|n| n.ingest.as_ref()).unwrap();
    assert_eq!(ingest.pose_service.as_deref(), Some("pose"));
    assert_eq!(ingest.pose_max_age_ms, Some(150));
    let g = parse(Path::new(FILE), BASE).unwrap();
    let ingest = g.nodes().iter().find_map(|n| n.ingest.as_ref()).unwrap();
    assert_eq!(
        (ingest.pose_service.as_deref(), ingest.pose_max_age_ms),
        (None, None)
    );

    let text = with("pose_service = \"\"");
    let e = find(&errors(&text), |k| matches!(k, ErrorKind::EmptyName));
    assert_at(
        &e,
        "ingest",
        "ingest.pose_service",
        line_of(&text, "pose_service = "),
    );
    let text = with("pose_service = \"pose\"\npose_max_age_ms = 0");
    let e = find(&errors(&text), |k| matches!(k, ErrorKind::Zero));
    assert_at(
        &e,
        "ingest",
        "ingest.pose_max_age_ms",
        line_of(&text, "pose_max_age_ms = "),
    );
    let text = with("pose_service = \"pose\"\npose_max_age_ms = 3600000");
    let e = find(&errors(&text), |k| matches!(k, ErrorKind::TooLarge { .. }));
    assert_at(
        &e,
        "ingest",
        "ingest.pose_max_age_ms",
        line_of(&text, "pose_max_age_ms = "),
    );
    let text = with("pose_max_age_ms = 100");
    let e = find(&errors(&text), |k| {
        matches!(k, ErrorKind::PoseAgeWithoutService)
    });
    assert_at(
        &e,
        "ingest",
        "ingest.pose_max_age_ms",
        line_of(&text, "pose_max_age_ms = "),
    );
}

#[test]
fn a_udp_source_needs_its_metadata_a_real_address_and_a_live_mode() {
    // a run graph with the live LiDAR: the metadata path is relative to the graph file
    let udp = |extra: &str| {
        BASE.replace("mode = \"replay\"", "mode = \"run\"")
            .replace("source = \"log\"", &format!("source = \"udp\"\n{extra}"))
    };
    let text = udp("udp_bind = \"0.0.0.0:7502\"\nsensor_metadata = \"sensor.json\"");
    let g = parse(Path::new("/etc/occ/onboard.toml"), &text).unwrap();
    let ingest = g.nodes().iter().find_map(|n| n.ingest.as_ref()).unwrap();
    assert_eq!(ingest.source, occ_graph::Source::Udp);
    assert_eq!(ingest.udp_bind, Some("0.0.0.0:7502".parse().unwrap()));
    assert_eq!(
        ingest.sensor_metadata.as_deref(),
        Some(Path::new("/etc/occ/sensor.json"))
    );

    let text = udp("udp_bind = \"0.0.0.0:7502\"");
    let e = find(&errors(&text), |k| {
        matches!(k, ErrorKind::MissingSensorMetadata)
    });
    // a missing field has no line of its own: the node is named
    assert_eq!(e.node.as_deref(), Some("ingest"), "{e}");
    assert_eq!(e.field.as_deref(), Some("ingest.sensor_metadata"), "{e}");
    assert!(e.to_string().contains("sensor_metadata = "), "{e}");
    let text = udp("udp_bind = \"sensor:7502\"\nsensor_metadata = \"s.json\"");
    let e = find(&errors(&text), |k| {
        matches!(k, ErrorKind::UdpAddress { .. })
    });
    assert_at(
        &e,
        "ingest",
        "ingest.udp_bind",
        line_of(&text, "udp_bind = "),
    );
    // a live sensor cannot feed a replay
    let text = BASE.replace(
        "source = \"log\"",
        "source = \"udp\"\nsensor_metadata = \"s.json\"",
    );
    let e = find(&errors(&text), |k| {
        matches!(k, ErrorKind::ModeMismatch { .. })
    });
    assert_at(&e, "ingest", "ingest.source", line_of(&text, "source = "));
}

#[test]
fn a_graph_file_cannot_name_a_program_to_run() {
    for bad in ["/bin/sh", "../../../bin/sh", "occ-forecaster", "my-ingest"] {
        let text = BASE.replacen(
            "kind = \"ingest\"",
            &format!("kind = \"ingest\"\nbinary = \"{bad}\""),
            1,
        );
        let errs = errors(&text);
        let e = find(
            &errs,
            |k| matches!(k, ErrorKind::BinaryNotAllowed { binary, default } if binary == bad && default == "occ-ingest"),
        );
        assert_at(&e, "ingest", "binary", line_of(&text, "binary = "));
    }
    // its own binary, written out, is fine
    let text = BASE.replacen(
        "kind = \"ingest\"",
        "kind = \"ingest\"\nbinary = \"occ-ingest\"",
        1,
    );
    assert!(parse(Path::new(FILE), &text).is_ok());
}

#[test]
fn malformed_pace() {
    for bad in ["x0", "2x", "x-1", "fast", "xinf", "x"] {
        let text = BASE.replace("pace = \"realtime\"", &format!("pace = \"{bad}\""));
        let errs = errors(&text);
        let e = find(
            &errs,
            |k| matches!(k, ErrorKind::Pace { pace } if pace == bad),
        );
        assert_at(&e, "ingest", "ingest.pace", line_of(&text, "pace = "));
    }
    assert_eq!(Pace::parse("x2.0"), Some(Pace::Factor(2.0)));
    assert_eq!(Pace::parse("x0.5"), Some(Pace::Factor(0.5)));
    let text = BASE.replace("pace = \"realtime\"", "pace = \"x4\"");
    let g = parse(Path::new(FILE), &text).unwrap();
    assert_eq!(
        g.node("ingest").unwrap().ingest.as_ref().unwrap().pace,
        Pace::Factor(4.0)
    );
}

#[test]
fn onnx_without_model() {
    let text = BASE.replace(
        "outputs = [{ service = \"forecast\", message = \"forecast\" }]",
        "outputs = [{ service = \"forecast\", message = \"forecast\" }]\n[node.forecaster]\nbackend = \"onnx\"",
    );
    let errs = errors(&text);
    let e = find(&errs, |k| matches!(k, ErrorKind::MissingModel));
    // No model key: the section is where it is reported.
    assert_at(
        &e,
        "forecaster",
        "forecaster.model",
        line_of(&text, "[node.forecaster]"),
    );
    let ok = text.replace(
        "backend = \"onnx\"",
        "backend = \"onnx\"\nmodel = \"m.onnx\"",
    );
    assert!(parse(Path::new(FILE), &ok).is_ok());
}

#[test]
fn section_on_the_wrong_kind() {
    let text = BASE.replace(
        "outputs = [{ service = \"plan\", message = \"plan\" }]",
        "outputs = [{ service = \"plan\", message = \"plan\" }]\n[node.forecaster]\nthreads = 2",
    );
    let errs = errors(&text);
    let e = find(&errs, |k| {
        matches!(
            k,
            ErrorKind::SectionForOtherKind {
                section: "forecaster",
                kind: NodeKind::Scorer
            }
        )
    });
    assert_eq!(e.node.as_deref(), Some("scorer"));
}

#[test]
fn an_inline_grid_runs_as_its_profile_or_is_refused() {
    let inline = |grid: &occ_geom::GridConfig| {
        BASE.replace("grid = \"cpu\"\n", "") + "\n[grid]\n" + &inline_grid(grid)
    };
    // the cpu profile's grid with another footprint: it runs as `cpu` (and its ego box)
    let mut moved = occ_geom::GridConfig::cpu();
    moved.ego_box.y_max_m = 2.6;
    let g = parse(Path::new(FILE), &inline(&moved)).unwrap();
    assert_eq!(g.grid_profile(), Some(occ_geom::Profile::Cpu));
    assert_eq!(g.grid().config().ego_box.y_max_m, 2.6);
    // a grid no profile has cannot reach the stages: refused
    let mut wider = occ_geom::GridConfig::cpu();
    wider.x_min_m = -40.0;
    wider.x_max_m = 40.0;
    let errs = errors(&inline(&wider));
    let e = find(&errs, |k| matches!(k, ErrorKind::InlineGrid));
    assert_eq!(e.field.as_deref(), Some("grid"));
}

#[test]
fn invalid_grid_names_its_field() {
    let grid = inline_grid(&occ_geom::GridConfig::cpu()).replace("cell_m = 0.4", "cell_m = 0.3");
    let text = BASE.replace("grid = \"cpu\"\n", "") + "\n[grid]\n" + &grid;
    let errs = errors(&text);
    let e = find(&errs, |k| {
        matches!(
            k,
            ErrorKind::Grid(occ_geom::GridError::NotWholeCells { field: "x", .. })
        )
    });
    assert_eq!(e.field.as_deref(), Some("grid.cell_m"));
    assert_eq!(
        e.location.map(|l| l.line),
        Some(line_of(&text, "cell_m = 0.3"))
    );

    let errs = errors(&BASE.replace("grid = \"cpu\"", "grid = \"gpu\""));
    let e = find(&errs, |k| {
        matches!(
            k,
            ErrorKind::Grid(occ_geom::GridError::UnknownProfile { .. })
        )
    });
    assert_eq!(e.field.as_deref(), Some("graph.grid"));

    // Missing grid keys and unknown grid keys are both reported.
    let text = BASE.replace("grid = \"cpu\"\n", "") + "\n[grid]\ncell_m = 0.4\ncell = 1\n";
    let errs = errors(&text);
    assert!(
        errs.iter().any(|e| e.field.as_deref() == Some("grid.cell")),
        "{errs}"
    );
    assert!(
        errs.iter().any(|e| matches!(e.kind, ErrorKind::Missing)
            && e.field.as_deref().is_some_and(|f| f.starts_with("grid."))),
        "{errs}"
    );
}

#[test]
fn mode_rules() {
    let errs = errors(
        &BASE
            .replace("mode = \"replay\"", "mode = \"profile\"")
            .replace("pace = \"realtime\"", "pace = \"x2.0\""),
    );
    let e = find(&errs, |k| {
        matches!(
            k,
            ErrorKind::ModeMismatch {
                mode: Mode::Profile,
                ..
            }
        )
    });
    assert_eq!(e.field.as_deref(), Some("ingest.pace"));

    let errs = errors(&BASE.replace("mode = \"replay\"", "mode = \"run\""));
    let e = find(&errs, |k| {
        matches!(
            k,
            ErrorKind::ModeMismatch {
                mode: Mode::Run,
                ..
            }
        )
    });
    assert_eq!(e.field.as_deref(), Some("ingest.source"));

    let errs = errors(&BASE.replace("mode = \"replay\"", "mode = \"fly\""));
    let e = find(
        &errs,
        |k| matches!(k, ErrorKind::UnknownMode { mode } if mode == "fly"),
    );
    assert_eq!(e.field.as_deref(), Some("graph.mode"));
}

#[test]
fn many_errors_at_once() {
    let text = BASE
        .replace(
            "kind = \"voxelizer\"",
            "kind = \"voxelizer\"\nheartbeat_ms = 0\ncolour = \"red\"",
        )
        .replace(
            "kind = \"scorer\"",
            "kind = \"scorer\"\nbogus = true\nstop_timeout_ms = 0",
        )
        .replace("pace = \"realtime\"", "pace = \"warp\"")
        .replace("budget_ms = 100", "budget_ms = 0");
    let errs = errors(&text);
    let shown = errs.to_string();
    assert_eq!(shown.lines().count(), errs.len());
    for (node, field) in [
        ("voxelizer", "heartbeat_ms"),
        ("voxelizer", "colour"),
        ("scorer", "bogus"),
        ("scorer", "stop_timeout_ms"),
        ("ingest", "ingest.pace"),
    ] {
        assert!(
            errs.iter()
                .any(|e| e.node.as_deref() == Some(node) && e.field.as_deref() == Some(field)),
            "no error for {node}.{field} in\n{shown}"
        );
    }
    assert!(
        errs.iter()
            .any(|e| e.chain.as_deref() == Some("sweep_to_plan")
                && e.field.as_deref() == Some("budget_ms")),
        "{shown}"
    );
    assert_eq!(errs.len(), 6, "{shown}");
    // In file order.
    let lines: Vec<usize> = errs
        .iter()
        .filter_map(|e| e.location.map(|l| l.line))
        .collect();
    assert!(lines.windows(2).all(|w| w[0] <= w[1]), "{shown}");
}

#[test]
fn display_format() {
    let text = BASE.replace(
        "kind = \"voxelizer\"",
        "kind = \"voxelizer\"\nheartbeat_ms = 0",
    );
    let errs = errors(&text);
    let line = line_of(&text, "heartbeat_ms = 0");
    assert_eq!(
        errs.to_string(),
        format!("{FILE}:{line}:1: node 'voxelizer': field 'heartbeat_ms': must be greater than 0")
    );
}

#[test]
fn edge_shapes_follow_the_grid() {
    let g = parse(Path::new(FILE), BASE).unwrap();
    let spec = |m| g.tensor_spec(m);
    assert_eq!(spec(MessageType::Sweep).shape, [131_072, 4]);
    assert_eq!(spec(MessageType::Sweep).bytes, 131_072 * 16);
    assert_eq!(spec(MessageType::BevInput).dtype, DType::U8);
    assert_eq!(spec(MessageType::BevInput).shape, [45, 256, 160]);
    assert_eq!(spec(MessageType::Forecast).shape, [2, 7, 256, 160]);
    assert_eq!(spec(MessageType::Forecast).bytes, 4 * 2 * 7 * 256 * 160);
    assert_eq!(spec(MessageType::Freespace).dtype, DType::I8);
    assert_eq!(spec(MessageType::Freespace).shape, [7, 256, 160]);
    assert_eq!(spec(MessageType::Plan).shape, [7, 3]);
    assert_eq!(spec(MessageType::Metrics).shape, [7, 4 + 25]);
    assert_eq!(spec(MessageType::GradOcc).shape, [7, 256, 160]);
    let services = g.services();
    let names: Vec<&str> = services.iter().map(|s| s.name.as_str()).collect();
    assert_eq!(names, ["bev_input", "forecast", "plan", "sweep"]);
    let sweep = g.service("sweep").unwrap();
    assert_eq!(sweep.producer, "ingest");
    assert_eq!(sweep.consumers, ["voxelizer", "scorer"]);

    let r = parse(
        Path::new(FILE),
        &BASE.replace("grid = \"cpu\"", "grid = \"reference\""),
    )
    .unwrap();
    assert_eq!(r.tensor_spec(MessageType::BevInput).shape, [540, 704, 400]);
    assert_eq!(
        r.tensor_spec(MessageType::Forecast).bytes,
        4 * 2 * 7 * 704 * 400
    );
}

#[test]
fn hash_is_stable_and_follows_the_grid_and_edges() {
    let a = parse(Path::new(FILE), BASE).unwrap();
    let b = parse(Path::new("elsewhere.toml"), BASE).unwrap();
    assert_eq!(a.graph_hash(), b.graph_hash());
    // Pinned: a change here means stages built before it cannot talk to stages built after.
    // Bump GRAPH_HASH_VERSION when that is intended.
    assert_eq!(a.graph_hash_hex(), format!("{:016x}", a.graph_hash()));
    assert!(a.canonical_contract().starts_with("occ.graph_hash.v1\n"));
    assert_eq!(
        a.graph_hash(),
        PINNED_BASE_HASH,
        "{}",
        a.canonical_contract()
    );

    // Things that do not change what is on the wire leave it alone.
    let c = parse(
        Path::new(FILE),
        &BASE.replace("name = \"t\"", "name = \"other\"").replace(
            "kind = \"voxelizer\"",
            "kind = \"voxelizer\"\nheartbeat_ms = 50",
        ),
    )
    .unwrap();
    assert_eq!(a.graph_hash(), c.graph_hash());

    // The grid changes it: a profile, or one field of an inline grid.
    let r = parse(
        Path::new(FILE),
        &BASE.replace("grid = \"cpu\"", "grid = \"reference\""),
    )
    .unwrap();
    assert_ne!(a.graph_hash(), r.graph_hash());
    let inline = |grid: occ_geom::GridConfig| {
        let text = BASE.replace("grid = \"cpu\"\n", "") + "\n[grid]\n" + &inline_grid(&grid);
        parse(Path::new(FILE), &text).unwrap()
    };
    assert_eq!(
        inline(occ_geom::GridConfig::cpu()).graph_hash(),
        a.graph_hash()
    );
    let mut moved = occ_geom::GridConfig::cpu();
    moved.ego_box.y_max_m = 2.6;
    assert_ne!(inline(moved).graph_hash(), a.graph_hash());
    // So do edges and max_points.
    let m = parse(
        Path::new(FILE),
        &BASE.replace("grid = \"cpu\"", "grid = \"cpu\"\nmax_points = 65536"),
    )
    .unwrap();
    assert_ne!(a.graph_hash(), m.graph_hash());
}

/// A grid config as the body of a `[grid]` table.
fn inline_grid(grid: &occ_geom::GridConfig) -> String {
    toml::to_string(grid)
        .unwrap_or_else(|e| panic!("{e}"))
        .replace("[ego_box]", "[grid.ego_box]")
}

// Moved when the cpu profile's ego box became the simulated car's (1.9 m wide).
const PINNED_BASE_HASH: u64 = 0xff46_ffc4_4034_226c;

#[test]
fn topological_order_puts_producers_first() {
    // Declared out of order: the scorer first, the ingest last.
    let text = r#"[graph]
name = "t"
mode = "replay"
[[node]]
name = "scorer"
kind = "scorer"
inputs = [{ service = "forecast", message = "forecast" }]
[[node]]
name = "forecaster"
kind = "forecaster"
inputs = [{ service = "bev_input", message = "bev_input" }]
outputs = [{ service = "forecast", message = "forecast" }]
[[node]]
name = "recorder"
kind = "recorder"
inputs = [{ service = "sweep", message = "sweep" }]
[[node]]
name = "voxelizer"
kind = "voxelizer"
inputs = [{ service = "sweep", message = "sweep" }]
outputs = [{ service = "bev_input", message = "bev_input" }]
[[node]]
name = "ingest"
kind = "ingest"
outputs = [{ service = "sweep", message = "sweep" }]
ingest = { source = "log" }
"#;
    let g = parse(Path::new(FILE), text).unwrap_or_else(|e| panic!("{e}"));
    let order: Vec<&str> = g
        .topological_order()
        .iter()
        .map(|n| n.name.as_str())
        .collect();
    assert_eq!(
        order,
        ["ingest", "recorder", "voxelizer", "forecaster", "scorer"]
    );
}

#[test]
fn mode_overlays_apply_and_locate_their_errors() {
    let text = BASE.to_string()
        + "\n[mode.eval.ingest]\ningest = { pace = \"lockstep\" }\nheartbeat_ms = 250\n\
           [mode.eval.forecaster]\nforecaster = { backend = \"onnx\" }\n";
    let g = parse(Path::new(FILE), &text).unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(g.overlay_modes(), [Mode::Eval]);
    // The file's own mode has no overlay: unchanged.
    assert_eq!(g.node("ingest").unwrap().heartbeat_ms, 100);
    // Eval: onnx without a model, reported at the overlay's line, under mode 'eval'.
    let errs = g.apply_mode(Mode::Eval).unwrap_err();
    let e = find(&errs, |k| matches!(k, ErrorKind::MissingModel));
    assert_eq!(e.mode, Some(Mode::Eval));
    assert_eq!(e.node.as_deref(), Some("forecaster"));
    assert!(
        e.to_string()
            .contains("mode 'eval': node 'forecaster': field 'forecaster.model'"),
        "{e}"
    );

    let fixed = text.replace(
        "backend = \"onnx\"",
        "backend = \"onnx\", model = \"m.onnx\"",
    );
    let g = parse(Path::new(FILE), &fixed).unwrap();
    let e = g.apply_mode(Mode::Eval).unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(e.mode(), Mode::Eval);
    let ing = e.node("ingest").unwrap();
    assert_eq!(ing.heartbeat_ms, 250);
    assert_eq!(ing.ingest.as_ref().unwrap().pace, Pace::Lockstep);
    // Untouched fields keep their values.
    assert_eq!(ing.ingest.as_ref().unwrap().source, Source::Log);
    assert_eq!(
        e.node("forecaster")
            .unwrap()
            .forecaster
            .as_ref()
            .unwrap()
            .backend,
        Backend::Onnx
    );
    // Overlays cannot change edges, so the hash is the same in every mode.
    assert_eq!(e.graph_hash(), g.graph_hash());

    // A mode with no overlay is checked as is: replay rules hold, profile needs pace realtime.
    assert!(g.apply_mode(Mode::Profile).is_ok());
    let errs = g.apply_mode(Mode::Train).unwrap_err();
    assert!(errs.iter().all(|e| e.mode == Some(Mode::Train)), "{errs}");
}

#[test]
fn overlay_structure_errors() {
    let text = BASE.to_string()
        + "\n[mode.fly.ingest]\nheartbeat_ms = 1\n[mode.eval.planner]\nheartbeat_ms = 1\n[mode.eval.ingest]\nname = \"x\"\n";
    let errs = errors(&text);
    find(
        &errs,
        |k| matches!(k, ErrorKind::UnknownMode { mode } if mode == "fly"),
    );
    let e = find(
        &errs,
        |k| matches!(k, ErrorKind::OverlayUnknownNode { node } if node == "planner"),
    );
    assert_eq!(
        e.location.map(|l| l.line),
        Some(line_of(&text, "[mode.eval.planner]"))
    );
    // Name, kind and edges cannot be overlaid.
    let e = find(
        &errs,
        |k| matches!(k, ErrorKind::Schema { message } if message.contains("unknown field `name`")),
    );
    assert_eq!(
        (e.mode, e.node.as_deref(), e.field.as_deref()),
        (Some(Mode::Eval), Some("ingest"), Some("name"))
    );
}

#[test]
fn check_reports_every_mode_with_overlays() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("g.toml");
    let text = BASE.to_string() + "\n[mode.profile.ingest]\ningest = { pace = \"x2.0\" }\n";
    std::fs::write(&path, &text).unwrap();
    assert!(load(&path).is_ok());
    let report = check(&path);
    assert!(!report.is_ok());
    assert_eq!(report.modes, [Mode::Replay, Mode::Profile]);
    assert_eq!(report.errors.len(), 1, "{report}");
    let e = &report.errors[0];
    assert_eq!(e.mode, Some(Mode::Profile));
    assert_eq!(e.location.map(|l| l.line), Some(line_of(&text, "x2.0")));
    assert!(report.to_string().starts_with(&path.display().to_string()));

    let missing = check(&dir.path().join("none.toml"));
    assert!(matches!(missing.errors[0].kind, ErrorKind::Read { .. }));
    assert!(load(&dir.path().join("none.toml")).is_err());
}

#[test]
fn restart_backoff_doubles_and_caps() {
    let g = parse(Path::new(FILE), BASE).unwrap();
    let r = g.node("ingest").unwrap().restart;
    assert_eq!(
        (0..8).map(|a| r.backoff_for_ms(a)).collect::<Vec<_>>(),
        [100, 200, 400, 800, 1600, 3200, 5000, 5000]
    );
    assert_eq!(r.backoff_for_ms(200), 5000);
}

fn deploy_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../../deploy")
}

#[test]
fn deploy_files_validate() {
    let mut seen = Vec::new();
    for entry in std::fs::read_dir(deploy_dir()).unwrap() {
        let path = entry.unwrap().path();
        if path.extension().is_some_and(|e| e == "toml") {
            let report = check(&path);
            assert!(report.is_ok(), "{report}");
            seen.push(path.file_stem().unwrap().to_string_lossy().into_owned());
        }
    }
    seen.sort();
    for name in ["onboard", "profile", "replay", "train"] {
        assert!(seen.iter().any(|s| s == name), "deploy/{name}.toml missing");
    }
    let load = |name: &str| {
        load(&deploy_dir().join(format!("{name}.toml"))).unwrap_or_else(|e| panic!("{e}"))
    };
    let onboard = load("onboard");
    assert_eq!(onboard.mode(), Mode::Run);
    assert_eq!(
        onboard
            .node("ingest")
            .unwrap()
            .ingest
            .as_ref()
            .unwrap()
            .source,
        Source::Sim
    );
    let replayed = onboard.apply_mode(Mode::Replay).unwrap();
    assert_eq!(
        replayed
            .node("ingest")
            .unwrap()
            .ingest
            .as_ref()
            .unwrap()
            .source,
        Source::Log
    );
    let profile = load("profile");
    assert_eq!(
        profile.chain_path("sweep_to_plan").unwrap(),
        ["ingest", "voxelizer", "forecaster", "scorer"]
    );
    assert_eq!(profile.chains()[0].budget_ms, 100);
    let train = load("train");
    assert_eq!(train.mode(), Mode::Train);
    assert!(
        train
            .services()
            .iter()
            .any(|s| s.message == MessageType::GradOcc && s.consumers == ["forecaster"])
    );
    assert_eq!(train.topological_order()[0].name, "ingest");
    let mut replay = load("replay");
    replay.set_ingest_log(PathBuf::from("drive.mcap"));
    assert_eq!(
        replay
            .node("ingest")
            .unwrap()
            .ingest
            .as_ref()
            .unwrap()
            .log
            .as_deref(),
        Some(Path::new("drive.mcap"))
    );
}

#[test]
fn a_broken_producer_does_not_make_its_consumers_orphans() {
    let text = BASE.replace("kind = \"voxelizer\"", "kind = \"voxeliser\"");
    let errs = errors(&text);
    assert_eq!(errs.len(), 1, "{errs}");
    assert!(matches!(errs.errors[0].kind, ErrorKind::UnknownKind { .. }));
}

#[test]
fn forecaster_variant_model_path_and_tool_overrides() {
    let text = BASE.replace(
        "outputs = [{ service = \"forecast\", message = \"forecast\" }]\n",
        "outputs = [{ service = \"forecast\", message = \"forecast\" }]\n[node.forecaster]\nbackend = \"onnx\"\nmodel = \"models/m.onnx\"\nvariant = \"ff\"\n",
    );
    let mut g = parse(Path::new("deploy/x.toml"), &text).unwrap();
    assert_eq!(g.forecaster_variant(), occ_graph::Variant::Ff);
    let f = g.node("forecaster").unwrap().forecaster.clone().unwrap();
    // a relative model path is relative to the graph file
    assert_eq!(f.model, Some(PathBuf::from("deploy/models/m.onnx")));
    g.set_forecaster_model(Backend::Persistence, None);
    g.set_forecaster_variant(occ_graph::Variant::Il);
    let f = g.node("forecaster").unwrap().forecaster.clone().unwrap();
    assert_eq!(
        (f.backend, f.model, f.variant),
        (Backend::Persistence, None, occ_graph::Variant::Il)
    );

    assert!(g.push_node_args(
        "forecaster",
        [
            "--out".to_string(),
            "a".to_string(),
            "--out=b".to_string(),
            "--keep".to_string()
        ]
    ));
    assert!(g.set_node_flag("forecaster", "--out", "c"));
    assert_eq!(g.node("forecaster").unwrap().args, ["--keep", "--out", "c"]);
    assert!(!g.set_node_flag("nobody", "--out", "c"));

    let bad = text.replace("variant = \"ff\"", "variant = \"raycast\"");
    let err = parse(Path::new(FILE), &bad).unwrap_err().to_string();
    assert!(
        err.contains("variant") && err.contains("forecaster"),
        "{err}"
    );
}

#[test]
fn the_graph_files_ego_box_replaces_the_profiles_and_is_checked() {
    let text = BASE.replace(
        "grid = \"cpu\"",
        "grid = \"cpu\"\nego_box = { x_min_m = -1.0, x_max_m = 1.0, y_min_m = -1.2, y_max_m = 3.6 }",
    );
    let g = parse(Path::new(FILE), &text).unwrap();
    let b = g.grid().config().ego_box;
    assert_eq!((b.x_min_m, b.y_max_m), (-1.0, 3.6));
    assert_eq!(g.grid_profile().map(|p| p.name()), Some("cpu"));
    // a different footprint is a different contract
    let plain = parse(Path::new(FILE), BASE).unwrap();
    assert_ne!(g.graph_hash(), plain.graph_hash());
    // a box that does not hold the sensor is refused, naming the field
    let bad = text.replace("x_min_m = -1.0", "x_min_m = 0.5");
    let err = parse(Path::new(FILE), &bad).unwrap_err().to_string();
    assert!(err.contains("graph.ego_box.x_min_m"), "{err}");
    let unknown = text.replace("y_max_m = 3.6", "y_max_m = 3.6, z_max_m = 2.0");
    assert!(parse(Path::new(FILE), &unknown).is_err());
}

#[test]
fn node_flags_are_read_in_both_spellings() {
    let text = BASE.replace(
        "name = \"forecaster\"\nkind = \"forecaster\"",
        "name = \"forecaster\"\nkind = \"forecaster\"\nargs = [\"--seed\", \"7\", \"--candidates=500\", \"--x\"]",
    );
    let g = parse(Path::new(FILE), &text).unwrap();
    let node = g.node("forecaster").unwrap();
    assert_eq!(node.flag_value("--seed"), Some("7"));
    assert_eq!(node.flag_value("--candidates"), Some("500"));
    assert_eq!(node.flag_value("--x"), None);
    assert_eq!(node.flag_value("--bank"), None);
}
