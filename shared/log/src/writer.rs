//! Writing MCAP logs with Foxglove protobuf schemas.

use std::collections::BTreeMap;
use std::fs::File;
use std::io::{BufWriter, Seek, Write};
use std::path::Path;

use foxglove::Encode;
use foxglove::messages as fg;
use foxglove::messages::packed_element_field::NumericType;
use occ_geom::{ObjectBox, Pose};
use tracing::debug;

use crate::convert::{fg_pose, timestamp_from_ns};
use crate::{LogError, LogTopics};

/// The `library` string in the MCAP header. Fixed (no build or host information), so
/// that the same content gives the same bytes.
const LIBRARY: &str = concat!("occ-log/", env!("CARGO_PKG_VERSION"));

/// One registered topic: its schema name and MCAP channel, and the next sequence number.
#[derive(Debug)]
struct TopicChannel {
    schema_name: String,
    channel_id: u16,
    next_sequence: u32,
}

/// Writes an occ log: MCAP, zstd-compressed chunks, Foxglove protobuf schemas.
///
/// The output is byte-deterministic: the same calls in the same order give the same
/// bytes (no wall-clock time, single-threaded compression, fixed header).
///
/// Call [`LogWriter::finish`] to write the summary and indexes. A writer dropped
/// without `finish` still tries to write them, but errors are then lost.
pub struct LogWriter<W: Write + Seek> {
    mcap: mcap::Writer<W>,
    topics: LogTopics,
    format: LogFormat,
    channels: BTreeMap<String, TopicChannel>,
    buf: Vec<u8>,
}

/// What a [`LogWriter`] writes sweeps and transforms as.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub enum LogFormat {
    /// `foxglove.PointCloud` and `foxglove.FrameTransform` (protobuf), occ's frames.
    #[default]
    Foxglove,
    /// A ROS 2 bag: `sensor_msgs/msg/PointCloud2` and `tf2_msgs/msg/TFMessage` (CDR) in
    /// ROS's frames (REP 103, [`crate::ros2`]); transforms between two body frames go to
    /// `/tf_static`. Boxes stay `foxglove.SceneUpdate`.
    Ros2,
}

/// Writes `data` on `channel` at `log_time` (also its publish time), the channel's next
/// sequence number.
fn send<W: Write + Seek>(
    mcap: &mut mcap::Writer<W>,
    channel: &mut TopicChannel,
    topic: &str,
    log_time: u64,
    data: &[u8],
) -> Result<(), LogError> {
    let header = mcap::records::MessageHeader {
        channel_id: channel.channel_id,
        sequence: channel.next_sequence,
        log_time,
        publish_time: log_time,
    };
    channel.next_sequence = channel.next_sequence.wrapping_add(1);
    mcap.write_to_known_channel(&header, data)
        .map_err(|source| LogError::Write {
            what: format!("message on {topic} at {log_time} ns"),
            source,
        })
}

impl<W: Write + Seek> std::fmt::Debug for LogWriter<W> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("LogWriter")
            .field("topics", &self.topics)
            .field("channels", &self.channels)
            .finish_non_exhaustive()
    }
}

impl LogWriter<BufWriter<File>> {
    /// Creates (or truncates) the file at `path` and starts a log in it.
    pub fn create(path: &Path, topics: &LogTopics) -> Result<Self, LogError> {
        let file = File::create(path).map_err(|source| LogError::Io {
            path: path.to_path_buf(),
            source,
        })?;
        Self::new(BufWriter::new(file), topics)
    }
}

impl<W: Write + Seek> LogWriter<W> {
    /// Starts a log on a seekable stream.
    pub fn new(w: W, topics: &LogTopics) -> Result<Self, LogError> {
        let options = mcap::WriteOptions::new()
            .compression(Some(mcap::Compression::Zstd))
            // Multi-threaded zstd output depends on the worker count, which defaults to
            // the host's CPU count; one thread keeps the bytes identical across hosts.
            .compression_threads(0)
            .library(LIBRARY)
            .profile("");
        Self::with_options(w, topics, options)
    }

    /// Starts a log whose chunks are neither compressed nor checksummed (CRC 0, which the
    /// format reads as "not computed"): the fuzz seeds of `fuzz/`, where a mutation inside
    /// a chunk should reach the record decoding instead of failing the CRC.
    pub fn new_plain(w: W, topics: &LogTopics) -> Result<Self, LogError> {
        let options = mcap::WriteOptions::new()
            .compression(None)
            .calculate_chunk_crcs(false)
            .calculate_data_section_crc(false)
            .calculate_summary_section_crc(false)
            .library(LIBRARY)
            .profile("");
        Self::with_options(w, topics, options)
    }

    fn with_options(
        w: W,
        topics: &LogTopics,
        options: mcap::WriteOptions,
    ) -> Result<Self, LogError> {
        let mcap = mcap::Writer::with_options(w, options).map_err(|source| LogError::Write {
            what: "MCAP header".into(),
            source,
        })?;
        Ok(Self {
            mcap,
            topics: topics.clone(),
            format: LogFormat::Foxglove,
            channels: BTreeMap::new(),
            buf: Vec::new(),
        })
    }

    /// The topic and frame names this writer uses.
    /// Writes sweeps and transforms as `format` from now on (before the first message).
    pub fn with_format(mut self, format: LogFormat) -> Self {
        self.format = format;
        self
    }

    /// Writes one CDR message (its encapsulation header included) on `topic`, registering
    /// the topic with the ROS 2 schema `schema_name` (`ros2msg` `definition`) on first use.
    fn write_cdr(
        &mut self,
        topic: &str,
        time_ns: i64,
        schema_name: &str,
        definition: &str,
        data: &[u8],
    ) -> Result<(), LogError> {
        let log_time = u64::try_from(time_ns).map_err(|_| LogError::NegativeTime {
            topic: topic.to_string(),
            time_ns,
        })?;
        if !self.channels.contains_key(topic) {
            let schema_id = self
                .mcap
                .add_schema(schema_name, "ros2msg", definition.as_bytes())
                .map_err(|source| LogError::Write {
                    what: format!("schema {schema_name} for topic {topic}"),
                    source,
                })?;
            let channel_id = self
                .mcap
                .add_channel(schema_id, topic, "cdr", &BTreeMap::new())
                .map_err(|source| LogError::Write {
                    what: format!("channel for topic {topic}"),
                    source,
                })?;
            self.channels.insert(
                topic.to_string(),
                TopicChannel {
                    schema_name: schema_name.to_string(),
                    channel_id,
                    next_sequence: 0,
                },
            );
        }
        let Some(channel) = self.channels.get_mut(topic) else {
            return Ok(());
        };
        if channel.schema_name != schema_name {
            return Err(LogError::TopicSchemaConflict {
                topic: topic.to_string(),
                registered: channel.schema_name.clone(),
                attempted: schema_name.to_string(),
            });
        }
        send(&mut self.mcap, channel, topic, log_time, data)
    }

    fn cdr_error(topic: &str, schema: &str, reason: String) -> LogError {
        LogError::Encode {
            topic: topic.to_string(),
            schema: schema.to_string(),
            reason,
        }
    }

    pub fn topics(&self) -> &LogTopics {
        &self.topics
    }

    /// Writes any Foxglove message on `topic` at `time_ns` (log time = publish time).
    ///
    /// The schema and channel are registered on the first message of a topic; a later
    /// message of another schema on the same topic is refused.
    pub fn write_message<M: Encode>(
        &mut self,
        topic: &str,
        time_ns: i64,
        message: &M,
    ) -> Result<(), LogError> {
        let log_time = u64::try_from(time_ns).map_err(|_| LogError::NegativeTime {
            topic: topic.to_string(),
            time_ns,
        })?;
        let schema = M::get_schema();
        let schema_name = schema.as_ref().map_or(String::new(), |s| s.name.clone());
        let channel = match self.channels.get_mut(topic) {
            Some(c) => {
                if c.schema_name != schema_name {
                    return Err(LogError::TopicSchemaConflict {
                        topic: topic.to_string(),
                        registered: c.schema_name.clone(),
                        attempted: schema_name,
                    });
                }
                c
            }
            None => {
                let schema_id = match &schema {
                    Some(s) => self
                        .mcap
                        .add_schema(&s.name, &s.encoding, &s.data)
                        .map_err(|source| LogError::Write {
                            what: format!("schema {} for topic {topic}", s.name),
                            source,
                        })?,
                    None => 0,
                };
                let channel_id = self
                    .mcap
                    .add_channel(
                        schema_id,
                        topic,
                        &M::get_message_encoding(),
                        &BTreeMap::new(),
                    )
                    .map_err(|source| LogError::Write {
                        what: format!("channel for topic {topic}"),
                        source,
                    })?;
                debug!(topic, schema = %schema_name, channel_id, "registered channel");
                self.channels
                    .entry(topic.to_string())
                    .or_insert(TopicChannel {
                        schema_name: schema_name.clone(),
                        channel_id,
                        next_sequence: 0,
                    })
            }
        };
        self.buf.clear();
        if let Some(n) = message.encoded_len() {
            self.buf.reserve(n);
        }
        message
            .encode(&mut self.buf)
            .map_err(|e| LogError::Encode {
                topic: topic.to_string(),
                schema: schema_name.clone(),
                reason: e.to_string(),
            })?;
        send(&mut self.mcap, channel, topic, log_time, &self.buf)?;
        debug!(topic, time_ns, bytes = self.buf.len(), "wrote message");
        Ok(())
    }

    fn timestamp(&self, topic: &str, time_ns: i64) -> Result<fg::Timestamp, LogError> {
        if time_ns < 0 {
            return Err(LogError::NegativeTime {
                topic: topic.to_string(),
                time_ns,
            });
        }
        timestamp_from_ns(time_ns).ok_or_else(|| LogError::TimeOutOfRange {
            topic: topic.to_string(),
            time_ns,
        })
    }

    /// `foxglove.FrameTransform` on `topics.tf`: `parent_frame -> child_frame`, i.e. the
    /// pose of the child in the parent (`parent_from_child`).
    pub fn write_transform(
        &mut self,
        time_ns: i64,
        parent_frame: &str,
        child_frame: &str,
        parent_from_child: &Pose,
    ) -> Result<(), LogError> {
        let topic = self.topics.tf.clone();
        let timestamp = self.timestamp(&topic, time_ns)?;
        let p = fg_pose(parent_from_child);
        if !p
            .position
            .iter()
            .flat_map(|v| [v.x, v.y, v.z])
            .chain(p.orientation.iter().flat_map(|q| [q.x, q.y, q.z, q.w]))
            .all(f64::is_finite)
        {
            return Err(LogError::InvalidInput {
                topic,
                time_ns,
                reason: format!("transform {parent_frame} -> {child_frame} is not finite"),
            });
        }
        if self.format == LogFormat::Ros2 {
            let world = self.topics.world_frame.clone();
            let t = crate::ros2::ros_transform(
                time_ns,
                parent_frame,
                child_frame,
                parent_from_child,
                &world,
            );
            let message = crate::ros2::TfMessage {
                transforms: vec![t],
            };
            let schema = crate::ros2::TF_MESSAGE;
            let topic = if parent_frame == world {
                topic
            } else {
                crate::ros2::TF_STATIC_TOPIC.to_string()
            };
            let data =
                crate::ros2::to_cdr(&message).map_err(|e| Self::cdr_error(&topic, schema, e))?;
            return self.write_cdr(
                &topic,
                time_ns,
                schema,
                crate::ros2::TF_MESSAGE_DEFINITION,
                &data,
            );
        }
        let msg = fg::FrameTransform {
            timestamp: Some(timestamp),
            parent_frame_id: parent_frame.to_string(),
            child_frame_id: child_frame.to_string(),
            translation: p.position,
            rotation: p.orientation,
        };
        self.write_message(&topic, time_ns, &msg)
    }

    /// `foxglove.PointCloud` on `topics.points`: float32 x, y, z (and float32 intensity
    /// when given), stride 12 or 16, in `frame_id`, identity pose. Points are written as
    /// given (non-finite values included; the reader drops and counts them).
    pub fn write_points(
        &mut self,
        time_ns: i64,
        frame_id: &str,
        points: &[[f32; 3]],
        intensity: Option<&[f32]>,
    ) -> Result<(), LogError> {
        let topic = self.topics.points.clone();
        let timestamp = self.timestamp(&topic, time_ns)?;
        if let Some(i) = intensity
            && i.len() != points.len()
        {
            return Err(LogError::InvalidInput {
                topic,
                time_ns,
                reason: format!("{} intensities for {} points", i.len(), points.len()),
            });
        }
        if self.format == LogFormat::Ros2 {
            let cloud = crate::ros2::ros_point_cloud(time_ns, frame_id, points, intensity);
            let schema = crate::ros2::POINT_CLOUD2;
            let data =
                crate::ros2::to_cdr(&cloud).map_err(|e| Self::cdr_error(&topic, schema, e))?;
            return self.write_cdr(
                &topic,
                time_ns,
                schema,
                crate::ros2::POINT_CLOUD2_DEFINITION,
                &data,
            );
        }
        let field = |name: &str, offset: u32| fg::PackedElementField {
            name: name.to_string(),
            offset,
            r#type: NumericType::Float32 as i32,
        };
        let mut fields = vec![field("x", 0), field("y", 4), field("z", 8)];
        let stride: u32 = if intensity.is_some() {
            fields.push(field("intensity", 12));
            16
        } else {
            12
        };
        let mut data = Vec::with_capacity(points.len() * stride as usize);
        for (k, p) in points.iter().enumerate() {
            for v in p {
                data.extend_from_slice(&v.to_le_bytes());
            }
            if let Some(i) = intensity.and_then(|i| i.get(k)) {
                data.extend_from_slice(&i.to_le_bytes());
            }
        }
        let msg = fg::PointCloud {
            timestamp: Some(timestamp),
            frame_id: frame_id.to_string(),
            pose: Some(fg_pose(&Pose::identity())),
            point_stride: stride,
            fields,
            data: data.into(),
        };
        self.write_message(&topic, time_ns, &msg)
    }

    /// `foxglove.SceneUpdate` on `topics.boxes`: one `SceneEntity` per box (id = box id,
    /// `frame_id`, timestamp, metadata key `label`), each with one `CubePrimitive`
    /// (pose = `frame_from_box`, size = `size_m`).
    pub fn write_boxes(
        &mut self,
        time_ns: i64,
        frame_id: &str,
        boxes: &[ObjectBox],
    ) -> Result<(), LogError> {
        let topic = self.topics.boxes.clone();
        let timestamp = self.timestamp(&topic, time_ns)?;
        let entities = boxes
            .iter()
            .map(|b| fg::SceneEntity {
                timestamp: Some(timestamp),
                frame_id: frame_id.to_string(),
                id: b.id.clone(),
                lifetime: None,
                frame_locked: false,
                metadata: vec![fg::KeyValuePair {
                    key: "label".into(),
                    value: b.label.clone(),
                }],
                cubes: vec![fg::CubePrimitive {
                    pose: Some(fg_pose(&b.frame_from_box)),
                    size: Some(fg::Vector3 {
                        x: b.size_m.x,
                        y: b.size_m.y,
                        z: b.size_m.z,
                    }),
                    color: Some(label_color(&b.label)),
                }],
                ..Default::default()
            })
            .collect();
        let msg = fg::SceneUpdate {
            deletions: Vec::new(),
            entities,
        };
        self.write_message(&topic, time_ns, &msg)
    }

    /// Writes an MCAP Metadata record named `name`.
    pub fn write_metadata(
        &mut self,
        name: &str,
        entries: &BTreeMap<String, String>,
    ) -> Result<(), LogError> {
        self.mcap
            .write_metadata(&mcap::records::Metadata {
                name: name.to_string(),
                metadata: entries.clone(),
            })
            .map_err(|source| LogError::Write {
                what: format!("metadata {name:?}"),
                source,
            })
    }

    /// Writes the summary (schemas, channels, statistics, chunk and metadata indexes)
    /// and the footer, flushes, and returns the stream.
    pub fn finish(mut self) -> Result<W, LogError> {
        self.mcap.finish().map_err(|source| LogError::Write {
            what: "summary and footer".into(),
            source,
        })?;
        let mut w = self.mcap.into_inner();
        w.flush().map_err(|source| LogError::Write {
            what: "final flush".into(),
            source: mcap::McapError::Io(source),
        })?;
        Ok(w)
    }
}

/// A fixed colour per label, so boxes are told apart in Foxglove.
fn label_color(label: &str) -> fg::Color {
    let (r, g, b) = match label {
        "car" | "vehicle" => (0.2, 0.6, 1.0),
        "pedestrian" => (1.0, 0.4, 0.2),
        "building" => (0.6, 0.6, 0.6),
        "cyclist" | "bicycle" => (0.9, 0.9, 0.2),
        _ => (0.3, 0.9, 0.3),
    };
    fg::Color { r, g, b, a: 0.5 }
}
