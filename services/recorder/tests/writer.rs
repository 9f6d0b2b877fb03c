//! The MCAP-writing core without shared memory: recordings written from synthetic tensors and
//! read back with the `mcap` crate.

#![allow(clippy::unwrap_used, clippy::expect_used)] // test helpers outside #[test] functions

use std::collections::BTreeMap;
use std::path::Path;

use foxglove::messages as fg;
use occ_geom::{Grid, GridConfig};
use occ_msg::{DType, FrameFlags, FrameHeader, TensorHeader};
use occ_recorder::{
    ForecastMetrics, GRAPH_METADATA, GraphRecord, METRICS_SUMMARY_METADATA, OCCUPANCY_ENCODING,
    PLAN_ENTITY_ID, PlanLatency, RecorderError, RecordingOptions, RecordingWriter, TOPIC_COST,
    TOPIC_FREESPACE, TOPIC_LATENCY, TOPIC_METRICS, TOPIC_OCCUPANCY, TOPIC_PLAN, TOPICS,
    occupancy_u8,
};
use prost::Message as _;

/// 8 x 12 cells of 0.5 m, 3 horizons: small and quick.
fn small_grid() -> Grid {
    Grid::new(GridConfig {
        x_min_m: -2.0,
        x_max_m: 2.0,
        y_min_m: -3.0,
        y_max_m: 3.0,
        cell_m: 0.5,
        horizons_ms: vec![0, 500, 1000],
        ..GridConfig::cpu()
    })
    .unwrap()
}

fn graph() -> GraphRecord {
    GraphRecord {
        file: "deploy/replay.toml".into(),
        text: "[graph]\nname = \"replay\"\n# the whole file\n".into(),
        hash: "abc123".into(),
    }
}

const T0_NS: i64 = 1_000_000_000;

fn frame(sweep: u64, flags: u32) -> FrameHeader {
    FrameHeader {
        sequence: sweep,
        sweep_id: sweep,
        sensor_time_ns: T0_NS + sweep as i64 * 100_000_000,
        ingest_mono_ns: 5_000 + sweep as i64,
        publish_mono_ns: 9_000_000 + sweep as i64,
        flags,
        reserved: 0,
    }
}

fn header(grid: &Grid, sweep: u64, flags: u32, dtype: DType, shape: &[usize]) -> TensorHeader {
    TensorHeader::new(frame(sweep, flags), dtype, shape, grid.grid_from_sensor()).unwrap()
}

/// Logit of horizon t at cell (row, col) of forecast `sweep`: distinct everywhere.
fn logit(sweep: u64, t: usize, row: usize, col: usize) -> f32 {
    (sweep as f32) * 0.1 + t as f32 - (row as f32) * 0.25 + (col as f32) * 0.125
}

fn forecast(grid: &Grid, sweep: u64) -> Vec<f32> {
    let [t_out, l, w] = grid.forecast_shape();
    let mut v = Vec::with_capacity(2 * t_out * l * w);
    for t in 0..t_out {
        for r in 0..l {
            for c in 0..w {
                v.push(logit(sweep, t, r, c));
            }
        }
    }
    for t in 0..t_out {
        for r in 0..l {
            for c in 0..w {
                v.push(100.0 * t as f32 + r as f32 + 0.5 * c as f32);
            }
        }
    }
    v
}

fn freespace(grid: &Grid, sweep: u64) -> Vec<i8> {
    let n = grid.horizons() * grid.cells();
    (0..n).map(|i| ((i as u64 + sweep) % 3) as i8 - 1).collect()
}

fn plan(grid: &Grid) -> Vec<f32> {
    (0..grid.horizons())
        .flat_map(|t| [0.1 * t as f32, 2.0 * t as f32, 0.05 * t as f32])
        .collect()
}

fn metrics(grid: &Grid, sweep: u64) -> Vec<f32> {
    (0..grid.horizons())
        .flat_map(|t| {
            let b = sweep as f32 + t as f32;
            let curve = (0..occ_graph::METRICS_F1_CURVE_POINTS).map(move |k| 0.01 * k as f32);
            [0.1 * b, 0.2 * b, 0.3 * b, 0.4 * b]
                .into_iter()
                .chain(curve)
        })
        .collect()
}

/// Forecasts 0..3, freespace and metrics for 0..2, plans 0..3, the summary; latency optional.
/// Default options: the cost grid of sweep 0 only.
fn write_recording(path: &Path, with_latency: bool) {
    let grid = small_grid();
    let [t_out, l, w] = grid.forecast_shape();
    let mut rec = RecordingWriter::new(path, &graph(), &grid, "lidar").unwrap();
    for s in 0..3 {
        let h = header(&grid, s, 0, DType::F32, &[2, t_out, l, w]);
        rec.write_forecast(&h, &forecast(&grid, s)).unwrap();
        let h = header(&grid, s, 0, DType::F32, &[t_out, 3]);
        rec.write_plan(&h, &plan(&grid)).unwrap();
        if with_latency {
            rec.write_latency(&PlanLatency {
                sweep_id: s,
                sensor_time_ns: h.frame.sensor_time_ns,
                sweep_to_plan_ms: 12.5 + s as f64,
                sweep_to_forecast_ms: 8.0,
            })
            .unwrap();
        }
        if s < 2 {
            let h = header(&grid, s, 0, DType::I8, &[t_out, l, w]);
            rec.write_freespace(&h, &freespace(&grid, s)).unwrap();
            let h = header(
                &grid,
                s,
                0,
                DType::F32,
                &[t_out, occ_graph::METRICS_VALUES_PER_HORIZON],
            );
            rec.write_metrics(&h, &metrics(&grid, s)).unwrap();
        }
    }
    let h = header(
        &grid,
        2,
        FrameFlags::END_OF_LOG,
        DType::F32,
        &[t_out, occ_graph::METRICS_VALUES_PER_HORIZON],
    );
    rec.write_metrics(&h, &metrics(&grid, 9)).unwrap();
    let counts = rec.finish().unwrap();
    assert_eq!(counts.forecasts, 3);
    assert_eq!(counts.occupancy, 3);
    assert_eq!(counts.cost, 1);
    assert_eq!(counts.freespace_received, 2);
    assert_eq!(counts.plans, 3);
    assert_eq!(counts.freespace, 2);
    assert_eq!(counts.metrics, 3);
    assert_eq!(counts.grid_pose_fallbacks, 0);
}

/// (topic, log_time, publish_time, data) of every message, in file order.
fn messages(bytes: &[u8]) -> Vec<(String, u64, u64, Vec<u8>)> {
    mcap::MessageStream::new(bytes)
        .unwrap()
        .map(|m| {
            let m = m.unwrap();
            (
                m.channel.topic.clone(),
                m.log_time,
                m.publish_time,
                m.data.into_owned(),
            )
        })
        .collect()
}

fn metadata(bytes: &[u8]) -> BTreeMap<String, BTreeMap<String, String>> {
    let summary = mcap::Summary::read(bytes).unwrap().unwrap();
    summary
        .metadata_indexes
        .iter()
        .map(|idx| {
            let m = mcap::read::metadata(bytes, idx).unwrap();
            (m.name, m.metadata)
        })
        .collect()
}

fn sigmoid(x: f32) -> f32 {
    1.0 / (1.0 + (-x).exp())
}

#[test]
fn a_recording_reads_back_with_its_topics_schemas_and_metadata() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("nested/folder/rec.mcap");
    write_recording(&path, true);
    let bytes = std::fs::read(&path).unwrap();
    let grid = small_grid();
    let [t_out, l, w] = grid.forecast_shape();

    // channels and schemas
    let summary = mcap::Summary::read(&bytes).unwrap().unwrap();
    let mut schemas: BTreeMap<String, (String, String, String)> = BTreeMap::new();
    for ch in summary.channels.values() {
        let schema = ch.schema.as_ref().unwrap();
        schemas.insert(
            ch.topic.clone(),
            (
                schema.name.clone(),
                schema.encoding.clone(),
                ch.message_encoding.clone(),
            ),
        );
    }
    let want = [
        (TOPIC_OCCUPANCY, "foxglove.Grid"),
        (TOPIC_COST, "foxglove.Grid"),
        (TOPIC_FREESPACE, "foxglove.Grid"),
        (TOPIC_PLAN, "foxglove.SceneUpdate"),
        (TOPIC_METRICS, "occ.ForecastMetrics"),
        (TOPIC_LATENCY, "occ.PlanLatency"),
    ];
    assert_eq!(schemas.len(), TOPICS.len());
    for (topic, schema) in want {
        let (name, encoding, message_encoding) = &schemas[topic];
        assert_eq!(name, schema, "{topic}");
        assert_eq!(encoding, "protobuf");
        assert_eq!(message_encoding, "protobuf");
    }
    // the metrics schema is a descriptor set a protobuf reader can use
    let metrics_schema = summary
        .channels
        .values()
        .find(|c| c.topic == TOPIC_METRICS)
        .and_then(|c| c.schema.clone())
        .unwrap();
    let set = prost_types::FileDescriptorSet::decode(metrics_schema.data.as_ref()).unwrap();
    let names: Vec<&str> = set.file[0].message_type.iter().map(|m| m.name()).collect();
    assert_eq!(names, ["HorizonMetrics", "ForecastMetrics"]);

    // message counts per topic, log time = publish time = sensor time
    let msgs = messages(&bytes);
    let count = |topic: &str| msgs.iter().filter(|m| m.0 == topic).count();
    assert_eq!(count(TOPIC_OCCUPANCY), 3);
    // --cost-every 10 by default: sweep 0 only
    assert_eq!(count(TOPIC_COST), 1);
    assert_eq!(count(TOPIC_FREESPACE), 2);
    assert_eq!(count(TOPIC_PLAN), 3);
    assert_eq!(count(TOPIC_METRICS), 3);
    assert_eq!(count(TOPIC_LATENCY), 3);
    for m in &msgs {
        assert_eq!(m.1, m.2);
        assert!((m.1 as i64 - T0_NS) % 100_000_000 == 0, "{}", m.1);
    }

    // metadata: the graph whole, the grid, and the critic's summary
    let meta = metadata(&bytes);
    let g = &meta[GRAPH_METADATA];
    assert_eq!(g["text"], graph().text);
    assert_eq!(g["file"], "deploy/replay.toml");
    assert_eq!(g["graph_hash"], "abc123");
    assert_eq!(g["profile"], "custom");
    assert_eq!(g["grid.length"], "12");
    assert_eq!(g["grid.width"], "8");
    assert_eq!(g["grid.horizons_ms"], "0,500,1000");
    assert_eq!(g["frame_id"], "lidar");
    assert_eq!(g["grids_every"], "1");
    assert_eq!(g["cost_every"], "10");
    assert_eq!(g["occupancy_encoding"], OCCUPANCY_ENCODING);
    let s = &meta[METRICS_SUMMARY_METADATA];
    assert_eq!(s["horizons_ms"], "0,500,1000");
    assert_eq!(s["sweep_id"], "2");
    assert_eq!(s["bce"].split(',').count(), 3);

    // one occupancy grid, decoded: uint8 fields, value / 255 the probability
    let (_, log_time, _, data) = msgs
        .iter()
        .filter(|m| m.0 == TOPIC_OCCUPANCY)
        .nth(1)
        .unwrap();
    assert_eq!(*log_time as i64, T0_NS + 100_000_000);
    let g = fg::Grid::decode(data.as_slice()).unwrap();
    assert_eq!(g.frame_id, "lidar");
    assert_eq!(g.column_count as usize, w);
    assert_eq!(g.cell_stride as usize, t_out);
    assert_eq!(g.row_stride as usize, w * t_out);
    assert_eq!(g.data.len(), l * w * t_out);
    let names: Vec<&str> = g.fields.iter().map(|f| f.name.as_str()).collect();
    assert_eq!(names, ["p_0.0s", "p_0.5s", "p_1.0s"]);
    assert!(
        g.fields
            .iter()
            .enumerate()
            .all(|(t, f)| f.offset as usize == t
                && f.r#type == fg::packed_element_field::NumericType::Uint8 as i32)
    );
    let cell = g.cell_size.unwrap();
    assert_eq!((cell.x, cell.y), (0.5, 0.5));
    let p = g.pose.unwrap().position.unwrap();
    assert!(
        (p.x + 2.0).abs() < 1e-5 && (p.y + 3.0).abs() < 1e-5,
        "{p:?}"
    );
    let ts = g.timestamp.unwrap();
    assert_eq!(ts.sec(), 1);
    assert_eq!(ts.nsec(), 100_000_000);
    for t in 0..t_out {
        for r in 0..l {
            for c in 0..w {
                let x = logit(1, t, r, c);
                let v = g.data[r * g.row_stride as usize + c * g.cell_stride as usize + t];
                assert_eq!(v, occupancy_u8(x), "({t},{r},{c})");
                let p = f32::from(v) / 255.0;
                assert!(
                    (p - sigmoid(x)).abs() <= 0.5 / 255.0 + 1e-6,
                    "({t},{r},{c}) {p}"
                );
            }
        }
    }

    // the cost grid holds the raw second channel, float32
    let (_, log_time, _, data) = msgs.iter().find(|m| m.0 == TOPIC_COST).unwrap();
    assert_eq!(*log_time as i64, T0_NS);
    let g = fg::Grid::decode(data.as_slice()).unwrap();
    assert_eq!(g.fields[2].name, "cost_1.0s");
    assert_eq!(
        g.fields[2].r#type,
        fg::packed_element_field::NumericType::Float32 as i32
    );
    assert_eq!(g.cell_stride as usize, t_out * 4);
    assert_eq!(g.row_stride as usize, w * t_out * 4);
    assert_eq!(g.data.len(), l * w * t_out * 4);
    let at = 4 * g.row_stride as usize + 6 * g.cell_stride as usize + 2 * 4;
    let v = f32::from_le_bytes(g.data[at..at + 4].try_into().unwrap());
    assert_eq!(v, 200.0 + 4.0 + 3.0);

    // freespace: int8 fields
    let (_, _, _, data) = msgs.iter().find(|m| m.0 == TOPIC_FREESPACE).unwrap();
    let g = fg::Grid::decode(data.as_slice()).unwrap();
    assert_eq!(g.cell_stride as usize, t_out);
    assert_eq!(g.data.len(), l * w * t_out);
    assert_eq!(g.fields[0].name, "freespace_0.0s");
    assert_eq!(
        g.fields[0].r#type,
        fg::packed_element_field::NumericType::Int8 as i32
    );
    let fs = freespace(&grid, 0);
    let (t, r, c) = (1, 2, 3);
    let v = g.data[r * g.row_stride as usize + c * g.cell_stride as usize + t] as i8;
    assert_eq!(v, fs[t * grid.cells() + r * w + c]);

    // one plan, decoded
    let (_, _, _, data) = msgs.iter().find(|m| m.0 == TOPIC_PLAN).unwrap();
    let update = fg::SceneUpdate::decode(data.as_slice()).unwrap();
    assert_eq!(update.entities.len(), 1);
    let e = &update.entities[0];
    assert_eq!(e.id, PLAN_ENTITY_ID);
    assert_eq!(e.frame_id, "lidar");
    assert_eq!(e.lines.len(), 1);
    let line = &e.lines[0];
    assert_eq!(line.r#type, fg::line_primitive::Type::LineStrip as i32);
    assert_eq!(line.points.len(), t_out);
    assert!((line.points[2].y - 4.0).abs() < 1e-6);
    assert_eq!(e.arrows.len(), t_out);
    // heading 0 faces +y: the arrow's +x is turned by 90 degrees
    let q = e.arrows[0].pose.unwrap().orientation.unwrap();
    assert!((2.0 * q.z.atan2(q.w) - std::f64::consts::FRAC_PI_2).abs() < 1e-9);

    // metrics: per horizon rows, and the summary
    let decoded: Vec<ForecastMetrics> = msgs
        .iter()
        .filter(|m| m.0 == TOPIC_METRICS)
        .map(|m| ForecastMetrics::decode(m.3.as_slice()).unwrap())
        .collect();
    assert_eq!(decoded.iter().filter(|m| m.summary).count(), 1);
    let first = &decoded[0];
    assert_eq!(first.horizons.len(), t_out);
    assert_eq!(first.horizons[1].horizon_ms, 500);
    assert!((first.horizons[1].f1 - 0.2).abs() < 1e-6);
    assert!((first.horizons[1].abs_rel - 0.4).abs() < 1e-6);
    let latency = msgs.iter().find(|m| m.0 == TOPIC_LATENCY).unwrap();
    let l0 = PlanLatency::decode(latency.3.as_slice()).unwrap();
    assert_eq!(l0.sweep_to_plan_ms, 12.5);
}

#[test]
fn two_writers_fed_the_same_inputs_write_the_same_bytes() {
    let dir = tempfile::tempdir().unwrap();
    let (a, b) = (dir.path().join("a.mcap"), dir.path().join("b.mcap"));
    write_recording(&a, false);
    write_recording(&b, false);
    let (a, b) = (std::fs::read(a).unwrap(), std::fs::read(b).unwrap());
    assert!(
        a == b,
        "recordings differ ({} and {} bytes)",
        a.len(),
        b.len()
    );
    // with latency, only /occ/latency is added
    let c = dir.path().join("c.mcap");
    write_recording(&c, true);
    let c = std::fs::read(c).unwrap();
    let without = |bytes: &[u8]| -> Vec<_> {
        messages(bytes)
            .into_iter()
            .filter(|m| m.0 != TOPIC_LATENCY)
            .collect()
    };
    assert_eq!(without(&a), without(&c));
}

#[test]
fn grids_are_kept_every_n_sweeps_by_sweep_id() {
    let dir = tempfile::tempdir().unwrap();
    let grid = small_grid();
    let [t_out, l, w] = grid.forecast_shape();
    // (grids_every, cost_every) -> sweeps with (occupancy and freespace, cost) over sweeps 1..=9
    type Case = ((u64, u64), (&'static [u64], &'static [u64]));
    let cases: [Case; 4] = [
        ((3, 2), (&[3, 6, 9], &[2, 4, 6, 8])),
        (
            (1, 1),
            (&[1, 2, 3, 4, 5, 6, 7, 8, 9], &[1, 2, 3, 4, 5, 6, 7, 8, 9]),
        ),
        ((0, 4), (&[], &[4, 8])),
        ((5, 0), (&[5], &[])),
    ];
    for ((grids_every, cost_every), (want_grids, want_cost)) in cases {
        let options = RecordingOptions {
            grids_every,
            cost_every,
            ..RecordingOptions::DEFAULT
        };
        let path = dir
            .path()
            .join(format!("every_{grids_every}_{cost_every}.mcap"));
        let mut rec =
            RecordingWriter::with_options(&path, &graph(), &grid, "lidar", options).unwrap();
        assert_eq!(rec.options(), options);
        for s in 1..=9 {
            let h = header(&grid, s, 0, DType::F32, &[2, t_out, l, w]);
            rec.write_forecast(&h, &forecast(&grid, s)).unwrap();
            let h = header(&grid, s, 0, DType::I8, &[t_out, l, w]);
            rec.write_freespace(&h, &freespace(&grid, s)).unwrap();
            let h = header(&grid, s, 0, DType::F32, &[t_out, 3]);
            rec.write_plan(&h, &plan(&grid)).unwrap();
            let h = header(
                &grid,
                s,
                0,
                DType::F32,
                &[t_out, occ_graph::METRICS_VALUES_PER_HORIZON],
            );
            rec.write_metrics(&h, &metrics(&grid, s)).unwrap();
        }
        // a bad forecast is still refused on a sweep whose grids are not kept
        let h = header(&grid, 7, 0, DType::F32, &[2, t_out, l, w]);
        assert!(
            rec.write_forecast(&h, &[0.0; 3])
                .unwrap_err()
                .is_bad_input()
        );
        let counts = rec.finish().unwrap();
        assert_eq!(counts.forecasts, 9);
        assert_eq!(counts.freespace_received, 9);
        assert_eq!(counts.occupancy, want_grids.len() as u64);
        assert_eq!(counts.freespace, want_grids.len() as u64);
        assert_eq!(counts.cost, want_cost.len() as u64);
        let bytes = std::fs::read(&path).unwrap();
        let msgs = messages(&bytes);
        let sweeps = |topic: &str| -> Vec<u64> {
            msgs.iter()
                .filter(|m| m.0 == topic)
                .map(|m| (m.1 - T0_NS as u64) / 100_000_000)
                .collect()
        };
        assert_eq!(sweeps(TOPIC_OCCUPANCY), want_grids, "{options:?}");
        assert_eq!(sweeps(TOPIC_FREESPACE), want_grids, "{options:?}");
        assert_eq!(sweeps(TOPIC_COST), want_cost, "{options:?}");
        // plans and metrics are always written
        assert_eq!(sweeps(TOPIC_PLAN), (1..=9).collect::<Vec<_>>());
        assert_eq!(sweeps(TOPIC_METRICS), (1..=9).collect::<Vec<_>>());
        let g = &metadata(&bytes)[GRAPH_METADATA];
        assert_eq!(g["grids_every"], grids_every.to_string());
        assert_eq!(g["cost_every"], cost_every.to_string());
    }
}

#[test]
fn bad_inputs_are_refused_and_the_recording_stays_valid() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("bad.mcap");
    let grid = small_grid();
    let [t_out, l, w] = grid.forecast_shape();
    let mut rec = RecordingWriter::new(&path, &graph(), &grid, "lidar").unwrap();
    // a forecast of another grid
    let h = header(&grid, 0, 0, DType::F32, &[2, t_out, l + 1, w]);
    let e = rec
        .write_forecast(&h, &vec![0.0; 2 * t_out * (l + 1) * w])
        .unwrap_err();
    assert!(e.is_bad_input(), "{e}");
    assert!(e.to_string().contains(TOPIC_OCCUPANCY), "{e}");
    // a short payload
    let h = header(&grid, 1, 0, DType::F32, &[2, t_out, l, w]);
    let e = rec.write_forecast(&h, &[0.0; 10]).unwrap_err();
    assert!(e.is_bad_input(), "{e}");
    // a negative sensor time
    let mut h = header(&grid, 2, 0, DType::F32, &[t_out, 3]);
    h.frame.sensor_time_ns = -5;
    assert!(rec.write_plan(&h, &plan(&grid)).unwrap_err().is_bad_input());
    // a non-finite waypoint
    let h = header(&grid, 3, 0, DType::F32, &[t_out, 3]);
    let mut p = plan(&grid);
    p[4] = f32::NAN;
    assert!(rec.write_plan(&h, &p).unwrap_err().is_bad_input());
    // an unusable grid_from_sensor falls back to the recorder's grid
    let mut h = header(&grid, 4, 0, DType::I8, &[t_out, l, w]);
    h.grid_from_sensor = [0.0; 12];
    rec.write_freespace(&h, &freespace(&grid, 4)).unwrap();
    let counts = rec.finish().unwrap();
    assert_eq!(counts.forecasts, 0);
    assert_eq!(counts.occupancy, 0);
    assert_eq!(counts.plans, 0);
    assert_eq!(counts.freespace, 1);
    assert_eq!(counts.grid_pose_fallbacks, 1);
    let bytes = std::fs::read(&path).unwrap();
    let msgs = messages(&bytes);
    assert_eq!(msgs.len(), 1);
    let g = fg::Grid::decode(msgs[0].3.as_slice()).unwrap();
    let p = g.pose.unwrap().position.unwrap();
    assert!(
        (p.x + 2.0).abs() < 1e-5 && (p.y + 3.0).abs() < 1e-5,
        "{p:?}"
    );
}

#[test]
fn a_recording_that_cannot_be_written_names_its_path() {
    let dir = tempfile::tempdir().unwrap();
    let blocker = dir.path().join("a_file");
    std::fs::write(&blocker, b"x").unwrap();
    let path = blocker.join("rec.mcap");
    let e = RecordingWriter::new(&path, &graph(), &small_grid(), "lidar").unwrap_err();
    assert!(matches!(e, RecorderError::Create { .. }), "{e}");
    assert!(e.to_string().contains(&path.display().to_string()), "{e}");

    // a full disk: the error of the write or of the finish names the file
    let full = Path::new("/dev/full");
    if !full.exists() {
        return;
    }
    let grid = small_grid();
    let [t_out, l, w] = grid.forecast_shape();
    let err = match RecordingWriter::new(full, &graph(), &grid, "lidar") {
        Err(e) => e,
        Ok(mut rec) => {
            let h = header(&grid, 0, 0, DType::F32, &[2, t_out, l, w]);
            let mut failed = None;
            for _ in 0..4 {
                if let Err(e) = rec.write_forecast(&h, &forecast(&grid, 0)) {
                    failed = Some(e);
                    break;
                }
            }
            match failed {
                Some(e) => e,
                None => rec.finish().unwrap_err(),
            }
        }
    };
    assert!(!err.is_bad_input());
    assert!(err.to_string().contains("/dev/full"), "{err}");
}
