//! `occ sensor replay`: a LiDAR without the sensor. The UDP datagrams of a pcap capture go
//! to an address at the capture's own timing (or faster), so that an ingest node with
//! `source = "udp"` runs as it would on the vehicle (deploy/README.md).
//!
//! Two passes over the capture: the first counts the datagrams per destination port (the
//! lidar stream is the busiest port unless `--port` says otherwise), the second sends. A
//! datagram is due at `start + (t - t_first) / rate` on the host's monotonic clock; a
//! repeat continues the timing one capture length (plus one packet interval) later. A file
//! cut mid-record sends what came before it and says so.

use std::collections::BTreeMap;
use std::fs::File;
use std::io::BufReader;
use std::net::{SocketAddr, UdpSocket};
use std::path::Path;
use std::time::Duration;

use anyhow::Context as _;
use occ_clock::{Clock as _, SystemMonotonicClock};
use occ_lidar::{PcapReader, PcapStats};

use crate::cli::SensorReplayArgs;

/// `--rate`: times the capture's own speed, or `None` for no waiting (`max`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Rate(pub Option<f64>);

/// Parses `--rate`: `x1`, `x2.5` (times the capture's speed), or `max` (no waiting).
pub fn parse_rate(text: &str) -> Result<Rate, String> {
    if text == "max" {
        return Ok(Rate(None));
    }
    let factor: f64 = text
        .strip_prefix('x')
        .and_then(|f| f.parse().ok())
        .ok_or_else(|| format!("{text:?} is not a rate (x1, x0.5, x4, max)"))?;
    if factor.is_finite() && factor > 0.0 && factor <= 1000.0 {
        Ok(Rate(Some(factor)))
    } else {
        Err(format!("{text:?}: the factor must be in (0, 1000]"))
    }
}

fn open(path: &Path) -> anyhow::Result<PcapReader<BufReader<File>>> {
    let file = File::open(path).with_context(|| format!("opening {}", path.display()))?;
    PcapReader::new(BufReader::new(file))
        .with_context(|| format!("{}: not a pcap capture", path.display()))
}

/// What the first pass found.
#[derive(Debug)]
struct Survey {
    /// Datagrams per destination port.
    per_port: BTreeMap<u16, u64>,
    /// Capture time of the first and the last datagram, ns.
    span_ns: Option<(u64, u64)>,
}

fn survey(path: &Path) -> anyhow::Result<Survey> {
    let mut per_port = BTreeMap::new();
    let mut span_ns: Option<(u64, u64)> = None;
    for item in open(path)? {
        // a cut file ends the survey; the send pass says so
        let Ok(d) = item else { break };
        *per_port.entry(d.dst_port).or_insert(0u64) += 1;
        let t = d.timestamp_ns;
        span_ns = Some(span_ns.map_or((t, t), |(a, b)| (a.min(t), b.max(t))));
    }
    Ok(Survey { per_port, span_ns })
}

/// The port whose datagrams are sent: `--port`, else the busiest.
fn lidar_port(survey: &Survey, chosen: Option<u16>, path: &Path) -> anyhow::Result<u16> {
    if let Some(p) = chosen {
        anyhow::ensure!(
            survey.per_port.contains_key(&p),
            "{}: no UDP datagram goes to port {p} (the capture's ports: {:?})",
            path.display(),
            survey.per_port
        );
        return Ok(p);
    }
    survey
        .per_port
        .iter()
        .max_by_key(|(port, n)| (**n, std::cmp::Reverse(**port)))
        .map(|(port, _)| *port)
        .with_context(|| format!("{}: the capture holds no UDP datagram", path.display()))
}

/// `occ sensor replay`.
pub fn run_replay(args: &SensorReplayArgs) -> anyhow::Result<()> {
    let path = args.capture.as_path();
    let found = survey(path)?;
    let port = lidar_port(&found, args.port, path)?;
    let per_pass = found.per_port.get(&port).copied().unwrap_or(0);
    let (first_ns, last_ns) = found.span_ns.unwrap_or((0, 0));
    let capture_ns = last_ns.saturating_sub(first_ns);
    // a repeat starts one mean packet interval after the last packet
    let gap_ns = capture_ns / per_pass.max(1);
    let bind: SocketAddr = if args.to.is_ipv4() {
        "0.0.0.0:0".parse()?
    } else {
        "[::]:0".parse()?
    };
    let socket = UdpSocket::bind(bind).context("binding a UDP socket to send from")?;
    tracing::info!(
        capture = %path.display(),
        to = %args.to,
        port,
        datagrams = per_pass,
        seconds = capture_ns as f64 * 1e-9,
        rate = ?args.rate,
        repeat = args.repeat,
        "replaying the capture's lidar packets"
    );
    let bar = crate::output::progress_bar(per_pass * u64::from(args.repeat), "datagrams");
    let clock = SystemMonotonicClock::new();
    let start_ns = clock.now_ns();
    let mut totals = Totals::default();
    let mut last_stats = PcapStats::default();
    for pass in 0..args.repeat {
        let offset_ns = u64::from(pass).saturating_mul(capture_ns.saturating_add(gap_ns));
        let mut reader = open(path)?;
        for item in reader.by_ref() {
            let d = match item {
                Ok(d) => d,
                Err(e) => {
                    totals.cut = Some(e.to_string());
                    break;
                }
            };
            if d.dst_port != port {
                totals.other_ports += 1;
                continue;
            }
            if let Rate(Some(rate)) = args.rate {
                let since_ns = d
                    .timestamp_ns
                    .saturating_sub(first_ns)
                    .saturating_add(offset_ns);
                let due_ns = start_ns.saturating_add((since_ns as f64 / rate) as i64);
                let wait_ns = due_ns.saturating_sub(clock.now_ns());
                if wait_ns > 0 {
                    std::thread::sleep(Duration::from_nanos(wait_ns.unsigned_abs()));
                }
            }
            socket
                .send_to(&d.payload, args.to)
                .with_context(|| format!("sending a datagram to {}", args.to))?;
            totals.sent += 1;
            totals.bytes += d.payload.len() as u64;
            bar.inc(1);
        }
        last_stats = *reader.stats();
    }
    bar.finish_and_clear();
    let elapsed_s = (clock.now_ns() - start_ns) as f64 * 1e-9;
    tracing::info!(
        sent = totals.sent,
        bytes = totals.bytes,
        seconds = elapsed_s,
        other_ports = totals.other_ports,
        non_ip = last_stats.non_ip,
        non_udp = last_stats.non_udp,
        malformed = last_stats.malformed,
        "capture sent"
    );
    crate::output::line(&format!(
        "sent {} datagrams ({} bytes) to {} in {elapsed_s:.2} s; left out per pass: {} to other ports, {} not IP, {} not UDP, {} malformed",
        totals.sent,
        totals.bytes,
        args.to,
        totals.other_ports / u64::from(args.repeat),
        last_stats.non_ip,
        last_stats.non_udp,
        last_stats.malformed
    ));
    if let Some(cut) = totals.cut {
        anyhow::bail!(
            "{}: the capture is cut ({cut}); what came before was sent",
            path.display()
        );
    }
    Ok(())
}

/// What the send passes did.
#[derive(Debug, Default)]
struct Totals {
    sent: u64,
    bytes: u64,
    other_ports: u64,
    cut: Option<String>,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rates_parse_or_say_why_not() {
        assert_eq!(parse_rate("x1"), Ok(Rate(Some(1.0))));
        assert_eq!(parse_rate("x0.5"), Ok(Rate(Some(0.5))));
        assert_eq!(parse_rate("max"), Ok(Rate(None)));
        for bad in ["1", "x0", "x-2", "xnan", "x1e9", "fast"] {
            assert!(parse_rate(bad).is_err(), "{bad}");
        }
    }

    #[test]
    fn the_lidar_port_is_the_busiest_unless_chosen() {
        let survey = Survey {
            per_port: BTreeMap::from([(7502, 64), (7503, 10)]),
            span_ns: Some((0, 1)),
        };
        let p = Path::new("c.pcap");
        assert_eq!(lidar_port(&survey, None, p).unwrap(), 7502);
        assert_eq!(lidar_port(&survey, Some(7503), p).unwrap(), 7503);
        let err = lidar_port(&survey, Some(9), p).unwrap_err().to_string();
        assert!(err.contains("port 9") && err.contains("7502"), "{err}");
        let empty = Survey {
            per_port: BTreeMap::new(),
            span_ns: None,
        };
        assert!(lidar_port(&empty, None, p).is_err());
    }
}
