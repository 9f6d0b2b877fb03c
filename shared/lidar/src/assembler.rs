//! Packets to sweeps: one sweep per rotation (frame id), with the counters of everything that
//! went wrong on the way.

use crate::error::MetadataError;
use crate::metadata::SensorMetadata;
use crate::packet::{Packet, Reject, XyzLut};

/// One return of one beam, in the sensor frame of the vendor (x forward, y left, z up; the
/// metadata's `lidar_to_sensor_transform` applied).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Point {
    /// Forward, metres.
    pub x_m: f32,
    /// Left, metres.
    pub y_m: f32,
    /// Up, metres.
    pub z_m: f32,
    /// Range as measured (beam origin to target), millimetres.
    pub range_mm: u32,
    /// Signal photons where the profile carries them, else the reflectivity.
    pub intensity: u16,
    /// Calibrated reflectivity, 0..=255.
    pub reflectivity: u8,
    /// Beam (row) index, 0 = the highest beam.
    pub beam: u16,
    /// Measurement id (column) within the rotation.
    pub column: u16,
    /// The column's timestamp from the sensor's clock, nanoseconds.
    pub time_ns: u64,
}

/// One rotation's points.
#[derive(Clone, Debug, PartialEq)]
pub struct Sweep {
    /// The sensor's frame id (rotation counter; wraps at 65536).
    pub frame_id: u16,
    /// Points with a return (range > 0), ordered by column, then beam.
    pub points: Vec<Point>,
    /// Arrival time of the sweep's first packet, nanoseconds (capture or socket clock).
    pub first_arrival_ns: u64,
    /// Arrival time of the sweep's last packet, nanoseconds.
    pub last_arrival_ns: u64,
    /// Earliest valid column timestamp, nanoseconds (sensor clock); 0 with no valid column.
    pub sensor_start_ns: u64,
    /// Latest valid column timestamp, nanoseconds (sensor clock); 0 with no valid column.
    pub sensor_end_ns: u64,
    /// Packets inside the column window that made it into the sweep.
    pub packets_received: u32,
    /// Packets a full rotation has inside the column window.
    pub packets_expected: u32,
}

impl Sweep {
    /// Whether every packet of the rotation arrived.
    pub fn is_complete(&self) -> bool {
        self.packets_received == self.packets_expected
    }
}

/// What the assembler saw and skipped. Every datagram pushed is counted exactly once in
/// `packets`, `foreign`, `malformed`, `duplicated` or `late`.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Counters {
    /// Lidar packets that went into a sweep.
    pub packets: u64,
    /// Datagrams not for this sensor: another port, not UDP or not IP (capture input), another
    /// serial number or initialization id.
    pub foreign: u64,
    /// Datagrams of the wrong size, packet type or measurement ids.
    pub malformed: u64,
    /// Packets never received: holes in the measurement ids of an emitted sweep and whole
    /// rotations skipped by the frame id. A packet that arrives after its sweep was emitted
    /// stays counted here (and in `late`).
    pub lost: u64,
    /// Packets received a second time (same frame id and first measurement id); skipped.
    pub duplicated: u64,
    /// Packets that arrived after a packet that follows them (in their own rotation, or after
    /// the next rotation began).
    pub reordered: u64,
    /// Reordered packets that arrived after their sweep was emitted; skipped.
    pub late: u64,
    /// Columns whose status says invalid; their pixels are skipped.
    pub invalid_columns: u64,
    /// Sweeps emitted.
    pub sweeps: u64,
    /// Sweeps emitted with packets missing.
    pub partial_sweeps: u64,
}

/// The rotation being filled.
#[derive(Debug)]
struct Open {
    frame_id: u16,
    /// Points of each packet slot (`first_column / columns_per_packet`).
    slots: Vec<Option<Vec<Point>>>,
    received: usize,
    highest_slot: usize,
    /// The first slot that arrived, where this is the first rotation since the start (slots
    /// before it were never sent to us, not lost).
    start_slot: Option<usize>,
    first_arrival_ns: u64,
    last_arrival_ns: u64,
    sensor_start_ns: u64,
    sensor_end_ns: u64,
}

/// One packet's contents, decoded before the assembler's state is touched.
#[derive(Debug)]
struct Decoded {
    frame_id: u16,
    slot: usize,
    points: Vec<Point>,
    invalid_columns: u64,
    /// (earliest, latest) valid column timestamp.
    sensor_ns: Option<(u64, u64)>,
}

fn decode(meta: &SensorMetadata, lut: &XyzLut, packet: &Packet<'_>) -> Decoded {
    let mut points = Vec::with_capacity(meta.columns_per_packet * meta.pixels_per_column);
    let mut invalid_columns = 0;
    let mut sensor_ns: Option<(u64, u64)> = None;
    for i in 0..meta.columns_per_packet {
        let Some(column) = packet.column(i) else {
            continue;
        };
        if !column.valid {
            invalid_columns += 1;
            continue;
        }
        let t = column.timestamp_ns;
        sensor_ns = Some(sensor_ns.map_or((t, t), |(a, b)| (a.min(t), b.max(t))));
        let col16 = u16::try_from(column.measurement_id).unwrap_or(u16::MAX);
        for beam in 0..meta.pixels_per_column {
            let Some(pixel) = packet.pixel(&column, beam) else {
                continue;
            };
            if pixel.range_mm == 0 {
                continue;
            }
            let Some([x, y, z]) = lut.point_m(column.measurement_id, beam, pixel.range_mm) else {
                continue;
            };
            #[allow(clippy::cast_possible_truncation)] // metres fit f32 by far
            points.push(Point {
                x_m: x as f32,
                y_m: y as f32,
                z_m: z as f32,
                range_mm: pixel.range_mm,
                intensity: pixel.intensity,
                reflectivity: pixel.reflectivity,
                beam: u16::try_from(beam).unwrap_or(u16::MAX),
                column: col16,
                time_ns: t,
            });
        }
    }
    Decoded {
        frame_id: packet.frame_id,
        slot: packet.first_column / meta.columns_per_packet.max(1),
        points,
        invalid_columns,
        sensor_ns,
    }
}

/// The last emitted rotation, to tell a late duplicate from a late reordered packet.
#[derive(Debug)]
struct Closed {
    frame_id: u16,
    received: Vec<bool>,
}

/// Assembles sweeps from lidar packets, independent of where they come from: a UDP socket, or
/// a capture through [`crate::PcapReader`].
#[derive(Debug)]
pub struct SweepAssembler {
    meta: SensorMetadata,
    lut: XyzLut,
    /// Whether each packet slot overlaps the column window.
    expected: Vec<bool>,
    expected_count: usize,
    open: Option<Open>,
    closed: Option<Closed>,
    started: bool,
    /// Consecutive packets of an older rotation; many in a row mean the sensor restarted.
    stale_run: usize,
    counters: Counters,
}

impl SweepAssembler {
    /// An assembler for the sensor `meta` describes; fails where the metadata does not pass
    /// [`SensorMetadata::validate`] (what [`SensorMetadata::from_json`] returns always does).
    pub fn new(meta: SensorMetadata) -> Result<Self, MetadataError> {
        meta.validate()?;
        let lut = XyzLut::new(&meta);
        let per_packet = meta.columns_per_packet.max(1);
        let expected: Vec<bool> = (0..meta.packets_per_frame())
            .map(|slot| {
                (slot * per_packet..((slot + 1) * per_packet).min(meta.columns_per_frame))
                    .any(|c| meta.in_window(c))
            })
            .collect();
        let expected_count = expected.iter().filter(|e| **e).count();
        Ok(Self {
            meta,
            lut,
            expected,
            expected_count,
            open: None,
            closed: None,
            started: false,
            stale_run: 0,
            counters: Counters::default(),
        })
    }

    /// The metadata the assembler decodes by.
    pub fn metadata(&self) -> &SensorMetadata {
        &self.meta
    }

    /// The counters so far.
    pub fn counters(&self) -> &Counters {
        &self.counters
    }

    /// Counts `n` datagrams that never reached the assembler because they are not UDP or not
    /// IP (a capture reader's skips), so that [`Counters::foreign`] covers them too.
    pub fn count_foreign(&mut self, n: u64) {
        self.counters.foreign += n;
    }

    /// Counts `n` frames whose headers were cut or inconsistent below UDP.
    pub fn count_malformed(&mut self, n: u64) {
        self.counters.malformed += n;
    }

    /// Feeds one UDP datagram with its destination port: datagrams for another port are
    /// counted as foreign and skipped.
    pub fn push_udp(&mut self, dst_port: u16, payload: &[u8], arrival_ns: u64) -> Option<Sweep> {
        if dst_port != self.meta.udp_port_lidar {
            self.counters.foreign += 1;
            return None;
        }
        self.push(payload, arrival_ns)
    }

    /// Feeds one lidar datagram (the UDP payload) that arrived at `arrival_ns`. Returns the
    /// previous rotation's sweep when this packet begins a new rotation.
    pub fn push(&mut self, datagram: &[u8], arrival_ns: u64) -> Option<Sweep> {
        let decoded = match Packet::parse(&self.meta, datagram) {
            Ok(p) => decode(&self.meta, &self.lut, &p),
            Err(Reject::Malformed) => {
                self.counters.malformed += 1;
                return None;
            }
            Err(Reject::Foreign) => {
                self.counters.foreign += 1;
                return None;
            }
        };
        let Some(open) = self.open.as_ref() else {
            self.begin(decoded, arrival_ns);
            return None;
        };
        let age = decoded.frame_id.wrapping_sub(open.frame_id);
        if age == 0 {
            self.stale_run = 0;
            self.add_to_open(decoded, arrival_ns);
            return None;
        }
        if age < 0x8000 {
            // A later rotation: the open one is done; whole rotations between are lost.
            self.stale_run = 0;
            let skipped = u64::from(age - 1) * self.expected_count as u64;
            self.counters.lost += skipped;
            let sweep = self.close(false);
            self.begin(decoded, arrival_ns);
            return sweep;
        }
        // An earlier rotation.
        self.stale_run += 1;
        if self.stale_run > self.expected_count.max(1) {
            // More than a rotation of older packets in a row are not stragglers but a sensor
            // that started counting again: follow it (the packets before this one were
            // counted late).
            self.stale_run = 0;
            let sweep = self.close(false);
            self.started = false;
            self.closed = None;
            self.begin(decoded, arrival_ns);
            return sweep;
        }
        let seen_before = self.closed.as_ref().is_some_and(|c| {
            c.frame_id == decoded.frame_id && c.received.get(decoded.slot).copied().unwrap_or(false)
        });
        if seen_before {
            self.counters.duplicated += 1;
        } else {
            self.counters.reordered += 1;
            self.counters.late += 1;
        }
        None
    }

    /// Emits the open rotation as it is (at the end of a capture, or when a stream stops).
    /// Packets missing after the last one received are not counted as lost: the stream ended.
    pub fn flush(&mut self) -> Option<Sweep> {
        self.close(true)
    }

    fn begin(&mut self, decoded: Decoded, arrival_ns: u64) {
        let first_rotation = !self.started;
        self.started = true;
        self.open = Some(Open {
            frame_id: decoded.frame_id,
            slots: vec![None; self.meta.packets_per_frame()],
            received: 0,
            highest_slot: decoded.slot,
            start_slot: first_rotation.then_some(decoded.slot),
            first_arrival_ns: arrival_ns,
            last_arrival_ns: arrival_ns,
            sensor_start_ns: u64::MAX,
            sensor_end_ns: 0,
        });
        self.add_to_open(decoded, arrival_ns);
    }

    fn add_to_open(&mut self, decoded: Decoded, arrival_ns: u64) {
        let Some(open) = self.open.as_mut() else {
            return;
        };
        let slot = decoded.slot;
        let Some(entry) = open.slots.get_mut(slot) else {
            self.counters.malformed += 1;
            return;
        };
        if entry.is_some() {
            self.counters.duplicated += 1;
            return;
        }
        if slot < open.highest_slot {
            self.counters.reordered += 1;
        }
        open.highest_slot = open.highest_slot.max(slot);
        if let Some((a, b)) = decoded.sensor_ns {
            open.sensor_start_ns = open.sensor_start_ns.min(a);
            open.sensor_end_ns = open.sensor_end_ns.max(b);
        }
        self.counters.invalid_columns += decoded.invalid_columns;
        *entry = Some(decoded.points);
        open.received += 1;
        open.last_arrival_ns = arrival_ns;
        self.counters.packets += 1;
    }

    fn close(&mut self, at_end: bool) -> Option<Sweep> {
        let open = self.open.take()?;
        let mut received = Vec::with_capacity(open.slots.len());
        let mut points = Vec::new();
        let mut received_expected = 0usize;
        let mut lost = 0u64;
        for (slot, (points_of_slot, expected)) in
            open.slots.into_iter().zip(&self.expected).enumerate()
        {
            received.push(points_of_slot.is_some());
            match points_of_slot {
                Some(p) => {
                    points.extend(p);
                    if *expected {
                        received_expected += 1;
                    }
                }
                None if *expected => {
                    let before_start = open.start_slot.is_some_and(|s| slot < s);
                    let after_end = at_end && slot > open.highest_slot;
                    if !before_start && !after_end {
                        lost += 1;
                    }
                }
                None => {}
            }
        }
        self.counters.lost += lost;
        self.counters.sweeps += 1;
        let sweep = Sweep {
            frame_id: open.frame_id,
            points,
            first_arrival_ns: open.first_arrival_ns,
            last_arrival_ns: open.last_arrival_ns,
            sensor_start_ns: if open.sensor_start_ns == u64::MAX {
                0
            } else {
                open.sensor_start_ns
            },
            sensor_end_ns: open.sensor_end_ns,
            packets_received: u32::try_from(received_expected).unwrap_or(u32::MAX),
            packets_expected: u32::try_from(self.expected_count).unwrap_or(u32::MAX),
        };
        if received_expected < self.expected_count {
            self.counters.partial_sweeps += 1;
        }
        self.closed = Some(Closed {
            frame_id: open.frame_id,
            received,
        });
        Some(sweep)
    }
}
