//! Hand-off benchmark: publish -> receive latency through the transport, against copying the
//! same bytes through a Unix socket pair, measured in the same run.

use std::io::{Read, Write};
use std::os::unix::net::UnixStream;
use std::sync::mpsc;
use std::thread;
use std::time::Duration;

use occ_clock::{Clock, MonotonicClock};
use occ_msg::{DType, FrameHeader};

use crate::error::TransportError;
use crate::node::{Transport, TransportConfig};
use crate::spec::{QosSpec, ServiceSpec};

/// Iterations run before measuring (page faults, connection set-up).
const WARMUP: usize = 3;
/// Bound on every wait of the benchmark.
const WAIT: Duration = Duration::from_secs(10);

/// Result of [`bench_handoff`]; times in microseconds.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct HandoffResult {
    /// Payload size in bytes.
    pub bytes: usize,
    /// Measured iterations (after warm-up).
    pub iters: usize,
    /// Median latency from `send()` to the subscriber holding the sample, in another thread.
    pub handoff_us_p50: f64,
    /// 99th percentile of the same.
    pub handoff_us_p99: f64,
    /// Median latency of writing the same bytes into a Unix socket and reading all of them out
    /// in another thread.
    pub uds_copy_us_p50: f64,
    /// 99th percentile of the same.
    pub uds_copy_us_p99: f64,
    /// Where the median hand-off goes, each part's own median: [`HandoffBreakdown`].
    pub breakdown_us_p50: HandoffBreakdown,
}

/// The hand-off cut at the publisher's stamp, the sample delivered into the subscriber's
/// queue, the subscriber's wait returning, and the sample held; and the publisher's
/// `notify` call, which overlaps the wake-up (the woken thread often holds the sample
/// before `notify` has returned). Times in microseconds, each part's own median.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct HandoffBreakdown {
    /// Stamp to delivered: iceoryx2's `send` of the sample (the queue's bookkeeping).
    pub deliver_us: f64,
    /// Delivered to the subscriber's wait returning: the event (a datagram to the
    /// listener's socket), the kernel's wake-up of the blocked thread and the scheduler.
    pub wake_us: f64,
    /// Wait returned to sample held: iceoryx2's `receive` and the checks of occ's path.
    pub receive_us: f64,
    /// The publisher's `notify` call alone, from delivered to its return.
    pub notify_call_us: f64,
}

fn bench_err(cause: impl Into<String>) -> TransportError {
    TransportError::Bench {
        cause: cause.into(),
    }
}

/// Percentile `q` in [0, 1] of nanosecond samples, in microseconds (nearest rank).
fn percentile_us(sorted_ns: &[i64], q: f64) -> f64 {
    if sorted_ns.is_empty() {
        return f64::NAN;
    }
    let rank = ((q * sorted_ns.len() as f64).ceil() as usize).clamp(1, sorted_ns.len());
    sorted_ns[rank - 1] as f64 / 1_000.0
}

/// Measure the hand-off of a `bytes`-byte payload, `iters` times, through the transport under
/// `prefix` (publisher and subscriber in two threads of this process, one sample in flight at a
/// time) and through a Unix socket pair (writer and reader in two threads, the same bytes copied
/// through the kernel). The producer fills the payload before the clock starts, as a stage
/// would; the consumer touches its first and last byte.
pub fn bench_handoff(
    bytes: usize,
    iters: usize,
    prefix: &str,
) -> Result<HandoffResult, TransportError> {
    let iters = iters.max(1);
    let clock = MonotonicClock::new();
    let config = TransportConfig::new(prefix);
    let handoff = transport_handoff(bytes, iters, &config, clock);
    // Both threads' nodes are gone: leave nothing of the benchmark in shared memory.
    if let Err(e) = crate::node::remove_graph_remnants(&config) {
        tracing::debug!(error = %e, "benchmark remnants not removed");
    }
    let stamps = handoff?;
    let mut handoff: Vec<i64> = stamps.iter().map(|t| t.held - t.stamped).collect();
    let part = |f: fn(&Stamps) -> i64| {
        let mut v: Vec<i64> = stamps.iter().map(f).collect();
        v.sort_unstable();
        percentile_us(&v, 0.50)
    };
    let breakdown_us_p50 = HandoffBreakdown {
        deliver_us: part(|t| t.delivered - t.stamped),
        wake_us: part(|t| t.woke - t.delivered),
        receive_us: part(|t| t.held - t.woke),
        notify_call_us: part(|t| t.notified - t.delivered),
    };
    let mut uds = uds_copy(bytes, iters, clock)?;
    handoff.sort_unstable();
    uds.sort_unstable();
    Ok(HandoffResult {
        breakdown_us_p50,
        bytes,
        iters,
        handoff_us_p50: percentile_us(&handoff, 0.50),
        handoff_us_p99: percentile_us(&handoff, 0.99),
        uds_copy_us_p50: percentile_us(&uds, 0.50),
        uds_copy_us_p99: percentile_us(&uds, 0.99),
    })
}

/// One measured hand-off's instants (monotonic ns): [`HandoffBreakdown`].
#[derive(Debug, Clone, Copy, Default)]
struct Stamps {
    stamped: i64,
    delivered: i64,
    notified: i64,
    woke: i64,
    held: i64,
}

fn transport_handoff(
    bytes: usize,
    iters: usize,
    config: &TransportConfig,
    clock: MonotonicClock,
) -> Result<Vec<Stamps>, TransportError> {
    let spec = ServiceSpec::tensor(
        "occ/bench/handoff",
        DType::U8,
        &[bytes as u64],
        "bench",
        QosSpec::default(),
    );
    let (ready_tx, ready_rx) = mpsc::channel::<()>();
    let (ack_tx, ack_rx) = mpsc::channel::<()>();
    let total = iters + WARMUP;

    let sub_config = config.clone();
    let sub_spec = spec.clone();
    // (stamped, woke, held) of each hand-off, as the subscriber saw it
    let consumer = thread::spawn(move || -> Result<Vec<[i64; 3]>, TransportError> {
        let transport = Transport::new(&sub_config, "bench_sub")?;
        let subscriber = transport.subscriber::<FrameHeader>(&sub_spec)?;
        ready_tx
            .send(())
            .map_err(|_| bench_err("publisher thread gone"))?;
        let mut seen = Vec::with_capacity(iters);
        for i in 0..total {
            // the last return of the wait before the sample came (none: it was queued)
            let mut woke = None;
            let sample = subscriber
                .receive_timeout_with(WAIT, || woke = Some(clock.now_ns()))?
                .ok_or_else(|| bench_err(format!("no sample within {WAIT:?}")))?;
            let now = clock.now_ns();
            let payload = sample.payload();
            std::hint::black_box((payload.first(), payload.last()));
            if i >= WARMUP {
                seen.push([sample.header().publish_mono_ns, woke.unwrap_or(now), now]);
            }
            drop(sample);
            ack_tx
                .send(())
                .map_err(|_| bench_err("publisher thread gone"))?;
        }
        Ok(seen)
    });

    // (delivered, notified) of each hand-off, as the publisher saw it
    let produce = || -> Result<Vec<[i64; 2]>, TransportError> {
        let transport = Transport::new(config, "bench_pub")?;
        let publisher = transport.publisher::<FrameHeader>(&spec)?;
        ready_rx
            .recv_timeout(WAIT)
            .map_err(|_| bench_err("subscriber not ready"))?;
        let mut sent = Vec::with_capacity(iters);
        for i in 0..total {
            let mut loan = publisher.loan(bytes)?;
            loan.payload_mut().fill(i as u8);
            let header = loan.header_mut();
            header.sequence = i as u64;
            header.publish_mono_ns = clock.now_ns();
            let mut delivered = 0;
            loan.send_with(|| delivered = clock.now_ns())?;
            let notified = clock.now_ns();
            if i >= WARMUP {
                sent.push([delivered, notified]);
            }
            ack_rx
                .recv_timeout(WAIT)
                .map_err(|_| bench_err("no acknowledgement from the subscriber"))?;
        }
        Ok(sent)
    };
    let produced = produce();
    let consumed = consumer
        .join()
        .map_err(|_| bench_err("subscriber thread panicked"))?;
    let produced = produced?;
    let consumed = consumed?;
    Ok(produced
        .iter()
        .zip(&consumed)
        .map(|(&[delivered, notified], &[stamped, woke, held])| Stamps {
            stamped,
            delivered,
            notified,
            // a wait that returned before the sample was delivered (a stale notification),
            // or a sample already queued (no wait): the whole hand-off after the delivery
            // counts as wake-up
            woke: if woke < delivered {
                held
            } else {
                woke.min(held)
            },
            held,
        })
        .collect())
}

fn uds_copy(bytes: usize, iters: usize, clock: MonotonicClock) -> Result<Vec<i64>, TransportError> {
    let len = bytes.max(8);
    let (mut tx, mut rx) = UnixStream::pair().map_err(|e| bench_err(format!("socketpair: {e}")))?;
    let (ack_tx, ack_rx) = mpsc::channel::<()>();
    let total = iters + WARMUP;
    let reader = thread::spawn(move || -> Result<Vec<i64>, TransportError> {
        let mut buf = vec![0u8; len];
        let mut latencies = Vec::with_capacity(iters);
        for i in 0..total {
            rx.read_exact(&mut buf)
                .map_err(|e| bench_err(format!("socket read: {e}")))?;
            let now = clock.now_ns();
            let mut stamp = [0u8; 8];
            stamp.copy_from_slice(&buf[..8]);
            if i >= WARMUP {
                latencies.push(now - i64::from_ne_bytes(stamp));
            }
            ack_tx
                .send(())
                .map_err(|_| bench_err("writer thread gone"))?;
        }
        Ok(latencies)
    });
    let mut write = || -> Result<(), TransportError> {
        let mut buf = vec![0u8; len];
        for i in 0..total {
            buf.fill(i as u8);
            buf[..8].copy_from_slice(&clock.now_ns().to_ne_bytes());
            tx.write_all(&buf)
                .map_err(|e| bench_err(format!("socket write: {e}")))?;
            ack_rx
                .recv_timeout(WAIT)
                .map_err(|_| bench_err("no acknowledgement from the reader"))?;
        }
        Ok(())
    };
    let written = write();
    drop(tx);
    let read = reader
        .join()
        .map_err(|_| bench_err("reader thread panicked"))?;
    written?;
    read
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn percentile_is_nearest_rank() {
        let v: Vec<i64> = (1..=100).map(|x| x * 1000).collect();
        assert_eq!(percentile_us(&v, 0.5), 50.0);
        assert_eq!(percentile_us(&v, 0.99), 99.0);
        assert_eq!(percentile_us(&[7000], 0.99), 7.0);
    }
}
