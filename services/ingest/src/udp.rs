//! The live LiDAR source (`--source udp`): an Ouster sensor's lidar packets over UDP,
//! decoded by its metadata JSON (`occ_lidar`) and assembled into one sweep per rotation.
//!
//! - The socket is bound in the stage's `init` (`--udp-bind`), so a taken or malformed
//!   address is a configuration error at start, not a silent idle daemon.
//! - A source thread runs a current-thread tokio runtime with the socket; every datagram
//!   goes to the [`occ_lidar::SweepAssembler`], which closes a rotation when the next one's
//!   first packet arrives (the azimuth wrap) and counts lost, malformed, foreign,
//!   duplicated and late packets and partial sweeps.
//! - A sweep's time is the host's `CLOCK_MONOTONIC` ([`occ_clock::SystemMonotonicClock`],
//!   the epoch every process on the host shares) at the arrival of its first packet: the
//!   packet time on the host, which a localization publishing on `--pose-service` must
//!   stamp its poses in too. The sensor's own column clock (free-running from its boot
//!   unless it is PTP-synchronised) is kept only for the counters' checks.
//! - Points go from the vendor's sensor frame (x forward, y left, z up) to occ's (x right,
//!   y forward, z up): `(x, y, z) -> (-y, x, z)`.
//! - A sweep the stage has no room for (it is two sweeps behind) is dropped and counted,
//!   never queued without bound: the socket is always read.
//! - The counters are logged every [`COUNTERS_EVERY_SWEEPS`] sweeps and at the stop.

use std::net::SocketAddr;
use std::path::Path;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc::{SyncSender, TrySendError};
use std::thread::JoinHandle;
use std::time::Duration;

use occ_clock::{Clock as _, SystemMonotonicClock};
use occ_geom::Pose;
use occ_lidar::{Counters, SensorMetadata, Sweep, SweepAssembler};
use occ_stage::StageError;

use crate::{SourceItem, SourceSweep};

/// The Ouster default lidar port, on the loopback (ingest's `--udp-bind` default).
pub const DEFAULT_UDP_BIND: &str = "127.0.0.1:7502";
/// How often the thread looks at the stop flag when no packet comes.
const POLL: Duration = Duration::from_millis(100);
/// The socket's receive buffer asked for: about 0.3 s of an OS-1-128 at 1024x10 (64
/// packets of 24.9 kB a rotation), so a stage's hiccup does not lose packets in the kernel.
const RECEIVE_BUFFER_BYTES: usize = 8 << 20;
/// Counters are logged at INFO every this many sweeps (and at the stop).
pub const COUNTERS_EVERY_SWEEPS: u64 = 600;
/// The largest datagram read (an Ouster lidar packet is at most about 33 kB).
const MAX_DATAGRAM_BYTES: usize = 65_536;

/// Reads the sensor's metadata JSON (`--sensor-metadata`).
pub(crate) fn read_metadata(path: &Path) -> Result<SensorMetadata, StageError> {
    let text = std::fs::read_to_string(path).map_err(|e| {
        StageError::config(
            "--sensor-metadata",
            format!("{}: cannot read it: {e}", path.display()),
        )
    })?;
    SensorMetadata::from_json(&text).map_err(|e| {
        StageError::config(
            "--sensor-metadata",
            format!("{}: not usable sensor metadata: {e}", path.display()),
        )
    })
}

/// A sweep of the assembler in occ's sensor frame, stamped with its first packet's arrival.
pub(crate) fn to_source_sweep(sweep: &Sweep, sensor_height_m: Option<f64>) -> SourceSweep {
    let points_sensor: Vec<[f32; 3]> = sweep
        .points
        .iter()
        .map(|p| [-p.y_m, p.x_m, p.z_m])
        .collect();
    let intensity = sweep
        .points
        .iter()
        .map(|p| f32::from(p.intensity))
        .collect();
    SourceSweep {
        time_ns: i64::try_from(sweep.first_arrival_ns).unwrap_or(i64::MAX),
        sensor_height_m: occ_ground::resolve_sensor_height_m(sensor_height_m, &points_sensor),
        points_sensor,
        intensity: Some(intensity),
        world_from_sensor: Pose::identity(),
    }
}

/// What the stage keeps of the running source: the stop flag and the thread.
#[derive(Debug)]
pub(crate) struct UdpSource {
    pub(crate) stop: Arc<AtomicBool>,
    pub(crate) thread: JoinHandle<()>,
}

/// Binds `bind` and starts the source thread, which hands sweeps to `tx`.
pub(crate) fn spawn(
    bind: SocketAddr,
    meta: SensorMetadata,
    sensor_height_m: Option<f64>,
    tx: SyncSender<SourceItem>,
) -> Result<UdpSource, StageError> {
    let mut assembler = SweepAssembler::new(meta)
        .map_err(|e| StageError::config("--sensor-metadata", e.to_string()))?;
    let socket = std::net::UdpSocket::bind(bind)
        .map_err(|e| StageError::config("--udp-bind", format!("cannot bind {bind}: {e}")))?;
    set_receive_buffer(&socket);
    socket.set_nonblocking(true).map_err(|e| StageError::Io {
        op: "make the UDP socket non-blocking",
        source: e,
    })?;
    let runtime = tokio::runtime::Builder::new_current_thread()
        .enable_io()
        .enable_time()
        .build()
        .map_err(|e| StageError::Io {
            op: "start the UDP source's runtime",
            source: e,
        })?;
    let stop = Arc::new(AtomicBool::new(false));
    let stopping = Arc::clone(&stop);
    let thread = std::thread::Builder::new()
        .name("occ-ingest-udp".to_string())
        .spawn(move || {
            runtime.block_on(async move {
                let socket = match tokio::net::UdpSocket::from_std(socket) {
                    Ok(s) => s,
                    Err(e) => {
                        let _ = tx.send(SourceItem::Failed(format!(
                            "the UDP socket cannot join the runtime: {e}"
                        )));
                        return;
                    }
                };
                receive_loop(&socket, &mut assembler, sensor_height_m, &tx, &stopping).await;
                log_counters(assembler.counters(), "UDP source stopped");
            });
        })
        .map_err(|e| StageError::Io {
            op: "spawn the UDP source thread",
            source: e,
        })?;
    Ok(UdpSource { stop, thread })
}

/// Reads datagrams until the stop flag is set or the stage no longer listens.
async fn receive_loop(
    socket: &tokio::net::UdpSocket,
    assembler: &mut SweepAssembler,
    sensor_height_m: Option<f64>,
    tx: &SyncSender<SourceItem>,
    stop: &AtomicBool,
) {
    let clock = SystemMonotonicClock::new();
    let mut buffer = vec![0u8; MAX_DATAGRAM_BYTES];
    let mut dropped_sweeps = 0u64;
    let mut said_first = false;
    while !stop.load(Ordering::Relaxed) {
        let len = match tokio::time::timeout(POLL, socket.recv(&mut buffer)).await {
            Err(_) => continue,
            Ok(Ok(len)) => len,
            Ok(Err(e)) if e.kind() == std::io::ErrorKind::Interrupted => continue,
            Ok(Err(e)) => {
                let _ = tx.send(SourceItem::Failed(format!(
                    "receiving from the sensor: {e}"
                )));
                return;
            }
        };
        let arrival_ns = u64::try_from(clock.now_ns()).unwrap_or(0);
        let Some(datagram) = buffer.get(..len) else {
            continue;
        };
        let Some(sweep) = assembler.push(datagram, arrival_ns) else {
            continue;
        };
        if !said_first {
            said_first = true;
            tracing::info!(
                frame_id = sweep.frame_id,
                points = sweep.points.len(),
                complete = sweep.is_complete(),
                "first sweep from the sensor"
            );
        }
        if !sweep.is_complete() {
            tracing::debug!(
                frame_id = sweep.frame_id,
                received = sweep.packets_received,
                expected = sweep.packets_expected,
                "partial sweep"
            );
        }
        let item = SourceItem::Sweep {
            sweep: to_source_sweep(&sweep, sensor_height_m),
            last: false,
        };
        match tx.try_send(item) {
            Ok(()) => {}
            Err(TrySendError::Full(_)) => {
                dropped_sweeps += 1;
                tracing::warn!(
                    frame_id = sweep.frame_id,
                    dropped_sweeps,
                    "the stage is behind: sweep dropped (counted)"
                );
            }
            Err(TrySendError::Disconnected(_)) => return,
        }
        let counters = assembler.counters();
        if counters.sweeps.is_multiple_of(COUNTERS_EVERY_SWEEPS) {
            log_counters(counters, "UDP source");
        }
    }
}

fn log_counters(c: &Counters, message: &'static str) {
    tracing::info!(
        packets = c.packets,
        lost = c.lost,
        malformed = c.malformed,
        foreign = c.foreign,
        duplicated = c.duplicated,
        reordered = c.reordered,
        late = c.late,
        sweeps = c.sweeps,
        partial_sweeps = c.partial_sweeps,
        "{message}"
    );
}

/// Asks for a larger receive buffer; the kernel may grant less (`net.core.rmem_max`), which
/// is only worth a note.
fn set_receive_buffer(socket: &std::net::UdpSocket) {
    use std::os::fd::AsRawFd as _;
    let size = libc::c_int::try_from(RECEIVE_BUFFER_BYTES).unwrap_or(libc::c_int::MAX);
    // SAFETY: setsockopt on a socket this function borrows, with a c_int option value whose
    // size is passed alongside.
    let rc = unsafe {
        libc::setsockopt(
            socket.as_raw_fd(),
            libc::SOL_SOCKET,
            libc::SO_RCVBUF,
            std::ptr::from_ref(&size).cast(),
            libc::socklen_t::try_from(size_of::<libc::c_int>()).unwrap_or(4),
        )
    };
    if rc != 0 {
        tracing::debug!(
            error = %std::io::Error::last_os_error(),
            "the UDP receive buffer could not be enlarged"
        );
    }
}
