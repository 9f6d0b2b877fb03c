//! `--metrics ADDR`: the running graph's health for a fleet to scrape, in the Prometheus text
//! format (version 0.0.4, encoded by the `prometheus-client` crate).
//!
//! `GET /metrics` answers with, per chain (label `chain`): the latency histogram of the
//! sweeps that completed it (`occ_chain_latency_seconds`, buckets from 5 ms to 1 s around
//! the budgets), the budget, misses, drops and the sweeps in flight; per stage (label
//! `stage`): restarts, hangs, input drops, whether it runs, the age of its last heartbeat, and
//! its processing time p50 and p99 over the stage's window; and the online critic's F1 and AP
//! per horizon (label `horizon_s`), of its last evaluation and averaged over the run (read
//! from the critic's `metrics` service by a subscriber of the supervisor's, which drops the
//! oldest samples rather than ever holding the critic back). Any other path is a 404. The
//! values are those of the supervisor's last pass, refreshed about once a second
//! ([`REFRESH_NS`]) while someone scrapes: the refresh rebuilds the supervisor's latency
//! report and series, whose cost grows with the run, so with no scraper nothing is
//! recomputed, and a scrape gets the text of the refresh its predecessor asked for (at
//! most a scrape interval plus a second old). A scrape never waits for the graph. The server is a plain blocking
//! listener on its own thread: one short request at a time, each read bounded by
//! [`READ_TIMEOUT`] and [`MAX_REQUEST_BYTES`].

use std::io::{Read as _, Write as _};
use std::net::{SocketAddr, TcpListener, TcpStream};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use anyhow::Context as _;
use occ_graph::{Graph, METRICS_VALUES_PER_HORIZON, MessageType, NodeKind};
use occ_msg::FrameFlags;
use occ_stage::edges::{DEFAULT_EDGE_SUBSCRIBERS, DEFAULT_QUEUE_DEPTH, grid_edge_spec};
use occ_supervise::{StageRunState, Supervisor, TapId};
use occ_transport::WireHeader as _;
use prometheus_client::encoding::prometheus_text;
use prometheus_client::metrics::counter::Counter;
use prometheus_client::metrics::family::Family;
use prometheus_client::metrics::gauge::Gauge;
use prometheus_client::metrics::histogram::Histogram;
use prometheus_client::registry::Registry;

/// How often the exported values are refreshed from the supervisor, nanoseconds.
pub const REFRESH_NS: i64 = 1_000_000_000;
/// A request must arrive within this long.
pub const READ_TIMEOUT: Duration = Duration::from_secs(2);
/// A request's head may be at most this long.
pub const MAX_REQUEST_BYTES: usize = 8192;
/// The latency histogram's upper bounds, seconds.
const LATENCY_BUCKETS_S: [f64; 12] = [
    0.005, 0.01, 0.02, 0.03, 0.04, 0.05, 0.065, 0.08, 0.1, 0.15, 0.25, 1.0,
];

type Labels = Vec<(String, String)>;
type FloatGauge = Gauge<f64, AtomicU64>;

fn label(key: &str, value: &str) -> Labels {
    vec![(key.to_string(), value.to_string())]
}

fn latency_histogram() -> Histogram {
    Histogram::new(LATENCY_BUCKETS_S)
}

/// A counter family fed from the supervisor's running totals: each refresh adds what grew.
#[derive(Default)]
struct Totals {
    family: Family<Labels, Counter>,
    last: std::collections::HashMap<String, u64>,
}

impl Totals {
    fn set(&mut self, key: &str, value: &str, total: u64) {
        let last = self.last.entry(value.to_string()).or_insert(0);
        let labels = label(key, value);
        let counter = self.family.get_or_create(&labels);
        if total > *last {
            counter.inc_by(total - *last);
            *last = total;
        }
    }
}

/// The online critic's evaluations, as they arrive on its `metrics` service.
struct CriticFeed {
    /// The supervisor's subscriber of the critic's `metrics` service.
    tap: TapId,
    /// `horizon_s` label per row.
    horizons: Vec<String>,
    /// Per horizon: (sum, count) of F1 and of AP over the evaluations with a value.
    f1: Vec<(f64, u64)>,
    ap: Vec<(f64, u64)>,
}

/// The metrics of one graph, and the text the server hands out.
pub struct Exporter {
    registry: Registry,
    latency: Family<Labels, Histogram, fn() -> Histogram>,
    budget: Family<Labels, FloatGauge>,
    pending: Family<Labels, Gauge>,
    misses: Totals,
    drops: Totals,
    restarts: Totals,
    hangs: Totals,
    stage_drops: Totals,
    running: Family<Labels, Gauge>,
    heartbeat_age: Family<Labels, FloatGauge>,
    processing_p50: Family<Labels, FloatGauge>,
    processing_p99: Family<Labels, FloatGauge>,
    critic_f1: Family<Labels, FloatGauge>,
    critic_ap: Family<Labels, FloatGauge>,
    critic_f1_mean: Family<Labels, FloatGauge>,
    critic_ap_mean: Family<Labels, FloatGauge>,
    critic_evaluations: Counter,
    critic: Option<CriticFeed>,
    /// Latency points already observed, per chain.
    seen: std::collections::HashMap<String, usize>,
    last_refresh_ns: Option<i64>,
    text: Arc<Mutex<String>>,
    /// Set by the server on every scrape, cleared by each refresh.
    scraped: Arc<AtomicBool>,
}

impl Exporter {
    /// An exporter whose text `text` holds (the server's), refreshed when `scraped` says a
    /// scrape came.
    pub fn new(text: Arc<Mutex<String>>, scraped: Arc<AtomicBool>) -> Self {
        let mut registry = Registry::with_prefix("occ");
        let latency: Family<Labels, Histogram, fn() -> Histogram> =
            Family::new_with_constructor(latency_histogram);
        let (budget, pending) = (Family::default(), Family::default());
        let (misses, drops) = (Totals::default(), Totals::default());
        let (restarts, hangs, stage_drops) =
            (Totals::default(), Totals::default(), Totals::default());
        let running = Family::default();
        let (heartbeat_age, processing_p50, processing_p99) =
            (Family::default(), Family::default(), Family::default());
        registry.register(
            "chain_latency_seconds",
            "Latency of the sweeps that completed the chain, first stage's input to last stage's output",
            latency.clone(),
        );
        registry.register(
            "chain_budget_seconds",
            "The chain's latency budget",
            budget.clone(),
        );
        registry.register(
            "chain_pending",
            "Sweeps in the chain, within its timeout",
            pending.clone(),
        );
        registry.register(
            "chain_misses",
            "Completed sweeps over the budget",
            misses.family.clone(),
        );
        registry.register(
            "chain_drops",
            "Sweeps that entered the chain and did not complete it",
            drops.family.clone(),
        );
        registry.register(
            "stage_restarts",
            "Restarts of the stage",
            restarts.family.clone(),
        );
        registry.register(
            "stage_hangs",
            "Hangs found (missed heartbeats)",
            hangs.family.clone(),
        );
        registry.register(
            "stage_input_drops",
            "Input samples the stage lost (sequence gaps)",
            stage_drops.family.clone(),
        );
        registry.register(
            "stage_running",
            "1 while the stage is ready and heartbeating, else 0",
            running.clone(),
        );
        registry.register(
            "stage_heartbeat_age_seconds",
            "Time since the stage's last heartbeat",
            heartbeat_age.clone(),
        );
        registry.register(
            "stage_processing_p50_seconds",
            "Median processing time over the stage's window",
            processing_p50.clone(),
        );
        registry.register(
            "stage_processing_p99_seconds",
            "99th-percentile processing time over the stage's window",
            processing_p99.clone(),
        );
        let (critic_f1, critic_ap) = (Family::default(), Family::default());
        let (critic_f1_mean, critic_ap_mean) = (Family::default(), Family::default());
        let critic_evaluations = Counter::default();
        registry.register(
            "critic_f1",
            "The online critic's F1 of its last evaluation, per horizon",
            critic_f1.clone(),
        );
        registry.register(
            "critic_ap",
            "The online critic's AP of its last evaluation, per horizon",
            critic_ap.clone(),
        );
        registry.register(
            "critic_f1_mean",
            "The online critic's F1 averaged over the run's evaluations, per horizon",
            critic_f1_mean.clone(),
        );
        registry.register(
            "critic_ap_mean",
            "The online critic's AP averaged over the run's evaluations, per horizon",
            critic_ap_mean.clone(),
        );
        registry.register(
            "critic_evaluations",
            "Forecasts the online critic evaluated and the supervisor received",
            critic_evaluations.clone(),
        );
        Self {
            registry,
            latency,
            critic_f1,
            critic_ap,
            critic_f1_mean,
            critic_ap_mean,
            critic_evaluations,
            critic: None,
            budget,
            pending,
            misses,
            drops,
            restarts,
            hangs,
            stage_drops,
            running,
            heartbeat_age,
            processing_p50,
            processing_p99,
            seen: std::collections::HashMap::new(),
            last_refresh_ns: None,
            text,
            scraped,
        }
    }

    /// Subscribes to the critic's `metrics` service of the started `graph` (the first critic
    /// node's). Without a critic there is nothing to do; a subscriber that cannot be opened
    /// is a warning, and the critic's rows stay out of the text.
    pub fn attach_critic(&mut self, graph: &Graph, sup: &mut Supervisor) {
        let Some(service) = graph
            .nodes()
            .iter()
            .filter(|n| n.kind == NodeKind::Critic)
            .flat_map(|n| n.outputs.iter())
            .find(|e| e.message == MessageType::Metrics)
            .map(|e| e.service.clone())
        else {
            return;
        };
        let grid = graph.grid();
        let spec = grid_edge_spec(
            MessageType::Metrics,
            &service,
            grid,
            &graph.graph_hash_hex(),
            DEFAULT_EDGE_SUBSCRIBERS,
            DEFAULT_QUEUE_DEPTH,
        );
        match sup.tap(&spec) {
            Ok(tap) => {
                let horizons: Vec<String> = grid
                    .config()
                    .horizons_ms
                    .iter()
                    .map(|&ms| format!("{:.1}", ms as f64 / 1000.0))
                    .collect();
                let n = horizons.len();
                self.critic = Some(CriticFeed {
                    tap,
                    horizons,
                    f1: vec![(0.0, 0); n],
                    ap: vec![(0.0, 0); n],
                });
            }
            Err(e) => tracing::warn!(
                error = %e,
                service,
                "cannot subscribe to the critic's metrics; they are not exported"
            ),
        }
    }

    /// Takes every critic evaluation that arrived into the critic's gauges.
    fn drain_critic(&mut self, sup: &Supervisor) {
        let Some(feed) = self.critic.as_mut() else {
            return;
        };
        // after the stop the supervisor has closed the subscriber; the last values stay
        let Some(subscriber) = sup.tapped(feed.tap) else {
            return;
        };
        loop {
            let sample = match subscriber.try_receive() {
                Ok(Some(s)) => s,
                Ok(None) => break,
                Err(e) => {
                    tracing::warn!(error = %e, "reading the critic's metrics; no longer exported");
                    self.critic = None;
                    return;
                }
            };
            // the last sample is the run's summary, not an evaluation
            if sample.header().frame().flags & FrameFlags::END_OF_LOG != 0 {
                continue;
            }
            let Ok(values) = sample.payload_f32() else {
                continue;
            };
            self.critic_evaluations.inc();
            for (h, row) in values.chunks_exact(METRICS_VALUES_PER_HORIZON).enumerate() {
                let Some(horizon) = feed.horizons.get(h) else {
                    break;
                };
                let labels = label("horizon_s", horizon);
                for (value, last, mean, acc) in [
                    (
                        row[1],
                        &self.critic_f1,
                        &self.critic_f1_mean,
                        &mut feed.f1[h],
                    ),
                    (
                        row[2],
                        &self.critic_ap,
                        &self.critic_ap_mean,
                        &mut feed.ap[h],
                    ),
                ] {
                    if !value.is_finite() {
                        continue;
                    }
                    last.get_or_create(&labels).set(f64::from(value));
                    acc.0 += f64::from(value);
                    acc.1 += 1;
                    mean.get_or_create(&labels).set(acc.0 / acc.1 as f64);
                }
            }
        }
    }

    /// Refreshes the values from `sup` and re-encodes the text: on the first call, when
    /// `force`, or when a scrape came and [`REFRESH_NS`] passed since the last refresh.
    pub fn refresh(&mut self, sup: &mut Supervisor, now_ns: i64, force: bool) {
        if !force
            && let Some(t) = self.last_refresh_ns
            && (now_ns.saturating_sub(t) < REFRESH_NS || !self.scraped.load(Ordering::Relaxed))
        {
            return;
        }
        self.scraped.store(false, Ordering::Relaxed);
        self.last_refresh_ns = Some(now_ns);
        self.drain_critic(sup);
        let report = sup.latency_report();
        for chain in &report.chains {
            let labels = label("chain", &chain.name);
            self.budget
                .get_or_create(&labels)
                .set(chain.budget_ms as f64 * 1e-3);
            self.pending
                .get_or_create(&labels)
                .set(i64::try_from(chain.pending).unwrap_or(i64::MAX));
            self.misses.set("chain", &chain.name, chain.misses);
            self.drops.set("chain", &chain.name, chain.drops);
        }
        for series in sup.latency_series().chains {
            let seen = self.seen.entry(series.name.clone()).or_insert(0);
            let histogram = self.latency.get_or_create(&label("chain", &series.name));
            for p in series.points.iter().skip(*seen) {
                histogram.observe(p.latency_ms * 1e-3);
            }
            *seen = series.points.len().max(*seen);
        }
        let drops: std::collections::HashMap<&str, u64> = report
            .stages
            .iter()
            .map(|s| (s.name.as_str(), s.drops))
            .collect();
        for stage in sup.stages() {
            let labels = label("stage", &stage.name);
            self.restarts
                .set("stage", &stage.name, u64::from(stage.restarts));
            self.hangs.set("stage", &stage.name, u64::from(stage.hangs));
            self.stage_drops.set(
                "stage",
                &stage.name,
                drops.get(stage.name.as_str()).copied().unwrap_or(0),
            );
            self.running
                .get_or_create(&labels)
                .set(i64::from(stage.state == StageRunState::Running));
            if let Some(status) = stage.last_status {
                let age_ns = now_ns.saturating_sub(status.frame.publish_mono_ns).max(0);
                self.heartbeat_age
                    .get_or_create(&labels)
                    .set(age_ns as f64 * 1e-9);
                self.processing_p50
                    .get_or_create(&labels)
                    .set(status.processing_p50_ns as f64 * 1e-9);
                self.processing_p99
                    .get_or_create(&labels)
                    .set(status.processing_p99_ns as f64 * 1e-9);
            }
        }
        let mut text = String::new();
        if prometheus_text::encode(&mut text, &self.registry).is_err() {
            tracing::warn!("encoding the metrics failed; the last text stays");
            return;
        }
        if let Ok(mut shared) = self.text.lock() {
            *shared = text;
        }
    }
}

/// The HTTP side: answers `GET /metrics` with the exporter's latest text.
pub struct MetricsServer {
    addr: SocketAddr,
    text: Arc<Mutex<String>>,
    scraped: Arc<AtomicBool>,
}

impl MetricsServer {
    /// Binds `addr` and serves on a thread of its own until the process ends.
    pub fn start(addr: SocketAddr) -> anyhow::Result<Self> {
        let listener = TcpListener::bind(addr)
            .with_context(|| format!("--metrics {addr}: binding the metrics listener"))?;
        let addr = listener
            .local_addr()
            .context("the metrics listener's address")?;
        let text = Arc::new(Mutex::new(String::from("# EOF\n")));
        let shared = Arc::clone(&text);
        let scraped = Arc::new(AtomicBool::new(false));
        let asked = Arc::clone(&scraped);
        std::thread::Builder::new()
            .name("occ-metrics".into())
            .spawn(move || {
                for stream in listener.incoming() {
                    match stream {
                        Ok(s) => {
                            if let Err(e) = answer(s, &shared, &asked) {
                                tracing::debug!(error = %e, "a metrics request failed");
                            }
                        }
                        Err(e) => tracing::debug!(error = %e, "accepting a metrics connection"),
                    }
                }
            })
            .context("starting the metrics thread")?;
        Ok(Self {
            addr,
            text,
            scraped,
        })
    }

    /// The address it listens on (the port chosen when 0 was asked).
    pub fn addr(&self) -> SocketAddr {
        self.addr
    }

    /// An exporter that feeds this server.
    pub fn exporter(&self) -> Exporter {
        Exporter::new(Arc::clone(&self.text), Arc::clone(&self.scraped))
    }
}

/// Reads one request head and answers it.
fn answer(
    mut stream: TcpStream,
    text: &Mutex<String>,
    scraped: &AtomicBool,
) -> std::io::Result<()> {
    stream.set_read_timeout(Some(READ_TIMEOUT))?;
    stream.set_write_timeout(Some(READ_TIMEOUT))?;
    let mut head = Vec::new();
    let mut buf = [0u8; 1024];
    while !head.windows(4).any(|w| w == b"\r\n\r\n") {
        let n = stream.read(&mut buf)?;
        if n == 0 {
            break;
        }
        head.extend_from_slice(&buf[..n]);
        if head.len() > MAX_REQUEST_BYTES {
            respond(
                &mut stream,
                "431 Request Header Fields Too Large",
                "text/plain",
                "",
            )?;
            // read (a bounded amount of) the rest, so that closing does not reset the
            // connection before the client has read the answer
            stream.shutdown(std::net::Shutdown::Write)?;
            let mut rest = (&mut stream).take(16 * MAX_REQUEST_BYTES as u64);
            let _ = std::io::copy(&mut rest, &mut std::io::sink());
            return Ok(());
        }
    }
    let line = head.split(|&b| b == b'\r').next().unwrap_or(&[]);
    let mut parts = line.split(|&b| b == b' ');
    let (method, path) = (parts.next(), parts.next());
    match (method, path) {
        (Some(b"GET"), Some(b"/metrics")) => {
            scraped.store(true, Ordering::Relaxed);
            let body = text.lock().map(|t| t.clone()).unwrap_or_default();
            respond(&mut stream, "200 OK", prometheus_text::CONTENT_TYPE, &body)
        }
        (Some(b"GET"), Some(_)) => respond(
            &mut stream,
            "404 Not Found",
            "text/plain",
            "occ serves /metrics only\n",
        ),
        _ => respond(
            &mut stream,
            "400 Bad Request",
            "text/plain",
            "expected GET /metrics\n",
        ),
    }
}

fn respond(
    stream: &mut TcpStream,
    status: &str,
    content_type: &str,
    body: &str,
) -> std::io::Result<()> {
    let head = format!(
        "HTTP/1.1 {status}\r\nContent-Type: {content_type}\r\nContent-Length: {}\r\nConnection: close\r\n\r\n",
        body.len()
    );
    stream.write_all(head.as_bytes())?;
    stream.write_all(body.as_bytes())?;
    stream.flush()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn get(addr: SocketAddr, request: &str) -> String {
        let mut s = TcpStream::connect(addr).unwrap();
        s.write_all(request.as_bytes()).unwrap();
        let mut out = String::new();
        s.read_to_string(&mut out).unwrap();
        out
    }

    #[test]
    fn the_server_answers_metrics_and_refuses_everything_else() {
        let server = MetricsServer::start("127.0.0.1:0".parse().unwrap()).unwrap();
        *server.text.lock().unwrap() = "occ_x 1\n".into();
        let ok = get(server.addr(), "GET /metrics HTTP/1.1\r\nHost: x\r\n\r\n");
        assert!(ok.starts_with("HTTP/1.1 200 OK\r\n"), "{ok}");
        assert!(ok.contains("text/plain; version=0.0.4"), "{ok}");
        assert!(ok.ends_with("\r\n\r\nocc_x 1\n"), "{ok}");
        let missing = get(server.addr(), "GET / HTTP/1.1\r\n\r\n");
        assert!(missing.starts_with("HTTP/1.1 404"), "{missing}");
        let bad = get(server.addr(), "POST /metrics HTTP/1.1\r\n\r\n");
        assert!(bad.starts_with("HTTP/1.1 400"), "{bad}");
        let huge = format!("GET /metrics HTTP/1.1\r\nX: {}\r\n\r\n", "a".repeat(20_000));
        let refused = get(server.addr(), &huge);
        assert!(refused.starts_with("HTTP/1.1 431"), "{refused}");
        // a client that connects and says nothing is dropped after the timeout, and the
        // server still answers the next one
        let silent = TcpStream::connect(server.addr()).unwrap();
        let ok = get(server.addr(), "GET /metrics HTTP/1.1\r\n\r\n");
        assert!(ok.starts_with("HTTP/1.1 200"), "{ok}");
        drop(silent);
    }

    #[test]
    fn totals_add_only_what_grew() {
        let mut t = Totals::default();
        t.set("stage", "critic", 2);
        t.set("stage", "critic", 2);
        t.set("stage", "critic", 5);
        t.set("stage", "critic", 3);
        let c = t.family.get_or_create(&label("stage", "critic"));
        assert_eq!(c.get(), 5);
    }
}
