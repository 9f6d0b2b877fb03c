//! The crate's sweeps against the vendor's own decoding of the same captures (tests/data/README.md
//! says how the references were made): point count and every point's xyz within 1 mm.
#![allow(clippy::unwrap_used, clippy::expect_used)] // test helpers outside #[test] functions

mod common;

use common::{LB, LB_META, SINGLE, capture_bytes, data, metadata};
use occ_lidar::{Sweep, UdpProfile, decode_capture};

struct Reference {
    /// x, y, z per pixel, column-major (column * H + beam); (0, 0, 0) = no return.
    xyz_m: Vec<[f32; 3]>,
    sidecar: serde_json::Value,
}

fn reference(prefix: &str) -> Reference {
    let bytes = std::fs::read(data(&format!("{prefix}.xyz.f32"))).expect("reference points");
    let xyz_m = bytes
        .chunks_exact(12)
        .map(|c| {
            let f = |i: usize| f32::from_le_bytes(c[i..i + 4].try_into().unwrap());
            [f(0), f(4), f(8)]
        })
        .collect();
    let sidecar = serde_json::from_str(
        &std::fs::read_to_string(data(&format!("{prefix}.json"))).expect("reference sidecar"),
    )
    .expect("sidecar json");
    Reference { xyz_m, sidecar }
}

/// Every point of `sweep` lies within 1 mm of the vendor's point for the same pixel, and the
/// vendor has exactly as many points with a return.
fn assert_matches(sweep: &Sweep, reference: &Reference, beams: usize) {
    let with_return: Vec<usize> = (0..reference.xyz_m.len())
        .filter(|&i| reference.xyz_m[i] != [0.0, 0.0, 0.0])
        .collect();
    assert_eq!(
        reference.sidecar["points_with_return"].as_u64().unwrap() as usize,
        with_return.len()
    );
    assert_eq!(sweep.points.len(), with_return.len(), "point count");
    let mut seen = vec![false; reference.xyz_m.len()];
    let mut worst_m = 0.0f64;
    for p in &sweep.points {
        let i = usize::from(p.column) * beams + usize::from(p.beam);
        assert!(!seen[i], "pixel {i} twice");
        seen[i] = true;
        let r = reference.xyz_m[i];
        assert_ne!(r, [0.0, 0.0, 0.0], "the vendor has no return at pixel {i}");
        let d = [
            f64::from(p.x_m - r[0]),
            f64::from(p.y_m - r[1]),
            f64::from(p.z_m - r[2]),
        ];
        let err = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt();
        worst_m = worst_m.max(err);
        assert!(
            err <= 1e-3,
            "column {} beam {}: ours {:?}, vendor's {:?}",
            p.column,
            p.beam,
            (p.x_m, p.y_m, p.z_m),
            r
        );
    }
    eprintln!(
        "frame {}: {} points, worst distance to the vendor's point {:.2e} m",
        sweep.frame_id,
        sweep.points.len(),
        worst_m
    );
}

#[test]
fn low_bandwidth_sweep_matches_the_vendor_decoding() {
    let meta = metadata(LB_META);
    assert_eq!(meta.profile, UdpProfile::LowBandwidth);
    let beams = meta.pixels_per_column;
    let capture = decode_capture(capture_bytes(LB).as_slice(), meta).unwrap();
    assert!(capture.error.is_none());
    let ids: Vec<u16> = capture.sweeps.iter().map(|s| s.frame_id).collect();
    assert_eq!(ids, [1795, 1796, 1797]);
    assert!(capture.sweeps.iter().all(Sweep::is_complete));
    let c = capture.counters;
    assert_eq!(
        (
            c.packets,
            c.lost,
            c.malformed,
            c.duplicated,
            c.reordered,
            c.partial_sweeps
        ),
        (192, 0, 0, 0, 0, 0)
    );
    // The IMU's packets go to port 7503.
    assert_eq!(c.foreign, 30);
    assert_eq!(c.sweeps, 3);

    // Frame 1796 closed at the azimuth wrap on both sides.
    let reference = reference(&format!("{LB}.frame1796"));
    let sweep = &capture.sweeps[1];
    assert_matches(sweep, &reference, beams);
    assert_eq!(
        sweep.sensor_start_ns,
        reference.sidecar["first_column_timestamp_ns"]
            .as_u64()
            .unwrap()
    );
    assert_eq!(
        sweep.sensor_end_ns,
        reference.sidecar["last_column_timestamp_ns"]
            .as_u64()
            .unwrap()
    );
    assert!(sweep.first_arrival_ns <= sweep.last_arrival_ns);
    assert!(capture.sweeps[0].last_arrival_ns <= sweep.first_arrival_ns);
}

#[test]
fn single_return_sweep_matches_the_vendor_decoding() {
    let meta = metadata(SINGLE);
    assert_eq!(meta.profile, UdpProfile::Single);
    let beams = meta.pixels_per_column;
    let capture = decode_capture(capture_bytes(SINGLE).as_slice(), meta).unwrap();
    assert_eq!(capture.sweeps.len(), 1);
    let sweep = &capture.sweeps[0];
    assert_eq!(sweep.frame_id, 1259);
    assert!(sweep.is_complete());
    assert_eq!(capture.counters.lost, 0);
    assert_eq!(capture.counters.foreign, 10);
    let reference = reference(&format!("{SINGLE}.frame1259"));
    assert_matches(sweep, &reference, beams);
    assert_eq!(
        sweep.sensor_start_ns,
        reference.sidecar["first_column_timestamp_ns"]
            .as_u64()
            .unwrap()
    );
    // Signal photons are the intensity of this profile: some point has more than 255.
    assert!(sweep.points.iter().any(|p| p.intensity > 255));
}

#[test]
fn legacy_sweep_matches_the_vendor_decoding() {
    let name = "OS-1-32-G_v2.1.1_1024x10";
    let meta = metadata(name);
    assert_eq!(meta.profile, UdpProfile::Legacy);
    let beams = meta.pixels_per_column;
    let capture = decode_capture(capture_bytes(name).as_slice(), meta).unwrap();
    assert_eq!(capture.sweeps.len(), 1);
    let sweep = &capture.sweeps[0];
    assert_eq!(sweep.frame_id, 638);
    assert!(sweep.is_complete());
    assert_eq!(
        (
            capture.counters.lost,
            capture.counters.foreign,
            capture.counters.malformed
        ),
        (0, 0, 0)
    );
    assert_matches(sweep, &reference(&format!("{name}.frame638")), beams);
}
