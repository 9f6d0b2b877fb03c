//! The metrics against golden values computed with scikit-learn
//! (`scripts/make_goldens.py`, fixture `tests/fixtures/goldens.json`).

#![allow(clippy::unwrap_used)] // test helpers outside #[test] functions

use occ_metrics::{
    Scratch, average_precision, binary_cross_entropy, classification_metrics, f1_score,
};
use serde_json::Value;

struct Case {
    name: String,
    labels: Vec<bool>,
    scores: Vec<f32>,
    mask: Option<Vec<bool>>,
    bce: f64,
    f1: f64,
    ap: f64,
}

fn load() -> (String, Vec<Case>) {
    let path = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/fixtures/goldens.json");
    let text = std::fs::read_to_string(path).unwrap();
    let json: Value = serde_json::from_str(&text).unwrap();
    let version = json["sklearn_version"].as_str().unwrap().to_string();
    let cases = json["cases"]
        .as_array()
        .unwrap()
        .iter()
        .map(|c| Case {
            name: c["name"].as_str().unwrap().to_string(),
            labels: c["labels"]
                .as_array()
                .unwrap()
                .iter()
                .map(|v| v.as_bool().unwrap())
                .collect(),
            // The script writes float32 values exactly, so the cast is exact.
            scores: c["scores"]
                .as_array()
                .unwrap()
                .iter()
                .map(|v| v.as_f64().unwrap() as f32)
                .collect(),
            mask: c["mask"]
                .as_array()
                .map(|m| m.iter().map(|v| v.as_bool().unwrap()).collect()),
            bce: c["bce"].as_f64().unwrap(),
            f1: c["f1"].as_f64().unwrap(),
            ap: c["ap"].as_f64().unwrap(),
        })
        .collect();
    (version, cases)
}

#[test]
fn goldens_cover_the_edge_cases() {
    let (version, cases) = load();
    assert!(!version.is_empty());
    let names: Vec<&str> = cases.iter().map(|c| c.name.as_str()).collect();
    for needed in [
        "ties_in_scores",
        "all_positive",
        "all_negative",
        "perfect",
        "random_64_masked",
        "random_300",
    ] {
        assert!(names.contains(&needed), "missing golden case {needed}");
    }
}

#[test]
fn metrics_match_scikit_learn() {
    let (version, cases) = load();
    let mut scratch = Scratch::default();
    for c in &cases {
        let mask = c.mask.as_deref();
        // scikit-learn sums float32 log terms, so its BCE carries float32 rounding.
        let bce = binary_cross_entropy(&c.labels, &c.scores, mask).unwrap();
        assert!(
            (bce - c.bce).abs() <= 2e-6 * c.bce.abs() + 1e-12,
            "{}: BCE {bce} against scikit-learn {version} {}",
            c.name,
            c.bce
        );
        // F1 is a ratio of counts; AP is a float64 sum in both.
        let f1 = f1_score(&c.labels, &c.scores, mask).unwrap();
        assert!(
            (f1 - c.f1).abs() <= 1e-15,
            "{}: F1 {f1} against {}",
            c.name,
            c.f1
        );
        let ap = average_precision(&c.labels, &c.scores, mask).unwrap();
        assert!(
            (ap - c.ap).abs() <= 1e-12,
            "{}: AP {ap} against {}",
            c.name,
            c.ap
        );
        let all = classification_metrics(&mut scratch, &c.labels, &c.scores, mask).unwrap();
        assert_eq!((all.bce, all.f1, all.ap), (bce, f1, ap), "{}", c.name);
    }
}
