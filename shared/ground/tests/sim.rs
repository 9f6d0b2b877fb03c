//! Precision and recall of the ground labels on simulated sweeps of every scenario,
//! against the simulator's known ground. `examples/ground_eval.rs` measures the same
//! over more sweeps.

use occ_ground::{GroundConfig, GroundSegmenter, LabelConfusion};
use occ_sim::{Scenario, SimConfig, World};

#[test]
fn precision_and_recall_on_simulated_sweeps() {
    let mut segmenter = GroundSegmenter::new(GroundConfig::default()).unwrap();
    let mut labels = Vec::new();
    for scenario in Scenario::ALL {
        let mut world = World::new(&SimConfig::new(scenario, 7, 2.0)).unwrap();
        let mut confusion = LabelConfusion::default();
        for _ in 0..5 {
            let sweep = world.next_sweep().unwrap();
            segmenter.segment(&sweep.points_sensor, &mut labels);
            confusion.add(&labels, &sweep.is_ground).unwrap();
        }
        let precision = confusion.precision().unwrap();
        let recall = confusion.recall().unwrap();
        assert!(
            precision > FLOOR_PRECISION && recall > FLOOR_RECALL,
            "{scenario:?}: precision {precision:.4}, recall {recall:.4} ({confusion:?})"
        );
    }
}

// Measured on these sweeps (seed 7, 5 sweeps): precision 0.955 / 0.964 / 0.981 and
// recall 0.991 / 0.996 / 0.9999 on highway / urban / parking. Most false positives are
// object returns within 0.15 m of the ground; most false negatives are the ground ring
// beyond a long gap at 60-70 m, which no line reaches.
const FLOOR_PRECISION: f64 = 0.94;
const FLOOR_RECALL: f64 = 0.97;
