//! The metadata JSON in both layouts, and the errors of bad metadata.
#![allow(clippy::unwrap_used, clippy::expect_used)] // test helpers outside #[test] functions

mod common;

use common::{LB_META, data};
use occ_lidar::{MetadataError, SensorMetadata, UdpProfile};
use serde_json::{Value, json};

fn flat() -> Value {
    serde_json::from_str(&std::fs::read_to_string(data(&format!("{LB_META}.json"))).unwrap())
        .unwrap()
}

/// The flat firmware 2.x file rewritten in the nested layout of firmware 2.4 and later.
fn nested(flat: &Value) -> Value {
    json!({
        "beam_intrinsics": {
            "beam_altitude_angles": flat["beam_altitude_angles"],
            "beam_azimuth_angles": flat["beam_azimuth_angles"],
            "beam_to_lidar_transform": [1, 0, 0, flat["lidar_origin_to_beam_origin_mm"], 0, 1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1],
            "lidar_origin_to_beam_origin_mm": flat["lidar_origin_to_beam_origin_mm"],
        },
        "lidar_intrinsics": { "lidar_to_sensor_transform": flat["lidar_to_sensor_transform"] },
        "lidar_data_format": flat["data_format"],
        "config_params": {
            "udp_port_lidar": flat["udp_port_lidar"],
            "udp_profile_lidar": flat["data_format"]["udp_profile_lidar"],
        },
        "sensor_info": {
            "prod_line": flat["prod_line"],
            "prod_sn": flat["prod_sn"],
            "initialization_id": flat["initialization_id"],
        },
    })
}

#[test]
fn flat_and_nested_layouts_read_alike() {
    let flat = flat();
    let a = SensorMetadata::from_json(&flat.to_string()).unwrap();
    let b = SensorMetadata::from_json(&nested(&flat).to_string()).unwrap();
    assert_eq!(a, b);
    assert_eq!(a.profile, UdpProfile::LowBandwidth);
    assert_eq!(
        (
            a.pixels_per_column,
            a.columns_per_frame,
            a.columns_per_packet
        ),
        (128, 1024, 16)
    );
    assert_eq!(a.lidar_packet_bytes(), 8448);
    assert_eq!(a.packets_per_frame(), 64);
    assert_eq!(a.prod_sn, Some(122_201_000_998));
    assert_eq!(a.udp_port_lidar, 7502);
}

#[test]
fn bad_metadata_is_an_error() {
    assert!(matches!(
        SensorMetadata::from_json("{"),
        Err(MetadataError::Json { .. })
    ));
    assert!(matches!(
        SensorMetadata::from_json("[1]"),
        Err(MetadataError::Json { .. })
    ));
    assert!(matches!(
        SensorMetadata::from_json("{}"),
        Err(MetadataError::Missing { .. })
    ));
    let mut m = flat();
    m["data_format"]["udp_profile_lidar"] = json!("RNG15_RFL8_NIR8_ZONE16");
    assert!(matches!(
        SensorMetadata::from_json(&m.to_string()),
        Err(MetadataError::UnsupportedProfile { .. })
    ));
    let mut m = flat();
    m["beam_altitude_angles"] = json!([1.0, 2.0]);
    assert!(matches!(
        SensorMetadata::from_json(&m.to_string()),
        Err(MetadataError::Invalid {
            field: "beam_altitude_angles",
            ..
        })
    ));
    for (field, value) in [
        ("pixels_per_column", json!(0)),
        ("columns_per_packet", json!(0)),
        ("columns_per_packet", json!(4096)),
        ("columns_per_frame", json!(-1)),
        ("column_window", json!([0, 5000])),
        ("column_window", json!([0.5, 10])),
    ] {
        let mut m = flat();
        m["data_format"][field] = value.clone();
        assert!(
            SensorMetadata::from_json(&m.to_string()).is_err(),
            "{field} = {value} was accepted"
        );
    }
}

#[test]
fn column_window_may_wrap() {
    let mut m = flat();
    m["data_format"]["column_window"] = json!([1000, 10]);
    let meta = SensorMetadata::from_json(&m.to_string()).unwrap();
    assert!(meta.in_window(1023) && meta.in_window(0) && meta.in_window(10));
    assert!(!meta.in_window(11) && !meta.in_window(999));
}

#[test]
fn hand_built_metadata_is_checked_before_use() {
    let good = SensorMetadata::from_json(&flat().to_string()).unwrap();
    for bad in [
        SensorMetadata {
            columns_per_frame: usize::MAX,
            ..good.clone()
        },
        SensorMetadata {
            pixels_per_column: 100_000,
            ..good.clone()
        },
        SensorMetadata {
            beam_azimuth_angles_deg: vec![],
            ..good.clone()
        },
    ] {
        assert!(occ_lidar::SweepAssembler::new(bad.clone()).is_err());
        assert!(matches!(
            occ_lidar::decode_capture(&[][..], bad),
            Err(occ_lidar::CaptureError::Metadata(_))
        ));
    }
}
