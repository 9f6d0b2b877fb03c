//! A readable summary of a log: what it holds and whether occ can use it.

use std::collections::BTreeSet;
use std::fmt;
use std::path::{Path, PathBuf};

use crate::reader::Unusable;
use crate::{LogError, LogReader, LogTopics, ReadOptions, SkipCounts, TopicInfo};

/// Points per sweep over the kept sweeps.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct PointsStats {
    /// Fewest points in a sweep.
    pub min: usize,
    /// Median (lower middle for an even count).
    pub median: usize,
    /// Most points in a sweep.
    pub max: usize,
}

/// What [`inspect`] found in a log.
#[derive(Debug, Clone)]
pub struct LogReport {
    /// The file.
    pub path: PathBuf,
    /// Topic and frame names used.
    pub topics_used: LogTopics,
    /// Every topic with its schema and message count.
    pub topics: Vec<TopicInfo>,
    /// Log time of the first message, nanoseconds.
    pub start_time_ns: Option<i64>,
    /// Log time of the last message, nanoseconds.
    pub end_time_ns: Option<i64>,
    /// `end - start`, seconds.
    pub duration_s: f64,
    /// Point-cloud messages on the points topic.
    pub cloud_messages: u64,
    /// Usable sweeps (decoded, non-empty, with a pose).
    pub sweep_count: u64,
    /// Sweeps per second over the span of the usable sweeps' times.
    pub sweep_rate_hz: f64,
    /// Points per usable sweep.
    pub points_per_sweep: Option<PointsStats>,
    /// Fraction of decodable, non-empty sweeps with a resolvable `world_from_sensor`.
    pub pose_coverage: f64,
    /// Time range of the dynamic transforms, nanoseconds.
    pub tf_time_range_ns: Option<(i64, i64)>,
    /// Transform edges, `parent -> child (samples)`.
    pub tf_edges: Vec<String>,
    /// `SceneUpdate` messages read.
    pub scene_updates: u64,
    /// Boxes over all `SceneUpdate`s.
    pub boxes_total: u64,
    /// Distinct box ids.
    pub box_ids_unique: u64,
    /// Most boxes attached to one sweep.
    pub boxes_per_sweep_max: u64,
    /// Skips counted while reading.
    pub skips: SkipCounts,
    issue: Option<Unusable>,
}

/// Reads a whole log (every sweep decoded once) and summarises it. Fails only when the
/// file is unreadable, not MCAP, or corrupt; a log occ cannot use still gets a report,
/// and [`LogReport::check_usable`] says why.
pub fn inspect(path: &Path, topics: &LogTopics) -> Result<LogReport, LogError> {
    let reader = LogReader::open_unchecked(path, topics, ReadOptions::default())?;
    let mut counts: Vec<usize> = Vec::new();
    let mut first_last: Option<(i64, i64)> = None;
    let mut boxes_per_sweep_max = 0u64;
    let mut sweeps = reader.sweeps();
    for s in sweeps.by_ref() {
        let s = s?;
        counts.push(s.points_sensor.len());
        first_last = Some(first_last.map_or((s.time_ns, s.time_ns), |(a, b)| {
            (a.min(s.time_ns), b.max(s.time_ns))
        }));
        boxes_per_sweep_max = boxes_per_sweep_max.max(s.boxes.len() as u64);
    }
    let skips = {
        let mut s = reader.open_skips();
        let it = sweeps.skips();
        s.clouds_bad_xyz = it.clouds_bad_xyz;
        s.clouds_malformed = it.clouds_malformed;
        s.clouds_bad_stride = it.clouds_bad_stride;
        s.points_non_finite = it.points_non_finite;
        s.sweeps_empty = it.sweeps_empty;
        s.sweeps_without_pose = it.sweeps_without_pose;
        s
    };
    let sweep_count = counts.len() as u64;
    let sweep_rate_hz = match first_last {
        Some((a, b)) if b > a && sweep_count > 1 => (sweep_count - 1) as f64 * 1e9 / (b - a) as f64,
        _ => 0.0,
    };
    counts.sort_unstable();
    let points_per_sweep = match (counts.first(), counts.last()) {
        (Some(&min), Some(&max)) => Some(PointsStats {
            min,
            median: counts.get((counts.len() - 1) / 2).copied().unwrap_or(min),
            max,
        }),
        _ => None,
    };
    let posed_or_not = sweep_count + skips.sweeps_without_pose;
    let pose_coverage = if posed_or_not == 0 {
        0.0
    } else {
        sweep_count as f64 / posed_or_not as f64
    };
    let (start_time_ns, end_time_ns) = match reader.time_range_ns() {
        Some((a, b)) => (Some(a), Some(b)),
        None => (None, None),
    };
    let ids: BTreeSet<&str> = reader.all_boxes().map(|(_, b)| b.id.as_str()).collect();
    Ok(LogReport {
        path: path.to_path_buf(),
        topics_used: topics.clone(),
        topics: reader.topic_infos().to_vec(),
        start_time_ns,
        end_time_ns,
        duration_s: match (start_time_ns, end_time_ns) {
            (Some(a), Some(b)) => (b - a) as f64 * 1e-9,
            _ => 0.0,
        },
        cloud_messages: reader.cloud_count() as u64,
        sweep_count,
        sweep_rate_hz,
        points_per_sweep,
        pose_coverage,
        tf_time_range_ns: reader.tf_time_range_ns(),
        tf_edges: reader.tf_edges(),
        scene_updates: reader.scene_update_count() as u64,
        boxes_total: reader.all_boxes().count() as u64,
        box_ids_unique: ids.len() as u64,
        boxes_per_sweep_max,
        skips,
        issue: reader.issue(),
    })
}

impl LogReport {
    /// The clear error when the log lacks what occ needs: a wrong schema on an occ
    /// topic, no point clouds, no pose chain, or no usable sweep at all.
    pub fn check_usable(&self) -> Result<(), LogError> {
        if let Some(issue) = self.issue.clone() {
            return Err(issue.into_error(&self.path));
        }
        if self.sweep_count == 0 {
            let s = &self.skips;
            return Err(LogError::NoUsableSweeps {
                path: self.path.clone(),
                topic: self.topics_used.points.clone(),
                reason: format!(
                    "{} clouds: {} without pose, {} empty, {} bad x/y/z fields, {} bad stride, {} malformed",
                    self.cloud_messages,
                    s.sweeps_without_pose,
                    s.sweeps_empty,
                    s.clouds_bad_xyz,
                    s.clouds_bad_stride,
                    s.clouds_malformed
                ),
            });
        }
        Ok(())
    }
}

fn fmt_time(t: Option<i64>) -> String {
    t.map_or("-".into(), |t| format!("{:.3} s", t as f64 * 1e-9))
}

impl fmt::Display for LogReport {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        writeln!(f, "log {}", self.path.display())?;
        writeln!(
            f,
            "  time        {} .. {} ({:.3} s)",
            fmt_time(self.start_time_ns),
            fmt_time(self.end_time_ns),
            self.duration_s
        )?;
        writeln!(f, "  topics")?;
        for t in &self.topics {
            let schema = if t.schema_name.is_empty() {
                "(no schema)"
            } else {
                t.schema_name.as_str()
            };
            writeln!(
                f,
                "    {:<28} {:<26} {:>8} msgs",
                t.name, schema, t.message_count
            )?;
        }
        writeln!(
            f,
            "  sweeps      {} usable of {} clouds on {}, {:.2} Hz",
            self.sweep_count, self.cloud_messages, self.topics_used.points, self.sweep_rate_hz
        )?;
        match self.points_per_sweep {
            Some(p) => writeln!(
                f,
                "  points      min {} / median {} / max {} per sweep",
                p.min, p.median, p.max
            )?,
            None => writeln!(f, "  points      -")?,
        }
        writeln!(
            f,
            "  poses       {:.1}% of sweeps have {}_from_{}; tf range {}",
            self.pose_coverage * 100.0,
            self.topics_used.world_frame,
            self.topics_used.sensor_frame,
            match self.tf_time_range_ns {
                Some((a, b)) => format!("{} .. {}", fmt_time(Some(a)), fmt_time(Some(b))),
                None => "static only".into(),
            }
        )?;
        writeln!(
            f,
            "  tf edges    {}",
            if self.tf_edges.is_empty() {
                "none".into()
            } else {
                self.tf_edges.join(", ")
            }
        )?;
        writeln!(
            f,
            "  boxes       {} SceneUpdates, {} boxes, {} unique ids, at most {} per sweep",
            self.scene_updates, self.boxes_total, self.box_ids_unique, self.boxes_per_sweep_max
        )?;
        let s = &self.skips;
        writeln!(
            f,
            "  skipped     clouds: {} bad xyz, {} malformed, {} bad stride; sweeps: {} empty, {} without pose",
            s.clouds_bad_xyz,
            s.clouds_malformed,
            s.clouds_bad_stride,
            s.sweeps_empty,
            s.sweeps_without_pose
        )?;
        writeln!(
            f,
            "              {} non-finite points dropped; {} transforms, {} SceneUpdates, {} boxes unreadable",
            s.points_non_finite,
            s.transforms_unreadable,
            s.scene_updates_unreadable,
            s.boxes_unreadable
        )?;
        match self.check_usable() {
            Ok(()) => write!(f, "  usable      yes"),
            Err(e) => write!(f, "  usable      NO: {e}"),
        }
    }
}
