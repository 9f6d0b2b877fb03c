//! Recorder, report and plot tests.
#![allow(clippy::unwrap_used, clippy::expect_used)] // test helpers outside #[test] functions

use occ_msg::FrameHeader;
use occ_telemetry::plot::{render_png, render_svg, write_plot};
use occ_telemetry::{
    ChainOrigin, ChainSpec, LatencyRecorder, LatencyReport, RecorderConfig, Stamp, TelemetryError,
};

const MS: i64 = 1_000_000;

fn header(sequence: u64, sweep_id: u64) -> FrameHeader {
    FrameHeader {
        sequence,
        sweep_id,
        sensor_time_ns: sweep_id as i64 * 100 * MS,
        ingest_mono_ns: 1_000 * MS + sweep_id as i64 * 100 * MS,
        publish_mono_ns: 0,
        flags: 0,
        reserved: 0,
    }
}

fn stamp<'a>(
    stage: &'a str,
    input: Option<&'a str>,
    header: FrameHeader,
    received_mono_ns: i64,
    done_mono_ns: i64,
) -> Stamp<'a> {
    Stamp {
        stage,
        input,
        header,
        received_mono_ns,
        done_mono_ns,
    }
}

fn recorder(budget_ms: u64) -> LatencyRecorder {
    LatencyRecorder::new(
        vec![ChainSpec::new(
            "sweep_to_plan",
            "ingest",
            "scorer",
            budget_ms,
        )],
        RecorderConfig::default(),
    )
    .unwrap()
}

/// Ingest -> voxelizer -> scorer for `sweep`, with the scorer done `latency_ms` after ingest.
fn pipeline(
    sweep: u64,
    latency_ms: i64,
) -> Vec<(&'static str, Option<&'static str>, FrameHeader, i64, i64)> {
    let h = header(sweep, sweep);
    let t0 = h.ingest_mono_ns;
    vec![
        ("ingest", None, h, t0 - 2 * MS, t0),
        ("voxelizer", Some("sweeps"), h, t0 + MS, t0 + 5 * MS),
        (
            "scorer",
            Some("grids"),
            h,
            t0 + 6 * MS,
            t0 + latency_ms * MS,
        ),
    ]
}

#[test]
fn chains_rebuilt_from_out_of_order_stamps() {
    let latencies = [30, 10, 50, 20, 40];
    let mut all = Vec::new();
    for (sweep, &lat) in latencies.iter().enumerate() {
        all.extend(pipeline(sweep as u64, lat));
    }
    // Deterministic shuffle across stages and sweeps, ends before starts.
    all.reverse();
    all.swap(0, 7);
    all.swap(3, 11);
    let mut rec = recorder(100);
    // Feed the voxelizer and scorer stamps in per-stage order but with the stages interleaved
    // backwards, and ingest last.
    let mut by_stage: Vec<_> = all.iter().filter(|s| s.0 != "ingest").copied().collect();
    by_stage.sort_by_key(|s| (std::cmp::Reverse(s.0), s.2.sweep_id));
    for (stage, input, h, r, d) in by_stage {
        rec.record(&stamp(stage, input, h, r, d));
    }
    for (stage, input, h, r, d) in all.iter().filter(|s| s.0 == "ingest") {
        rec.record(&stamp(stage, *input, *h, *r, *d));
    }
    let report = rec.report_final();
    let chain = &report.chains[0];
    assert_eq!(chain.samples, 5);
    assert_eq!(chain.drops, 0);
    assert_eq!(chain.misses, 0);
    assert_eq!(chain.p50_ms, Some(30.0));
    assert_eq!(chain.p99_ms, Some(50.0));
    assert_eq!(chain.max_ms, Some(50.0));
    assert_eq!(chain.mean_ms, Some(30.0));
    // Series are by sweep time whatever the arrival order.
    let series = rec.series();
    let lat: Vec<f64> = series.chains[0]
        .points
        .iter()
        .map(|p| p.latency_ms)
        .collect();
    assert_eq!(lat, vec![30.0, 10.0, 50.0, 20.0, 40.0]);
    assert_eq!(series.chains[0].points[1].t_s, 0.1);
}

#[test]
fn fully_shuffled_stamps_give_the_same_chain() {
    let mut all = Vec::new();
    for sweep in 0..20u64 {
        all.extend(pipeline(sweep, 10 + sweep as i64));
    }
    let mut in_order = recorder(100);
    for (stage, input, h, r, d) in &all {
        in_order.record(&stamp(stage, *input, *h, *r, *d));
    }
    // A fixed permutation (multiplicative stride, coprime with the length).
    let n = all.len();
    let mut shuffled = recorder(100);
    for i in 0..n {
        let (stage, input, h, r, d) = all[(i * 7) % n];
        shuffled.record(&stamp(stage, input, h, r, d));
    }
    assert_eq!(
        in_order.report_final().chains,
        shuffled.report_final().chains
    );
}

#[test]
fn sweeps_that_never_reach_the_end_are_drops() {
    let mut rec = recorder(100);
    for sweep in 0..4u64 {
        let stamps = pipeline(sweep, 20);
        // Sweeps 1 and 3 die in the voxelizer.
        let keep = if sweep % 2 == 1 { 2 } else { 3 };
        for (stage, input, h, r, d) in stamps.into_iter().take(keep) {
            rec.record(&stamp(stage, input, h, r, d));
        }
    }
    let report = rec.report_final();
    assert_eq!(report.chains[0].samples, 2);
    assert_eq!(report.chains[0].drops, 2);
    assert_eq!(rec.series().chains[0].drops_t_s, vec![0.1, 0.3]);

    // Mid-run: sweep 3 (ingest at 1300 ms) is still within the 1 s timeout at 1500 ms,
    // sweep 1 (1100 ms) too; at 2200 ms only sweep 3 is, at 2400 ms neither is.
    let at = |now_ms: i64| {
        let c = rec.report_at(now_ms * MS).chains[0].clone();
        (c.drops, c.pending)
    };
    assert_eq!(at(1_500), (0, 2));
    assert_eq!(at(2_200), (1, 1));
    assert_eq!(at(2_400), (2, 0));
}

#[test]
fn latency_over_budget_is_a_miss() {
    let mut rec = recorder(25);
    for (sweep, lat) in [(0u64, 10), (1, 25), (2, 26), (3, 90)] {
        for (stage, input, h, r, d) in pipeline(sweep, lat) {
            rec.record(&stamp(stage, input, h, r, d));
        }
    }
    let chain = &rec.report_final().chains[0];
    // Exactly on budget is not a miss.
    assert_eq!(chain.misses, 2);
    assert_eq!(chain.samples, 4);
    assert_eq!(chain.max_ms, Some(90.0));
}

#[test]
fn chain_origins() {
    let chains = vec![ChainSpec::new("vox_to_plan", "voxelizer", "scorer", 100)];
    let mut from_received = LatencyRecorder::new(
        chains.clone(),
        RecorderConfig {
            origin: ChainOrigin::FromReceived,
            ..RecorderConfig::default()
        },
    )
    .unwrap();
    let mut from_done = LatencyRecorder::new(
        chains.clone(),
        RecorderConfig {
            origin: ChainOrigin::FromDone,
            ..RecorderConfig::default()
        },
    )
    .unwrap();
    let mut ingest = LatencyRecorder::new(chains, RecorderConfig::default()).unwrap();
    for (stage, input, h, r, d) in pipeline(0, 30) {
        for rec in [&mut from_received, &mut from_done, &mut ingest] {
            rec.record(&stamp(stage, input, h, r, d));
        }
    }
    // Voxelizer received at t0 + 1 ms and finished at t0 + 5 ms; scorer done at t0 + 30 ms.
    assert_eq!(from_received.report_final().chains[0].p50_ms, Some(29.0));
    assert_eq!(from_done.report_final().chains[0].p50_ms, Some(25.0));
    assert_eq!(ingest.report_final().chains[0].p50_ms, Some(30.0));
}

#[test]
fn stage_drops_from_sequence_gaps_per_input() {
    let mut rec = recorder(100);
    // Input "a": 0 1 2 5 6 -> 2 drops; input "b": 10 11 14 -> 2 drops; then "a" restarts
    // at 0 (publisher restart: no drops) and goes 0 2 -> 1 drop.
    let feed = [
        ("a", 0),
        ("b", 10),
        ("a", 1),
        ("a", 2),
        ("b", 11),
        ("a", 5),
        ("a", 6),
        ("b", 14),
        ("a", 0),
        ("a", 2),
    ];
    for (i, (input, seq)) in feed.iter().enumerate() {
        let t = i as i64 * 10 * MS;
        rec.record(&stamp(
            "fuse",
            Some(input),
            header(*seq, i as u64),
            t,
            t + (i as i64 + 1) * MS,
        ));
    }
    // A source has no input: its sequence is not checked.
    rec.record(&stamp("ingest", None, header(0, 0), 0, MS));
    rec.record(&stamp("ingest", None, header(9, 1), 0, MS));
    rec.set_restarts("fuse", 1);
    rec.declare_stage("idle");
    let report = rec.report_final();
    let fuse = &report.stages[0];
    assert_eq!(fuse.name, "fuse");
    assert_eq!(fuse.drops, 5);
    assert_eq!(fuse.restarts, 1);
    assert_eq!(fuse.samples, 10);
    // Processing times 1..=10 ms: nearest-rank p50 = 5, p99 = 10.
    assert_eq!(fuse.p50_ms, Some(5.0));
    assert_eq!(fuse.p99_ms, Some(10.0));
    assert_eq!(fuse.mean_ms, Some(5.5));
    assert_eq!(report.stages[1].drops, 0);
    let idle = &report.stages[2];
    assert_eq!(
        (idle.name.as_str(), idle.samples, idle.p50_ms),
        ("idle", 0, None)
    );
}

#[test]
fn a_stages_own_count_shows_the_gaps_of_inputs_the_stamps_do_not_name() {
    let mut rec = recorder(100);
    // the primary input's stamps: 0 1 3 -> 1 drop
    for (i, seq) in [0u64, 1, 3].into_iter().enumerate() {
        let t = i as i64 * 10 * MS;
        rec.record(&stamp(
            "sink",
            Some("forecast"),
            header(seq, i as u64),
            t,
            t + MS,
        ));
    }
    rec.record(&stamp("other", Some("forecast"), header(0, 0), 0, MS));
    rec.record(&stamp("other", Some("forecast"), header(4, 1), 0, MS));
    // the sink's status counts 3 over every input (a metrics message lost as well)
    rec.set_status_drops("sink", 3);
    // a restarted process counts from zero: the stamps' 3 gaps stay
    rec.set_status_drops("other", 0);
    let report = rec.report_final();
    let drops = |name: &str| {
        report
            .stages
            .iter()
            .find(|s| s.name == name)
            .map(|s| s.drops)
    };
    assert_eq!(drops("sink"), Some(3));
    assert_eq!(drops("other"), Some(3));
}

#[test]
fn invalid_configuration_is_rejected() {
    let dup = LatencyRecorder::new(
        vec![
            ChainSpec::new("c", "a", "b", 1),
            ChainSpec::new("c", "a", "b", 2),
        ],
        RecorderConfig::default(),
    );
    assert!(matches!(dup, Err(TelemetryError::DuplicateChain { name }) if name == "c"));
    let empty = LatencyRecorder::new(
        vec![ChainSpec::new("c", "", "b", 1)],
        RecorderConfig::default(),
    );
    assert!(matches!(
        empty,
        Err(TelemetryError::EmptyChainField { field: "from", .. })
    ));
    let timeout = LatencyRecorder::new(
        vec![],
        RecorderConfig {
            chain_timeout_ns: 0,
            ..RecorderConfig::default()
        },
    );
    assert!(matches!(
        timeout,
        Err(TelemetryError::InvalidTimeout { timeout_ns: 0 })
    ));
}

fn keys(value: &serde_json::Value) -> Vec<String> {
    let mut k: Vec<String> = value.as_object().unwrap().keys().cloned().collect();
    k.sort();
    k
}

#[test]
fn json_has_exactly_the_contract_keys_plus_documented_extras() {
    let mut rec = recorder(100);
    for (stage, input, h, r, d) in pipeline(0, 30) {
        rec.record(&stamp(stage, input, h, r, d));
    }
    let json: serde_json::Value =
        serde_json::from_str(&rec.report_final().to_json_pretty().unwrap()).unwrap();
    assert_eq!(keys(&json), vec!["chains", "stages"]);
    let chain = &json["chains"][0];
    let mut expected_chain = vec![
        // contract
        "name",
        "p50_ms",
        "p99_ms",
        "max_ms",
        "misses",
        "drops",
        // extras
        "from",
        "to",
        "budget_ms",
        "samples",
        "mean_ms",
        "pending",
    ];
    expected_chain.sort_unstable();
    assert_eq!(keys(chain), expected_chain);
    assert_eq!(chain["name"], "sweep_to_plan");
    assert_eq!(chain["p50_ms"], 30.0);
    assert_eq!(chain["misses"], 0);
    let stage = &json["stages"][0];
    let mut expected_stage = vec![
        // contract
        "name",
        "p50_ms",
        "p99_ms",
        "drops",
        "restarts", // extras
        "max_ms",
        "samples",
        "mean_ms",
        "handoff_p50_ms",
        "handoff_p99_ms",
        "discarded",
    ];
    expected_stage.sort_unstable();
    assert_eq!(keys(stage), expected_stage);
    assert_eq!(
        json["stages"]
            .as_array()
            .unwrap()
            .iter()
            .map(|s| s["name"].as_str().unwrap())
            .collect::<Vec<_>>(),
        vec!["ingest", "voxelizer", "scorer"]
    );
    // Round trip.
    let back: LatencyReport = serde_json::from_value(json).unwrap();
    assert_eq!(back, rec.report_final());
}

#[test]
fn empty_input_gives_an_empty_valid_report_with_nulls() {
    let rec = recorder(100);
    let report = rec.report_final();
    let text = report.to_json_pretty().unwrap();
    assert!(!text.contains("NaN"));
    let json: serde_json::Value = serde_json::from_str(&text).unwrap();
    let chain = &json["chains"][0];
    for key in ["p50_ms", "p99_ms", "max_ms", "mean_ms"] {
        assert!(chain[key].is_null(), "{key}");
    }
    assert_eq!(chain["samples"], 0);
    assert_eq!(chain["drops"], 0);
    assert_eq!(json["stages"].as_array().unwrap().len(), 0);

    let none = LatencyRecorder::new(vec![], RecorderConfig::default())
        .unwrap()
        .report_final();
    assert_eq!(
        none.to_json_pretty().unwrap(),
        "{\n  \"chains\": [],\n  \"stages\": []\n}"
    );
    // The table still prints its headers; the plot still renders.
    let table = report.to_string();
    assert!(table.contains("chain") && table.contains("stage") && table.contains(" -"));
    let svg = render_svg(&rec.series(), 800, 400).unwrap();
    assert_balanced_xml(&svg);
    assert!(svg.contains("no data"));
    decode_png(&render_png(&rec.series(), 800, 400).unwrap(), 800, 400);
}

#[test]
fn table_columns_are_aligned() {
    let mut rec = LatencyRecorder::new(
        vec![
            ChainSpec::new("sweep_to_plan", "ingest", "scorer", 100),
            ChainSpec::new("s", "ingest", "voxelizer", 5),
        ],
        RecorderConfig::default(),
    )
    .unwrap();
    for sweep in 0..3 {
        for (stage, input, h, r, d) in pipeline(sweep, 30 + sweep as i64 * 100) {
            rec.record(&stamp(stage, input, h, r, d));
        }
    }
    let table = rec.report_final().to_string();
    let blocks: Vec<&str> = table.split("\n\n").collect();
    assert_eq!(blocks.len(), 2);
    for block in blocks {
        let lines: Vec<&str> = block.lines().collect();
        assert!(lines.len() >= 3, "{table}");
        let width = lines[0].len();
        assert!(lines.iter().all(|l| l.len() == width), "{table}");
    }
    assert!(table.contains("sweep_to_plan"));
}

/// Checks that every `<tag ...>` is closed in order (self-closing tags included), with an XML
/// declaration first and nothing after the root element.
fn assert_balanced_xml(text: &str) {
    assert!(text.starts_with("<?xml"));
    let mut stack: Vec<String> = Vec::new();
    let mut rest = text;
    let mut roots = 0;
    while let Some(start) = rest.find('<') {
        let end = rest[start..].find('>').expect("unterminated tag") + start;
        let tag = &rest[start + 1..end];
        assert!(!tag.contains('<'), "nested '<' in {tag}");
        if tag.starts_with('?') {
            assert!(tag.ends_with('?'));
        } else if let Some(name) = tag.strip_prefix('/') {
            assert_eq!(
                stack.pop().as_deref(),
                Some(name.trim()),
                "mismatched </{name}>"
            );
        } else {
            let name: String = tag
                .chars()
                .take_while(|c| !c.is_whitespace() && *c != '/')
                .collect();
            assert!(!name.is_empty());
            if stack.is_empty() {
                roots += 1;
            }
            if !tag.ends_with('/') {
                stack.push(name);
            }
        }
        // Text between tags must not hold a raw '&' that is not an entity.
        rest = &rest[end + 1..];
        let next_text = rest.split('<').next().unwrap_or("");
        for (i, _) in next_text.match_indices('&') {
            let entity = &next_text[i..];
            assert!(
                ["&amp;", "&lt;", "&gt;", "&quot;", "&apos;"]
                    .iter()
                    .any(|e| entity.starts_with(e))
            );
        }
    }
    assert!(stack.is_empty(), "unclosed {stack:?}");
    assert_eq!(roots, 1);
}

fn decode_png(bytes: &[u8], width: u32, height: u32) -> Vec<u8> {
    let decoder = png::Decoder::new(std::io::Cursor::new(bytes));
    let mut reader = decoder.read_info().unwrap();
    assert_eq!((reader.info().width, reader.info().height), (width, height));
    let mut buf = vec![0; reader.output_buffer_size().unwrap()];
    let info = reader.next_frame(&mut buf).unwrap();
    assert_eq!(info.color_type, png::ColorType::Rgb);
    buf.truncate(info.buffer_size());
    buf
}

fn busy_recorder() -> LatencyRecorder {
    let mut rec = LatencyRecorder::new(
        vec![
            ChainSpec::new("sweep_to_plan", "ingest", "scorer", 60),
            ChainSpec::new("sweep_to_grid", "ingest", "voxelizer", 10),
        ],
        RecorderConfig::default(),
    )
    .unwrap();
    for sweep in 0..120u64 {
        let lat = 20 + ((sweep * 37) % 50) as i64;
        let stamps = pipeline(sweep, lat);
        let keep = if sweep % 29 == 7 { 2 } else { 3 };
        for (stage, input, h, r, d) in stamps.into_iter().take(keep) {
            rec.record(&stamp(stage, input, h, r, d));
        }
    }
    rec
}

#[test]
fn svg_is_balanced_and_shows_every_chain() {
    let rec = busy_recorder();
    let svg = render_svg(&rec.series(), 1000, 560).unwrap();
    assert_balanced_xml(&svg);
    assert!(svg.contains(r#"width="1000" height="560""#));
    assert_eq!(svg.matches("<polyline").count(), 2);
    assert!(svg.contains("stroke-dasharray"));
    for label in [
        "sweep time [s]",
        "latency [ms]",
        "sweeps",
        "sweep_to_plan",
        "sweep_to_grid",
        "budget 60 ms",
    ] {
        assert!(svg.contains(label), "{label}");
    }
}

#[test]
fn png_decodes_with_the_expected_size_and_content() {
    let rec = busy_recorder();
    let rgb = decode_png(&render_png(&rec.series(), 900, 500).unwrap(), 900, 500);
    assert_eq!(rgb.len(), 900 * 500 * 3);
    let px = |[r, g, b]: [u8; 3]| rgb.chunks_exact(3).filter(|p| p == &[r, g, b]).count();
    // Mostly white background, with the first chain's colour and black axes/text drawn.
    assert!(px([255, 255, 255]) > 900 * 500 / 2);
    assert!(px([31, 119, 180]) > 500);
    assert!(px([0, 0, 0]) > 500);
    assert!(matches!(
        render_png(&rec.series(), 10, 10),
        Err(TelemetryError::PlotTooSmall { width_px: 10, .. })
    ));
}

#[test]
fn write_plot_and_json_pick_the_format_by_extension() {
    let dir = std::env::temp_dir().join(format!("occ-telemetry-test-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let rec = busy_recorder();
    let png_path = dir.join("latency.PNG");
    let svg_path = dir.join("latency.svg");
    let json_path = dir.join("latency.json");
    write_plot(&rec.series(), &png_path, 640, 360).unwrap();
    write_plot(&rec.series(), &svg_path, 640, 360).unwrap();
    rec.report_final().write_json(&json_path).unwrap();
    decode_png(&std::fs::read(&png_path).unwrap(), 640, 360);
    assert_balanced_xml(&std::fs::read_to_string(&svg_path).unwrap());
    let back: LatencyReport =
        serde_json::from_str(&std::fs::read_to_string(&json_path).unwrap()).unwrap();
    assert_eq!(back, rec.report_final());
    let err = rec
        .report_final()
        .write_json(&dir.join("missing/x.json"))
        .unwrap_err();
    assert!(matches!(err, TelemetryError::Io { .. }));
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn handoff_is_upstream_publish_to_receive_and_sources_have_none() {
    use occ_msg::FrameHeader;
    use occ_telemetry::{ChainSpec, LatencyRecorder, RecorderConfig, Stamp};
    let mut rec = LatencyRecorder::new(
        vec![ChainSpec::new("c", "ingest", "voxelizer", 100)],
        RecorderConfig::default(),
    )
    .unwrap();
    for (i, wait_ns) in [(0u64, 2_000_000i64), (1, 4_000_000), (2, 6_000_000)] {
        let base = i as i64 * 100_000_000;
        let header = FrameHeader {
            sequence: i,
            sweep_id: i,
            sensor_time_ns: base,
            ingest_mono_ns: base,
            publish_mono_ns: base,
            ..FrameHeader::default()
        };
        rec.record(&Stamp {
            stage: "ingest",
            input: None,
            header,
            received_mono_ns: base,
            done_mono_ns: base,
        });
        rec.record(&Stamp {
            stage: "voxelizer",
            input: Some("sweep"),
            header,
            received_mono_ns: base + wait_ns,
            done_mono_ns: base + wait_ns + 1_000_000,
        });
    }
    let report = rec.report_final();
    let vox = report
        .stages
        .iter()
        .find(|s| s.name == "voxelizer")
        .unwrap();
    assert_eq!(vox.handoff_p50_ms, Some(4.0));
    assert_eq!(vox.handoff_p99_ms, Some(6.0));
    let ingest = report.stages.iter().find(|s| s.name == "ingest").unwrap();
    assert_eq!(ingest.handoff_p50_ms, None);
}
