//! A transform buffer: time-sorted transforms per edge (parent, child), chained and
//! interpolated.

use std::collections::{BTreeMap, BTreeSet, VecDeque};

use occ_geom::{Pose, interpolate_pose};

/// Time-sorted `parent_from_child` samples of one edge.
#[derive(Debug, Clone, Default)]
pub(crate) struct Edge {
    /// `(time_ns, parent_from_child)`, sorted by time, one sample per time.
    pub samples: Vec<(i64, Pose)>,
}

impl Edge {
    /// Whether this edge holds for all times (a single transform).
    pub fn is_static(&self) -> bool {
        self.samples.len() == 1
    }

    /// `parent_from_child` at `t_ns`: a static edge at any time; a dynamic edge
    /// interpolated between the bracketing samples, clamped to the first or last sample
    /// within `tolerance_ns` outside its coverage, `None` further out.
    pub fn at(&self, t_ns: i64, tolerance_ns: i64) -> Option<Pose> {
        let first = self.samples.first()?;
        if self.is_static() {
            return Some(first.1);
        }
        let last = self.samples.last()?;
        if t_ns <= first.0 {
            return (first.0 - t_ns <= tolerance_ns).then_some(first.1);
        }
        if t_ns >= last.0 {
            return (t_ns - last.0 <= tolerance_ns).then_some(last.1);
        }
        // First sample strictly after t; t is inside (first, last), so 1 <= i < len.
        let i = self.samples.partition_point(|(s, _)| *s <= t_ns);
        let (t0, p0) = self.samples.get(i.checked_sub(1)?)?;
        let (t1, p1) = self.samples.get(i)?;
        if *t0 == t_ns {
            return Some(*p0);
        }
        let alpha = (t_ns - t0) as f64 / (t1 - t0) as f64;
        Some(interpolate_pose(p0, p1, alpha))
    }
}

/// All edges seen on the tf topic.
#[derive(Debug, Clone, Default)]
pub(crate) struct TfBuffer {
    edges: BTreeMap<(String, String), Edge>,
    tolerance_ns: i64,
}

/// One step along a chain: an edge, traversed parent to child (`forward`) or back.
#[derive(Debug, Clone)]
pub(crate) struct Step {
    key: (String, String),
    forward: bool,
}

impl TfBuffer {
    pub fn new(tolerance_ns: i64) -> Self {
        Self {
            edges: BTreeMap::new(),
            tolerance_ns,
        }
    }

    /// Adds one `parent_from_child` sample.
    pub fn insert(&mut self, parent: &str, child: &str, time_ns: i64, parent_from_child: Pose) {
        self.edges
            .entry((parent.to_string(), child.to_string()))
            .or_default()
            .samples
            .push((time_ns, parent_from_child));
    }

    /// Sorts samples by time; of samples with equal times the last inserted is kept.
    pub fn finalize(&mut self) {
        for edge in self.edges.values_mut() {
            // Stable sort keeps insertion order among equal times.
            edge.samples.sort_by_key(|(t, _)| *t);
            let mut out: Vec<(i64, Pose)> = Vec::with_capacity(edge.samples.len());
            for s in edge.samples.drain(..) {
                match out.last_mut() {
                    Some(last) if last.0 == s.0 => *last = s,
                    _ => out.push(s),
                }
            }
            edge.samples = out;
        }
    }

    /// `parent -> child (n samples)` for every edge, for messages.
    pub fn describe_edges(&self) -> Vec<String> {
        self.edges
            .iter()
            .map(|((p, c), e)| format!("{p} -> {c} ({})", e.samples.len()))
            .collect()
    }

    /// The time range covered by dynamic edges (static edges hold at all times);
    /// `None` when every edge is static or there are none.
    pub fn dynamic_time_range_ns(&self) -> Option<(i64, i64)> {
        let mut range: Option<(i64, i64)> = None;
        for e in self.edges.values().filter(|e| !e.is_static()) {
            if let (Some(a), Some(b)) = (e.samples.first(), e.samples.last()) {
                range = Some(match range {
                    None => (a.0, b.0),
                    Some((lo, hi)) => (lo.min(a.0), hi.max(b.0)),
                });
            }
        }
        range
    }

    /// The shortest chain of edges from `from` to `to`, edges usable in either
    /// direction; `Some(empty)` when the frames are equal.
    pub fn chain(&self, from: &str, to: &str) -> Option<Vec<Step>> {
        if from == to {
            return Some(Vec::new());
        }
        let mut prev: BTreeMap<String, Step> = BTreeMap::new();
        let mut seen: BTreeSet<&str> = BTreeSet::from([from]);
        let mut queue: VecDeque<&str> = VecDeque::from([from]);
        while let Some(frame) = queue.pop_front() {
            for (p, c) in self.edges.keys() {
                let (next, forward) = if p == frame {
                    (c.as_str(), true)
                } else if c == frame {
                    (p.as_str(), false)
                } else {
                    continue;
                };
                if seen.insert(next) {
                    prev.insert(
                        next.to_string(),
                        Step {
                            key: (p.clone(), c.clone()),
                            forward,
                        },
                    );
                    if next == to {
                        let mut steps = Vec::new();
                        let mut at = to.to_string();
                        while at != from {
                            let step = prev.get(&at)?.clone();
                            at = if step.forward {
                                step.key.0.clone()
                            } else {
                                step.key.1.clone()
                            };
                            steps.push(step);
                        }
                        steps.reverse();
                        return Some(steps);
                    }
                    queue.push_back(next);
                }
            }
        }
        None
    }

    /// `from_from_to` at `t_ns` along a chain found with [`TfBuffer::chain`]; `None`
    /// when any edge has no transform at that time.
    pub fn resolve(&self, chain: &[Step], t_ns: i64) -> Option<Pose> {
        let mut acc = Pose::identity();
        for step in chain {
            let parent_from_child = self.edges.get(&step.key)?.at(t_ns, self.tolerance_ns)?;
            acc *= if step.forward {
                parent_from_child
            } else {
                parent_from_child.inverse()
            };
        }
        Some(acc)
    }

    /// `from_from_to` at `t_ns`, searching the chain first.
    pub fn lookup(&self, from: &str, to: &str, t_ns: i64) -> Option<Pose> {
        self.resolve(&self.chain(from, to)?, t_ns)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use occ_geom::pose_from_xyz_yaw;

    #[test]
    fn chains_interpolate_and_invert() {
        let mut tf = TfBuffer::new(10);
        tf.insert("world", "base", 0, pose_from_xyz_yaw(0.0, 0.0, 0.0, 0.0));
        tf.insert("world", "base", 100, pose_from_xyz_yaw(10.0, 0.0, 0.0, 0.0));
        tf.insert("base", "lidar", 5, pose_from_xyz_yaw(0.0, 1.0, 2.0, 0.0));
        tf.insert("cam", "base", 5, pose_from_xyz_yaw(0.0, -1.0, 0.0, 0.0));
        tf.finalize();
        let p = tf.lookup("world", "lidar", 50).unwrap();
        assert!((p.translation.vector - nalgebra::Vector3::new(5.0, 1.0, 2.0)).norm() < 1e-12);
        // Through an inverted edge: world -> base -> cam (cam_from_base inverted).
        let c = tf.lookup("world", "cam", 50).unwrap();
        assert!((c.translation.vector - nalgebra::Vector3::new(5.0, 1.0, 0.0)).norm() < 1e-12);
        // Clamped within tolerance, none beyond.
        assert!(tf.lookup("world", "lidar", 108).is_some());
        assert!(tf.lookup("world", "lidar", 111).is_none());
        assert!(tf.lookup("world", "lidar", -11).is_none());
        assert!(tf.lookup("world", "nowhere", 50).is_none());
        assert_eq!(tf.dynamic_time_range_ns(), Some((0, 100)));
    }
}
