//! Reading occ logs: sweeps with poses and boxes, seeking through the MCAP index.

use std::collections::{BTreeMap, BTreeSet};
use std::fs::File;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};

use foxglove::messages as fg;
use memmap2::Mmap;
use nalgebra::{Point3, Vector3};
use occ_geom::{ObjectBox, Pose};
use prost::Message as _;
use tracing::{debug, warn};

use crate::cloud::{CloudFault, decode_cloud};
use crate::convert::{ns_from_timestamp, pose_from_fg, pose_from_parts};
use crate::ros2;
use crate::tf::{Step, TfBuffer};
use crate::{LogError, LogTopics, Sweep};

/// Schema names occ reads.
pub(crate) const POINT_CLOUD: &str = "foxglove.PointCloud";
pub(crate) const FRAME_TRANSFORM: &str = "foxglove.FrameTransform";
pub(crate) const FRAME_TRANSFORMS: &str = "foxglove.FrameTransforms";
pub(crate) const SCENE_UPDATE: &str = "foxglove.SceneUpdate";

/// One MCAP Metadata record: its name and entries.
pub type MetadataRecord = (String, BTreeMap<String, String>);

/// Tolerances of the reader.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ReadOptions {
    /// A dynamic transform edge is clamped to its first or last transform for times up
    /// to this far outside its coverage (no extrapolation); further out there is no
    /// pose. Default 50 ms, half the period of a 10 Hz LiDAR.
    pub pose_tolerance_ns: i64,
    /// A sweep takes the boxes of the latest `SceneUpdate` at or before its time, if
    /// that update is at most this old. Default 250 ms.
    pub box_max_age_ns: i64,
}

impl Default for ReadOptions {
    fn default() -> Self {
        Self {
            pose_tolerance_ns: 50_000_000,
            box_max_age_ns: 250_000_000,
        }
    }
}

/// Counted skips of bad input. Each skip is also logged with `tracing::warn`.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct SkipCounts {
    /// Clouds skipped: x, y or z missing, not FLOAT32, or outside the stride.
    pub clouds_bad_xyz: u64,
    /// Clouds skipped: the protobuf did not decode (or the cloud pose was not finite).
    pub clouds_malformed: u64,
    /// Clouds skipped: data length not a multiple of the point stride, or stride 0.
    pub clouds_bad_stride: u64,
    /// Points dropped from kept sweeps because a coordinate was NaN or infinite.
    pub points_non_finite: u64,
    /// Sweeps skipped: no finite point.
    pub sweeps_empty: u64,
    /// Sweeps skipped: no `world_from_sensor` at the sweep time.
    pub sweeps_without_pose: u64,
    /// Transforms skipped: malformed protobuf or non-finite values.
    pub transforms_unreadable: u64,
    /// `SceneUpdate` messages skipped: malformed protobuf.
    pub scene_updates_unreadable: u64,
    /// Boxes skipped: non-finite pose or size, or a frame with no transform to world.
    pub boxes_unreadable: u64,
}

impl SkipCounts {
    /// Point-cloud messages skipped for any reason.
    pub fn clouds_skipped(&self) -> u64 {
        self.clouds_bad_xyz
            + self.clouds_malformed
            + self.clouds_bad_stride
            + self.sweeps_empty
            + self.sweeps_without_pose
    }

    fn add(&mut self, o: &SkipCounts) {
        self.clouds_bad_xyz += o.clouds_bad_xyz;
        self.clouds_malformed += o.clouds_malformed;
        self.clouds_bad_stride += o.clouds_bad_stride;
        self.points_non_finite += o.points_non_finite;
        self.sweeps_empty += o.sweeps_empty;
        self.sweeps_without_pose += o.sweeps_without_pose;
        self.transforms_unreadable += o.transforms_unreadable;
        self.scene_updates_unreadable += o.scene_updates_unreadable;
        self.boxes_unreadable += o.boxes_unreadable;
    }
}

/// One topic of a log.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct TopicInfo {
    /// Topic name.
    pub name: String,
    /// Schema name (`foxglove.PointCloud`, ...), empty when the channel has none.
    pub schema_name: String,
    /// Schema encoding (`protobuf`, ...).
    pub schema_encoding: String,
    /// Message encoding of the channel.
    pub message_encoding: String,
    /// Messages on the topic.
    pub message_count: u64,
}

/// What makes a log unusable for occ (turned into a [`LogError`] with the path).
#[derive(Debug, Clone)]
pub(crate) enum Unusable {
    WrongSchema {
        topic: String,
        expected: String,
        found: String,
        encoding: String,
    },
    NoPointClouds {
        topic: String,
        topics_present: Vec<String>,
    },
    NoPoses {
        topic: String,
        world_frame: String,
        sensor_frame: String,
        edges_present: Vec<String>,
    },
}

impl Unusable {
    pub(crate) fn into_error(self, path: &Path) -> LogError {
        let path = path.to_path_buf();
        match self {
            Unusable::WrongSchema {
                topic,
                expected,
                found,
                encoding,
            } => LogError::WrongSchema {
                path,
                topic,
                expected,
                found,
                encoding,
            },
            Unusable::NoPointClouds {
                topic,
                topics_present,
            } => LogError::NoPointClouds {
                path,
                topic,
                topics_present,
            },
            Unusable::NoPoses {
                topic,
                world_frame,
                sensor_frame,
                edges_present,
            } => LogError::NoPoses {
                path,
                topic,
                world_frame,
                sensor_frame,
                edges_present,
            },
        }
    }
}

/// Where a point-cloud message lies.
#[derive(Debug, Clone, Copy)]
enum Loc {
    /// The `ordinal`-th point-cloud message (in file order) of chunk `chunk` of the
    /// summary's chunk indexes.
    Chunk { chunk: usize, ordinal: usize },
    /// Held in memory (logs without a chunk index, read linearly at open).
    Owned(usize),
}

#[derive(Debug, Clone, Copy)]
struct CloudEntry {
    log_time_ns: i64,
    loc: Loc,
}

/// Boxes of one `SceneUpdate`, in the world frame.
#[derive(Debug, Clone)]
struct BoxUpdate {
    time_ns: i64,
    boxes: Vec<ObjectBox>,
}

/// A box as read, in its entity frame, before resolving the frame.
#[derive(Debug, Clone)]
struct RawBoxes {
    time_ns: i64,
    boxes: Vec<(String, ObjectBox)>,
}

enum Bytes {
    Mapped(Mmap),
    Owned(Vec<u8>),
    Empty,
}

impl Bytes {
    fn as_slice(&self) -> &[u8] {
        match self {
            Bytes::Mapped(m) => m,
            Bytes::Owned(v) => v,
            Bytes::Empty => &[],
        }
    }
}

/// An open log. Construct with [`LogReader::open`].
///
/// At open the file is memory-mapped, its summary read, and every transform and
/// `SceneUpdate` decoded (this decompresses each chunk holding them once). Point clouds
/// are only located (from the message indexes where the chunk holds no poses or boxes);
/// they are decoded when iterated with [`LogReader::sweeps`] or
/// [`LogReader::sweeps_from`].
///
/// A file without the MCAP end magic and footer (truncated, or its writer never
/// finished) is refused at open with [`LogError::Corrupt`]; there is no partial
/// recovery. A complete file without a summary or chunk index (allowed by MCAP) is read
/// linearly at open, and its clouds are then held in memory.
pub struct LogReader {
    path: PathBuf,
    topics: LogTopics,
    options: ReadOptions,
    bytes: Bytes,
    summary: Option<mcap::Summary>,
    cloud_channels: BTreeSet<u16>,
    /// The clouds are ROS 2 `PointCloud2` (CDR), not `foxglove.PointCloud`.
    ros_clouds: bool,
    clouds: Vec<CloudEntry>,
    owned_clouds: Vec<Vec<u8>>,
    tf: TfBuffer,
    sensor_chain: Option<Vec<Step>>,
    boxes: Vec<BoxUpdate>,
    topic_infos: Vec<TopicInfo>,
    time_range_ns: Option<(i64, i64)>,
    open_skips: SkipCounts,
    iter_skips: Mutex<SkipCounts>,
    issue: Option<Unusable>,
}

impl std::fmt::Debug for LogReader {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("LogReader")
            .field("path", &self.path)
            .field("topics", &self.topics)
            .field("clouds", &self.clouds.len())
            .finish_non_exhaustive()
    }
}

fn ns(t: u64) -> i64 {
    i64::try_from(t).unwrap_or(i64::MAX)
}

/// Messages of the three occ topics as they are found while scanning.
struct Collector<'a> {
    topics: &'a LogTopics,
    tf: TfBuffer,
    raw_boxes: Vec<RawBoxes>,
    skips: SkipCounts,
}

impl Collector<'_> {
    fn take_tf(&mut self, schema: &str, log_time_ns: i64, data: &[u8]) {
        let transforms = if schema == ros2::TF_MESSAGE {
            ros2::from_cdr::<ros2::TfMessage>(data)
                .map(|m| ros2::frame_transforms(&m, &self.topics.world_frame))
        } else if schema == FRAME_TRANSFORMS {
            fg::FrameTransforms::decode(data)
                .map(|m| m.transforms)
                .map_err(|e| e.to_string())
        } else {
            fg::FrameTransform::decode(data)
                .map(|m| vec![m])
                .map_err(|e| e.to_string())
        };
        let transforms = match transforms {
            Ok(t) => t,
            Err(e) => {
                warn!(topic = %self.topics.tf, log_time_ns, error = %e, "skipping malformed transform message");
                self.skips.transforms_unreadable += 1;
                return;
            }
        };
        for t in transforms {
            let time_ns = t.timestamp.as_ref().map_or(log_time_ns, ns_from_timestamp);
            match pose_from_parts(t.translation.as_ref(), t.rotation.as_ref()) {
                Some(p) => self
                    .tf
                    .insert(&t.parent_frame_id, &t.child_frame_id, time_ns, p),
                None => {
                    warn!(topic = %self.topics.tf, log_time_ns, parent = %t.parent_frame_id, child = %t.child_frame_id, "skipping non-finite transform");
                    self.skips.transforms_unreadable += 1;
                }
            }
        }
    }

    fn take_boxes(&mut self, log_time_ns: i64, data: &[u8]) {
        let update = match fg::SceneUpdate::decode(data) {
            Ok(u) => u,
            Err(e) => {
                warn!(topic = %self.topics.boxes, log_time_ns, error = %e, "skipping malformed SceneUpdate");
                self.skips.scene_updates_unreadable += 1;
                return;
            }
        };
        let time_ns = update
            .entities
            .iter()
            .find_map(|e| e.timestamp.as_ref())
            .map_or(log_time_ns, ns_from_timestamp);
        let mut boxes = Vec::new();
        for e in &update.entities {
            let label = e
                .metadata
                .iter()
                .find(|kv| kv.key == "label")
                .map_or(String::new(), |kv| kv.value.clone());
            for (k, cube) in e.cubes.iter().enumerate() {
                let pose = pose_from_fg(cube.pose.as_ref());
                let size = cube.size.map(|s| Vector3::new(s.x, s.y, s.z));
                match (pose, size) {
                    (Some(frame_from_box), Some(size_m))
                        if size_m.iter().all(|v| v.is_finite() && *v >= 0.0) =>
                    {
                        let id = if k == 0 {
                            e.id.clone()
                        } else {
                            format!("{}#{k}", e.id)
                        };
                        boxes.push((
                            e.frame_id.clone(),
                            ObjectBox {
                                id,
                                label: label.clone(),
                                frame_from_box,
                                size_m,
                            },
                        ));
                    }
                    _ => {
                        warn!(topic = %self.topics.boxes, log_time_ns, id = %e.id, "skipping box with missing or non-finite pose or size");
                        self.skips.boxes_unreadable += 1;
                    }
                }
            }
        }
        self.raw_boxes.push(RawBoxes { time_ns, boxes });
    }
}

impl LogReader {
    /// Opens a log and checks that occ can use it: point clouds on `topics.points`,
    /// the right schemas, and a transform chain from the world frame to the sensor
    /// frame (or to the first cloud's frame).
    pub fn open(path: &Path, topics: &LogTopics) -> Result<LogReader, LogError> {
        Self::open_with(path, topics, ReadOptions::default())
    }

    /// [`LogReader::open`] with explicit tolerances.
    pub fn open_with(
        path: &Path,
        topics: &LogTopics,
        options: ReadOptions,
    ) -> Result<LogReader, LogError> {
        let reader = Self::open_unchecked(path, topics, options)?;
        if let Some(issue) = reader.issue.clone() {
            return Err(issue.into_error(path));
        }
        Ok(reader)
    }

    /// Opens a log that is a readable MCAP file, without requiring occ's content (for
    /// inspection). What is missing is reported by [`LogReader::check_usable`].
    pub fn open_unchecked(
        path: &Path,
        topics: &LogTopics,
        options: ReadOptions,
    ) -> Result<LogReader, LogError> {
        let io_err = |source| LogError::Io {
            path: path.to_path_buf(),
            source,
        };
        let file = File::open(path).map_err(io_err)?;
        let len = file.metadata().map_err(io_err)?.len();
        let bytes = if len == 0 {
            Bytes::Empty
        } else {
            // SAFETY: the map is read-only and private to this reader. Another process
            // truncating or rewriting the file while it is open is undefined behaviour
            // of any mmap; logs are written once and then only read, and that is the
            // documented contract of `LogReader`.
            Bytes::Mapped(unsafe { Mmap::map(&file) }.map_err(io_err)?)
        };
        Self::from_bytes(path, bytes, topics, options)
    }

    /// [`LogReader::open_unchecked`] of a log held in memory; `name` stands for its path in
    /// errors (the fuzz targets in `fuzz/` read their inputs this way).
    pub fn open_bytes_unchecked(
        name: &Path,
        log: Vec<u8>,
        topics: &LogTopics,
        options: ReadOptions,
    ) -> Result<LogReader, LogError> {
        let bytes = if log.is_empty() {
            Bytes::Empty
        } else {
            Bytes::Owned(log)
        };
        Self::from_bytes(name, bytes, topics, options)
    }

    fn from_bytes(
        path: &Path,
        bytes: Bytes,
        topics: &LogTopics,
        options: ReadOptions,
    ) -> Result<LogReader, LogError> {
        let buf = bytes.as_slice();
        let corrupt = |where_: &str, reason: String| LogError::Corrupt {
            path: path.to_path_buf(),
            where_: where_.to_string(),
            reason,
        };
        if !buf.starts_with(mcap::MAGIC) {
            let head: Vec<String> = buf.iter().take(8).map(|b| format!("{b:02x}")).collect();
            return Err(LogError::NotMcap {
                path: path.to_path_buf(),
                reason: format!(
                    "{} bytes, starting with [{}] instead of the MCAP magic",
                    buf.len(),
                    head.join(" ")
                ),
            });
        }
        if buf.len() < 2 * mcap::MAGIC.len() || !buf.ends_with(mcap::MAGIC) {
            return Err(corrupt(
                "end of file",
                format!(
                    "{} bytes and no MCAP end magic: the file is truncated or its writer did not finish; occ does not read partial logs",
                    buf.len()
                ),
            ));
        }
        crate::scan::check_framing(buf).map_err(|e| corrupt(&e.where_, e.reason))?;
        let summary = crate::scan::no_panic(|| mcap::Summary::read(buf))
            .map_err(|reason| corrupt("summary", reason))?
            .map_err(|e| corrupt("summary", e.to_string()))?;

        let mut collector = Collector {
            topics,
            tf: TfBuffer::new(options.pose_tolerance_ns),
            raw_boxes: Vec::new(),
            skips: SkipCounts::default(),
        };
        let mut clouds = Vec::new();
        let mut owned_clouds = Vec::new();
        let mut cloud_channels = BTreeSet::new();
        let mut ros_clouds = false;
        let mut channel_infos: BTreeMap<u16, TopicInfo> = BTreeMap::new();
        let mut time_range_ns = None;
        let mut issue = None;

        let indexed = summary.as_ref().filter(|s| !s.chunk_indexes.is_empty());
        let scanned = crate::scan::no_panic(|| -> Result<(), LogError> {
            match indexed {
                Some(summary) => {
                    for (id, ch) in &summary.channels {
                        channel_infos.insert(*id, topic_info(ch, 0));
                    }
                    if let Some(stats) = &summary.stats {
                        for (id, n) in &stats.channel_message_counts {
                            if let Some(info) = channel_infos.get_mut(id) {
                                info.message_count = *n;
                            }
                        }
                        if stats.message_count > 0 {
                            time_range_ns =
                                Some((ns(stats.message_start_time), ns(stats.message_end_time)));
                        }
                    }
                    let kinds = classify(&channel_infos, topics, &mut issue);
                    cloud_channels = kinds.clouds.clone();
                    ros_clouds = kinds.ros_clouds;
                    // Chunks in time order, so that equal log times keep file order.
                    let mut order: Vec<usize> = (0..summary.chunk_indexes.len()).collect();
                    order.sort_by_key(|&i| {
                        summary
                            .chunk_indexes
                            .get(i)
                            .map(|c| (c.message_start_time, c.chunk_start_offset))
                    });
                    let mut counted: BTreeMap<u16, u64> = BTreeMap::new();
                    for &ci in &order {
                        let Some(index) = summary.chunk_indexes.get(ci) else {
                            continue;
                        };
                        let where_ = || {
                            format!(
                                "chunk at byte {} (log times {}..{} ns)",
                                index.chunk_start_offset,
                                index.message_start_time,
                                index.message_end_time
                            )
                        };
                        let chans: BTreeSet<u16> =
                            index.message_index_offsets.keys().copied().collect();
                        let needs_stream = chans.is_empty()
                            || chans
                                .iter()
                                .any(|c| kinds.tf.contains_key(c) || kinds.boxes.contains(c));
                        if needs_stream {
                            let chunk = crate::scan::chunk_messages(
                                buf,
                                index.chunk_start_offset,
                                index.chunk_length,
                            )
                            .map_err(|reason| corrupt(&where_(), reason))?;
                            let mut ordinal = 0usize;
                            for m in &chunk.messages {
                                let id = known_channel(summary, m.channel_id)
                                    .map_err(|reason| corrupt(&where_(), reason))?;
                                let t = ns(m.log_time);
                                *counted.entry(id).or_default() += 1;
                                if cloud_channels.contains(&id) {
                                    clouds.push(CloudEntry {
                                        log_time_ns: t,
                                        loc: Loc::Chunk { chunk: ci, ordinal },
                                    });
                                    ordinal += 1;
                                } else if let Some(schema) = kinds.tf.get(&id) {
                                    collector.take_tf(schema, t, chunk.data(m));
                                } else if kinds.boxes.contains(&id) {
                                    collector.take_boxes(t, chunk.data(m));
                                }
                            }
                        } else if chans.iter().any(|c| cloud_channels.contains(c)) {
                            let indexes = summary
                                .read_message_indexes(buf, index)
                                .map_err(|e| corrupt(&where_(), e.to_string()))?;
                            let mut entries: Vec<(u64, u64)> = indexes
                                .iter()
                                .filter(|(ch, _)| cloud_channels.contains(&ch.id))
                                .flat_map(|(_, es)| es.iter().map(|e| (e.offset, e.log_time)))
                                .collect();
                            entries.sort_unstable();
                            for (ordinal, (_, log_time)) in entries.into_iter().enumerate() {
                                clouds.push(CloudEntry {
                                    log_time_ns: ns(log_time),
                                    loc: Loc::Chunk { chunk: ci, ordinal },
                                });
                            }
                        }
                    }
                    if summary.stats.is_none() {
                        for (id, n) in counted {
                            if let Some(info) = channel_infos.get_mut(&id) {
                                info.message_count = n;
                            }
                        }
                        time_range_ns = order
                            .iter()
                            .filter_map(|&i| summary.chunk_indexes.get(i))
                            .map(|c| (ns(c.message_start_time), ns(c.message_end_time)))
                            .reduce(|a, b| (a.0.min(b.0), a.1.max(b.1)));
                    }
                }
                None => {
                    // No chunk index: read every message in file order, once every chunk
                    // is known to decode safely (the stream's chunk reader bounds nothing).
                    if let Some((at, reason)) = crate::scan::first_bad_record(buf) {
                        return Err(corrupt(&format!("chunk at byte {at}"), reason));
                    }
                    let stream = mcap::MessageStream::new(buf)
                        .map_err(|e| corrupt("start of data", e.to_string()))?;
                    let mut kinds: Option<Kinds> = None;
                    let mut last_time = 0i64;
                    for (n_read, m) in stream.enumerate() {
                        let m = m.map_err(|e| {
                            corrupt(
                                &format!("after message {n_read} (log time {last_time} ns)"),
                                e.to_string(),
                            )
                        })?;
                        let t = ns(m.log_time);
                        last_time = t;
                        time_range_ns = Some(
                            time_range_ns.map_or((t, t), |(a, b): (i64, i64)| (a.min(t), b.max(t))),
                        );
                        if let std::collections::btree_map::Entry::Vacant(v) =
                            channel_infos.entry(m.channel.id)
                        {
                            v.insert(topic_info(&m.channel, 0));
                            issue = None;
                            kinds = Some(classify(&channel_infos, topics, &mut issue));
                        }
                        if let Some(info) = channel_infos.get_mut(&m.channel.id) {
                            info.message_count += 1;
                        }
                        let Some(k) = kinds.as_ref() else { continue };
                        if k.clouds.contains(&m.channel.id) {
                            cloud_channels.insert(m.channel.id);
                            ros_clouds = k.ros_clouds;
                            clouds.push(CloudEntry {
                                log_time_ns: t,
                                loc: Loc::Owned(owned_clouds.len()),
                            });
                            owned_clouds.push(m.data.into_owned());
                        } else if let Some(schema) = k.tf.get(&m.channel.id) {
                            collector.take_tf(schema, t, &m.data);
                        } else if k.boxes.contains(&m.channel.id) {
                            collector.take_boxes(t, &m.data);
                        }
                    }
                }
            }
            Ok(())
        })
        .map_err(|reason| corrupt("data", reason));
        scanned??;
        // Log-time order; the sort is stable, so equal times keep file order.
        clouds.sort_by_key(|c| c.log_time_ns);
        let Collector {
            mut tf,
            raw_boxes,
            mut skips,
            ..
        } = collector;
        tf.finalize();
        let boxes = resolve_boxes(raw_boxes, &tf, topics, &mut skips);
        let sensor_chain = tf.chain(&topics.world_frame, &topics.sensor_frame);
        let topic_infos: Vec<TopicInfo> = channel_infos.into_values().collect();

        let mut reader = LogReader {
            path: path.to_path_buf(),
            topics: topics.clone(),
            options,
            bytes,
            summary,
            cloud_channels,
            ros_clouds,
            clouds,
            owned_clouds,
            tf,
            sensor_chain,
            boxes,
            topic_infos,
            time_range_ns,
            open_skips: skips,
            iter_skips: Mutex::new(SkipCounts::default()),
            issue,
        };
        if reader.issue.is_none() {
            reader.issue = reader.content_issue();
        }
        debug!(path = %path.display(), clouds = reader.clouds.len(), "opened log");
        Ok(reader)
    }

    /// No clouds, or no pose chain to the sensor frame (nor to the first cloud's frame).
    fn content_issue(&self) -> Option<Unusable> {
        if self.clouds.is_empty() {
            return Some(Unusable::NoPointClouds {
                topic: self.topics.points.clone(),
                topics_present: self
                    .topic_infos
                    .iter()
                    .map(|t| {
                        format!(
                            "{} ({}, {})",
                            t.name,
                            or_none(&t.schema_name),
                            t.message_count
                        )
                    })
                    .collect(),
            });
        }
        if self.sensor_chain.is_some() {
            return None;
        }
        // The first decodable cloud's frame may have a chain of its own.
        let mut sweeps = self.sweeps();
        let first_frame = (0..self.clouds.len().min(16)).find_map(|i| {
            let data = sweeps.message_data(i).ok()?;
            let frame = self.decode_cloud_message(data.as_slice()).ok()?.frame_id;
            (!frame.is_empty()).then_some(frame)
        });
        if let Some(frame) = first_frame
            && self.tf.chain(&self.topics.world_frame, &frame).is_some()
        {
            return None;
        }
        Some(Unusable::NoPoses {
            topic: self.topics.tf.clone(),
            world_frame: self.topics.world_frame.clone(),
            sensor_frame: self.topics.sensor_frame.clone(),
            edges_present: self.tf.describe_edges(),
        })
    }

    /// One point-cloud message as a `foxglove.PointCloud`: decoded as protobuf, or, in a
    /// ROS 2 bag, as a CDR `PointCloud2` turned into occ's frame convention
    /// ([`crate::ros2`]).
    fn decode_cloud_message(&self, data: &[u8]) -> Result<fg::PointCloud, String> {
        if self.ros_clouds {
            ros2::from_cdr::<ros2::PointCloud2>(data).and_then(|c| ros2::point_cloud(&c))
        } else {
            fg::PointCloud::decode(data).map_err(|e| e.to_string())
        }
    }

    /// The clear error when the log lacks what occ needs; `Ok` for a log that
    /// [`LogReader::open`] accepts.
    pub fn check_usable(&self) -> Result<(), LogError> {
        match self.issue.clone() {
            Some(issue) => Err(issue.into_error(&self.path)),
            None => Ok(()),
        }
    }

    pub(crate) fn issue(&self) -> Option<Unusable> {
        self.issue.clone()
    }

    /// The file.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Topic and frame names.
    pub fn topics(&self) -> &LogTopics {
        &self.topics
    }

    /// The reader's tolerances.
    pub fn options(&self) -> ReadOptions {
        self.options
    }

    /// Every topic of the log with its schema and message count, by channel id.
    pub fn topic_infos(&self) -> &[TopicInfo] {
        &self.topic_infos
    }

    /// Log time of the first and last message of any topic, nanoseconds.
    pub fn time_range_ns(&self) -> Option<(i64, i64)> {
        self.time_range_ns
    }

    /// Point-cloud messages on the points topic (skipped ones included).
    pub fn cloud_count(&self) -> usize {
        self.clouds.len()
    }

    /// Log times of the point-cloud messages, in iteration order.
    pub fn cloud_log_times_ns(&self) -> impl Iterator<Item = i64> + '_ {
        self.clouds.iter().map(|c| c.log_time_ns)
    }

    /// `SceneUpdate` messages read (unreadable ones excluded).
    pub fn scene_update_count(&self) -> usize {
        self.boxes.len()
    }

    /// Every box of every `SceneUpdate`, with the update time, in the world frame.
    pub fn all_boxes(&self) -> impl Iterator<Item = (i64, &ObjectBox)> + '_ {
        self.boxes
            .iter()
            .flat_map(|u| u.boxes.iter().map(move |b| (u.time_ns, b)))
    }

    /// The time range covered by dynamic transforms (static ones hold at all times).
    pub fn tf_time_range_ns(&self) -> Option<(i64, i64)> {
        self.tf.dynamic_time_range_ns()
    }

    /// Transform edges, `parent -> child (samples)`.
    pub fn tf_edges(&self) -> Vec<String> {
        self.tf.describe_edges()
    }

    /// `world_from_frame` at `time_ns`, chained and interpolated; `None` without a chain
    /// or outside its coverage.
    pub fn world_from_frame(&self, frame: &str, time_ns: i64) -> Option<Pose> {
        self.tf.lookup(&self.topics.world_frame, frame, time_ns)
    }

    /// `world_from_sensor` at `time_ns` (see [`LogReader::world_from_frame`]).
    pub fn world_from_sensor(&self, time_ns: i64) -> Option<Pose> {
        self.tf.resolve(self.sensor_chain.as_deref()?, time_ns)
    }

    /// The boxes of the latest `SceneUpdate` at or before `time_ns`, at most
    /// `box_max_age_ns` old, in the world frame; empty when there is none.
    pub fn boxes_at(&self, time_ns: i64) -> &[ObjectBox] {
        let i = self.boxes.partition_point(|u| u.time_ns <= time_ns);
        match i.checked_sub(1).and_then(|i| self.boxes.get(i)) {
            Some(u) if time_ns - u.time_ns <= self.options.box_max_age_ns => &u.boxes,
            _ => &[],
        }
    }

    /// Skips counted so far: those at open (transforms, boxes) plus those of every
    /// sweep iteration run so far (iterating twice counts twice; see [`Sweeps::skips`]
    /// for one pass).
    pub fn skips(&self) -> SkipCounts {
        let mut s = self.open_skips;
        s.add(&lock(&self.iter_skips));
        s
    }

    /// Skips counted at open (transforms, SceneUpdates, boxes).
    pub fn open_skips(&self) -> SkipCounts {
        self.open_skips
    }

    /// Metadata records of the log, by name, in file order.
    pub fn metadata(&self) -> Result<Vec<MetadataRecord>, LogError> {
        crate::scan::no_panic(|| self.read_metadata()).map_err(|reason| LogError::Corrupt {
            path: self.path.clone(),
            where_: "metadata".into(),
            reason,
        })?
    }

    fn read_metadata(&self) -> Result<Vec<MetadataRecord>, LogError> {
        let buf = self.bytes.as_slice();
        match &self.summary {
            Some(s) if !s.metadata_indexes.is_empty() => s
                .metadata_indexes
                .iter()
                .map(|i| {
                    mcap::read::metadata(buf, i)
                        .map(|m| (m.name, m.metadata))
                        .map_err(|e| LogError::Corrupt {
                            path: self.path.clone(),
                            where_: format!("metadata {:?} at byte {}", i.name, i.offset),
                            reason: e.to_string(),
                        })
                })
                .collect(),
            _ => {
                let mut out = Vec::new();
                let reader = mcap::read::LinearReader::new(buf)
                    .map_err(|e| self.corrupt("start of data", e))?;
                for r in reader {
                    if let mcap::records::Record::Metadata(m) =
                        r.map_err(|e| self.corrupt("metadata scan", e))?
                    {
                        out.push((m.name, m.metadata));
                    }
                }
                Ok(out)
            }
        }
    }

    fn corrupt(&self, where_: &str, e: mcap::McapError) -> LogError {
        LogError::Corrupt {
            path: self.path.clone(),
            where_: where_.to_string(),
            reason: e.to_string(),
        }
    }

    /// Sweeps in log-time order, from the first.
    pub fn sweeps(&self) -> Sweeps<'_> {
        Sweeps {
            reader: self,
            next: 0,
            cache: Vec::new(),
            done: false,
            skips: SkipCounts::default(),
        }
    }

    /// Sweeps whose point-cloud message has log time `>= start_ns`, in log-time order.
    ///
    /// The first cloud is found by binary search over the index built at open; chunks
    /// before it are neither decompressed nor decoded.
    pub fn sweeps_from(&self, start_ns: i64) -> Sweeps<'_> {
        let mut s = self.sweeps();
        s.next = self.clouds.partition_point(|c| c.log_time_ns < start_ns);
        s
    }
}

fn lock(m: &Mutex<SkipCounts>) -> std::sync::MutexGuard<'_, SkipCounts> {
    m.lock().unwrap_or_else(std::sync::PoisonError::into_inner)
}

fn or_none(s: &str) -> &str {
    if s.is_empty() { "no schema" } else { s }
}

/// `id` if the summary defines that channel (a message on another is damage).
fn known_channel(summary: &mcap::Summary, id: u16) -> Result<u16, String> {
    if summary.channels.contains_key(&id) {
        Ok(id)
    } else {
        Err(format!(
            "a message on channel {id}, which the summary does not define"
        ))
    }
}

fn topic_info(ch: &mcap::Channel<'_>, count: u64) -> TopicInfo {
    TopicInfo {
        name: ch.topic.clone(),
        schema_name: ch.schema.as_ref().map_or(String::new(), |s| s.name.clone()),
        schema_encoding: ch
            .schema
            .as_ref()
            .map_or(String::new(), |s| s.encoding.clone()),
        message_encoding: ch.message_encoding.clone(),
        message_count: count,
    }
}

/// Channel ids of the occ topics with the right schema.
struct Kinds {
    clouds: BTreeSet<u16>,
    /// The clouds are ROS 2 `PointCloud2`.
    ros_clouds: bool,
    /// Channel id -> schema name (FrameTransform or FrameTransforms).
    tf: BTreeMap<u16, String>,
    boxes: BTreeSet<u16>,
}

/// Sorts channels into the occ topics; a channel of an occ topic with another schema
/// (or not protobuf) is recorded as the first issue and otherwise ignored.
fn classify(
    infos: &BTreeMap<u16, TopicInfo>,
    topics: &LogTopics,
    issue: &mut Option<Unusable>,
) -> Kinds {
    let mut k = Kinds {
        clouds: BTreeSet::new(),
        ros_clouds: false,
        tf: BTreeMap::new(),
        boxes: BTreeSet::new(),
    };
    let protobuf =
        |i: &TopicInfo| i.schema_encoding == "protobuf" && i.message_encoding == "protobuf";
    let cdr = |i: &TopicInfo| i.message_encoding == "cdr";
    let is_tf = |name: &str| name == topics.tf || name == ros2::TF_STATIC_TOPIC;
    for (id, info) in infos {
        let expected: &[&str] = if info.name == topics.points {
            &[POINT_CLOUD, ros2::POINT_CLOUD2]
        } else if is_tf(&info.name) {
            &[FRAME_TRANSFORM, FRAME_TRANSFORMS, ros2::TF_MESSAGE]
        } else if info.name == topics.boxes {
            &[SCENE_UPDATE]
        } else {
            continue;
        };
        let ros = info.schema_name == ros2::POINT_CLOUD2 || info.schema_name == ros2::TF_MESSAGE;
        let encoded = if ros { cdr(info) } else { protobuf(info) };
        if expected.contains(&info.schema_name.as_str()) && encoded {
            if info.name == topics.points {
                k.clouds.insert(*id);
                k.ros_clouds = ros;
            } else if is_tf(&info.name) {
                k.tf.insert(*id, info.schema_name.clone());
            } else {
                k.boxes.insert(*id);
            }
        } else if issue.is_none() {
            *issue = Some(Unusable::WrongSchema {
                topic: info.name.clone(),
                expected: expected.join(" or "),
                found: info.schema_name.clone(),
                encoding: info.schema_encoding.clone(),
            });
        }
    }
    k
}

/// Brings boxes into the world frame at their update time; unresolvable ones are
/// skipped and counted.
fn resolve_boxes(
    raw: Vec<RawBoxes>,
    tf: &TfBuffer,
    topics: &LogTopics,
    skips: &mut SkipCounts,
) -> Vec<BoxUpdate> {
    let mut out: Vec<BoxUpdate> = raw
        .into_iter()
        .map(|u| {
            let boxes = u
                .boxes
                .into_iter()
                .filter_map(|(frame, b)| {
                    if frame.is_empty() || frame == topics.world_frame {
                        return Some(b);
                    }
                    match tf.lookup(&topics.world_frame, &frame, u.time_ns) {
                        Some(world_from_frame) => Some(b.transformed(&world_from_frame)),
                        None => {
                            warn!(topic = %topics.boxes, time_ns = u.time_ns, id = %b.id, frame = %frame, "skipping box: no transform from its frame to world");
                            skips.boxes_unreadable += 1;
                            None
                        }
                    }
                })
                .collect();
            BoxUpdate {
                time_ns: u.time_ns,
                boxes,
            }
        })
        .collect();
    out.sort_by_key(|u| u.time_ns);
    out
}

/// Decompressed point-cloud messages of one chunk, by ordinal.
struct ChunkCache {
    chunk: usize,
    messages: Vec<Arc<Vec<u8>>>,
}

/// Sweeps in log-time order. Yields `Err` once, for a corrupt chunk, then ends.
pub struct Sweeps<'r> {
    reader: &'r LogReader,
    next: usize,
    cache: Vec<ChunkCache>,
    done: bool,
    skips: SkipCounts,
}

impl std::fmt::Debug for Sweeps<'_> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Sweeps")
            .field("next", &self.next)
            .field("done", &self.done)
            .field("skips", &self.skips)
            .finish_non_exhaustive()
    }
}

/// What one point-cloud message gave.
enum Outcome {
    Sweep(Box<Sweep>),
    Skipped,
}

impl Sweeps<'_> {
    /// Skips counted by this iteration.
    pub fn skips(&self) -> SkipCounts {
        self.skips
    }

    fn count(&mut self, f: impl Fn(&mut SkipCounts)) {
        f(&mut self.skips);
        f(&mut lock(&self.reader.iter_skips));
    }

    /// The serialized message of cloud `i`.
    fn message_data(&mut self, i: usize) -> Result<Arc<Vec<u8>>, LogError> {
        let r = self.reader;
        let entry = r.clouds.get(i).copied().ok_or_else(|| LogError::Corrupt {
            path: r.path.clone(),
            where_: format!("point cloud {i}"),
            reason: "index out of range".into(),
        })?;
        let (chunk, ordinal) = match entry.loc {
            Loc::Owned(k) => {
                return r
                    .owned_clouds
                    .get(k)
                    .map(|d| Arc::new(d.clone()))
                    .ok_or_else(|| LogError::Corrupt {
                        path: r.path.clone(),
                        where_: format!("point cloud {i}"),
                        reason: "missing in-memory message".into(),
                    });
            }
            Loc::Chunk { chunk, ordinal } => (chunk, ordinal),
        };
        if !self.cache.iter().any(|c| c.chunk == chunk) {
            let summary = r.summary.as_ref().ok_or_else(|| LogError::Corrupt {
                path: r.path.clone(),
                where_: format!("point cloud {i}"),
                reason: "no summary".into(),
            })?;
            let index = summary
                .chunk_indexes
                .get(chunk)
                .ok_or_else(|| LogError::Corrupt {
                    path: r.path.clone(),
                    where_: format!("point cloud {i}"),
                    reason: format!("no chunk index {chunk}"),
                })?;
            let where_ = format!(
                "chunk at byte {} holding {} message {i} (log time {} ns)",
                index.chunk_start_offset, r.topics.points, entry.log_time_ns
            );
            let corrupt = |reason: String| LogError::Corrupt {
                path: r.path.clone(),
                where_: where_.clone(),
                reason,
            };
            let decoded = crate::scan::chunk_messages(
                r.bytes.as_slice(),
                index.chunk_start_offset,
                index.chunk_length,
            )
            .map_err(corrupt)?;
            let mut messages = Vec::new();
            for m in &decoded.messages {
                let id = known_channel(summary, m.channel_id).map_err(corrupt)?;
                if r.cloud_channels.contains(&id) {
                    messages.push(Arc::new(decoded.data(m).to_vec()));
                }
            }
            debug!(chunk, clouds = messages.len(), "decompressed chunk");
            if self.cache.len() >= 2 {
                self.cache.remove(0);
            }
            self.cache.push(ChunkCache { chunk, messages });
        }
        self.cache
            .iter()
            .find(|c| c.chunk == chunk)
            .and_then(|c| c.messages.get(ordinal).cloned())
            .ok_or_else(|| LogError::Corrupt {
                path: r.path.clone(),
                where_: format!("point cloud {i} (log time {} ns)", entry.log_time_ns),
                reason: format!(
                    "chunk {chunk} has no point cloud number {ordinal}, against its message index"
                ),
            })
    }

    fn process(&mut self, i: usize) -> Result<Outcome, LogError> {
        let r = self.reader;
        let data = self.message_data(i)?;
        let log_time_ns = r.clouds.get(i).map_or(0, |c| c.log_time_ns);
        let topic = &r.topics.points;
        let cloud = match r.decode_cloud_message(data.as_slice()) {
            Ok(c) => c,
            Err(e) => {
                warn!(%topic, index = i, log_time_ns, error = %e, "skipping malformed PointCloud");
                self.count(|s| s.clouds_malformed += 1);
                return Ok(Outcome::Skipped);
            }
        };
        let time_ns = cloud
            .timestamp
            .as_ref()
            .map_or(log_time_ns, ns_from_timestamp);
        let decoded = match decode_cloud(&cloud) {
            Ok(d) => d,
            Err(fault) => {
                warn!(%topic, index = i, time_ns, fault = ?fault, "skipping PointCloud");
                match fault {
                    CloudFault::XyzField(_) => self.count(|s| s.clouds_bad_xyz += 1),
                    CloudFault::Stride(_) => self.count(|s| s.clouds_bad_stride += 1),
                    CloudFault::Pose => self.count(|s| s.clouds_malformed += 1),
                }
                return Ok(Outcome::Skipped);
            }
        };
        if decoded.non_finite > 0 {
            warn!(%topic, index = i, time_ns, dropped = decoded.non_finite, "dropped non-finite points");
            let n = decoded.non_finite;
            self.count(|s| s.points_non_finite += n);
        }
        if decoded.points.is_empty() {
            warn!(%topic, index = i, time_ns, "skipping empty sweep");
            self.count(|s| s.sweeps_empty += 1);
            return Ok(Outcome::Skipped);
        }
        let frame = if cloud.frame_id.is_empty() {
            r.topics.sensor_frame.as_str()
        } else {
            cloud.frame_id.as_str()
        };
        let mut points = decoded.points;
        let world_from_sensor = if frame == r.topics.sensor_frame {
            r.world_from_sensor(time_ns)
        } else if r.sensor_chain.is_some() {
            // Bring the points from the cloud's frame into the sensor frame.
            match (
                r.world_from_sensor(time_ns),
                r.world_from_frame(frame, time_ns),
            ) {
                (Some(ws), Some(wf)) => {
                    let sensor_from_frame = ws.inverse() * wf;
                    for p in &mut points {
                        let q = sensor_from_frame
                            * Point3::new(f64::from(p[0]), f64::from(p[1]), f64::from(p[2]));
                        *p = [q.x as f32, q.y as f32, q.z as f32];
                    }
                    Some(ws)
                }
                _ => None,
            }
        } else {
            // No sensor frame in the log: the cloud's frame is the sensor frame.
            r.world_from_frame(frame, time_ns)
        };
        let Some(world_from_sensor) = world_from_sensor else {
            warn!(%topic, index = i, time_ns, frame, "skipping sweep: no pose at its time");
            self.count(|s| s.sweeps_without_pose += 1);
            return Ok(Outcome::Skipped);
        };
        debug!(%topic, index = i, time_ns, points = points.len(), "sweep");
        Ok(Outcome::Sweep(Box::new(Sweep {
            index: i as u64,
            time_ns,
            points_sensor: points,
            intensity: decoded.intensity,
            world_from_sensor,
            boxes: r.boxes_at(time_ns).to_vec(),
        })))
    }
}

impl Iterator for Sweeps<'_> {
    type Item = Result<Sweep, LogError>;

    fn next(&mut self) -> Option<Self::Item> {
        while !self.done && self.next < self.reader.clouds.len() {
            let i = self.next;
            self.next += 1;
            match self.process(i) {
                Ok(Outcome::Sweep(s)) => return Some(Ok(*s)),
                Ok(Outcome::Skipped) => {}
                Err(e) => {
                    self.done = true;
                    return Some(Err(e));
                }
            }
        }
        None
    }
}

impl std::iter::FusedIterator for Sweeps<'_> {}
