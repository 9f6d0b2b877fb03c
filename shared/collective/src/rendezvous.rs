//! The rendezvous: how the ranks of a job learn each other's data addresses.
//!
//! Rank 0 listens on the coordinator's port. Every other rank connects (retrying until its
//! time limit) and sends one line, `occ-dp/1 world=W rank=R data=HOST:PORT`. When rank 0
//! holds one valid line per rank, it answers each with `ok ADDR0 ADDR1 ...` (rank order),
//! and closes the port. A line for another world size, a rank outside the world or a rank
//! that already joined is answered `refused REASON`; the job goes on waiting for a valid one.

use std::io::{BufRead as _, BufReader, Write as _};
use std::net::{TcpListener, TcpStream, ToSocketAddrs as _};
use std::time::Duration;

use occ_clock::Stopwatch;

use crate::{CollectiveError, JoinSpec};

const MAGIC: &str = "occ-dp/1";
/// How long rank 0 waits for the line of a rank that connected.
const HELLO_TIMEOUT: Duration = Duration::from_secs(5);
const RETRY: Duration = Duration::from_millis(200);

/// Every rank's data address, in rank order.
pub(crate) fn meet(spec: &JoinSpec, port: u16) -> Result<Vec<String>, CollectiveError> {
    let mine = format!("{}:{}", spec.advertise, spec.data_port);
    if spec.rank == 0 {
        host(spec, port, mine)
    } else {
        join(spec, &mine)
    }
}

fn host(spec: &JoinSpec, port: u16, mine: String) -> Result<Vec<String>, CollectiveError> {
    let listener = TcpListener::bind(("0.0.0.0", port))
        .map_err(|source| CollectiveError::CoordinatorPort { port, source })?;
    listener
        .set_nonblocking(true)
        .map_err(|source| CollectiveError::CoordinatorPort { port, source })?;
    let world = spec.world as usize;
    let mut addresses: Vec<Option<String>> = vec![None; world];
    addresses[0] = Some(mine);
    let mut streams: Vec<TcpStream> = Vec::new();
    let watch = Stopwatch::start();
    while addresses.iter().any(Option::is_none) {
        if watch.elapsed() > spec.timeout {
            let missing: Vec<usize> = (0..world).filter(|r| addresses[*r].is_none()).collect();
            return Err(CollectiveError::Rendezvous {
                rank: 0,
                coordinator: spec.coordinator.clone(),
                secs: spec.timeout.as_secs(),
                why: format!("rank(s) {missing:?} did not join"),
            });
        }
        match listener.accept() {
            Ok((stream, peer)) => {
                if let Some((rank, address, stream)) = hello(stream, spec.world, &addresses) {
                    tracing::info!(rank, %address, %peer, "a rank joined");
                    addresses[rank] = Some(address);
                    streams.push(stream);
                }
            }
            Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => std::thread::sleep(RETRY / 4),
            Err(e) => tracing::warn!(error = %e, "rendezvous: accept failed"),
        }
    }
    let addresses: Vec<String> = addresses.into_iter().flatten().collect();
    let answer = format!("ok {}\n", addresses.join(" "));
    for mut stream in streams {
        // a rank that left since it joined fails its own engine connections
        let _ = stream.write_all(answer.as_bytes());
    }
    Ok(addresses)
}

/// Reads and checks one rank's line; answers `refused` and returns `None` on a bad one.
fn hello(
    stream: TcpStream,
    world: u32,
    addresses: &[Option<String>],
) -> Option<(usize, String, TcpStream)> {
    let _ = stream.set_nonblocking(false);
    let _ = stream.set_read_timeout(Some(HELLO_TIMEOUT));
    let mut line = String::new();
    let mut reader = BufReader::new(stream.try_clone().ok()?);
    if reader.read_line(&mut line).is_err() {
        return None;
    }
    let refuse = |mut s: &TcpStream, reason: String| {
        tracing::warn!(%reason, "rendezvous: a rank was refused");
        let _ = s.write_all(format!("refused {reason}\n").as_bytes());
        None
    };
    let fields: Vec<&str> = line.split_whitespace().collect();
    let value = |key: &str| {
        fields
            .iter()
            .find_map(|f| f.strip_prefix(key).and_then(|v| v.strip_prefix('=')))
    };
    if fields.first() != Some(&MAGIC) {
        return refuse(
            &stream,
            format!("not an occ data-parallel rank: {:?}", line.trim()),
        );
    }
    let (Some(w), Some(r), Some(address)) = (value("world"), value("rank"), value("data")) else {
        return refuse(&stream, format!("a malformed line: {:?}", line.trim()));
    };
    let (Ok(w), Ok(r)) = (w.parse::<u32>(), r.parse::<u32>()) else {
        return refuse(&stream, format!("a malformed line: {:?}", line.trim()));
    };
    if w != world {
        return refuse(
            &stream,
            format!("rank {r} has --world {w}, the coordinator {world}"),
        );
    }
    let rank = r as usize;
    if rank == 0 || rank >= addresses.len() {
        return refuse(&stream, format!("rank {r} is outside 1..{world}"));
    }
    if addresses[rank].is_some() {
        return refuse(&stream, format!("rank {r} joined already"));
    }
    Some((rank, address.to_string(), stream))
}

fn join(spec: &JoinSpec, mine: &str) -> Result<Vec<String>, CollectiveError> {
    let watch = Stopwatch::start();
    let timed_out = |why: String| CollectiveError::Rendezvous {
        rank: spec.rank,
        coordinator: spec.coordinator.clone(),
        secs: spec.timeout.as_secs(),
        why,
    };
    let mut last_error = String::from("not tried");
    let stream = loop {
        let left = spec.timeout.saturating_sub(watch.elapsed());
        if left.is_zero() {
            return Err(timed_out(format!("cannot reach it ({last_error})")));
        }
        match connect(&spec.coordinator, left.min(Duration::from_secs(2))) {
            Ok(stream) => break stream,
            Err(e) => {
                last_error = e;
                std::thread::sleep(RETRY.min(left));
            }
        }
    };
    let mut writer = &stream;
    writer
        .write_all(
            format!(
                "{MAGIC} world={} rank={} data={mine}\n",
                spec.world, spec.rank
            )
            .as_bytes(),
        )
        .map_err(|e| timed_out(format!("sending this rank's line: {e}")))?;
    let left = spec
        .timeout
        .saturating_sub(watch.elapsed())
        .max(Duration::from_millis(1));
    let _ = stream.set_read_timeout(Some(left));
    let mut line = String::new();
    BufReader::new(&stream)
        .read_line(&mut line)
        .map_err(|e| timed_out(format!("the other ranks did not all join ({e})")))?;
    if let Some(reason) = line.strip_prefix("refused ") {
        return Err(CollectiveError::Refused {
            rank: spec.rank,
            reason: reason.trim().to_string(),
        });
    }
    let Some(list) = line.strip_prefix("ok ") else {
        return Err(timed_out(format!(
            "the coordinator closed without an answer ({:?})",
            line.trim()
        )));
    };
    let addresses: Vec<String> = list.split_whitespace().map(str::to_string).collect();
    if addresses.len() != spec.world as usize || addresses[spec.rank as usize] != mine {
        return Err(CollectiveError::Refused {
            rank: spec.rank,
            reason: format!(
                "the coordinator's list {addresses:?} does not hold this rank at {mine}"
            ),
        });
    }
    Ok(addresses)
}

fn connect(address: &str, timeout: Duration) -> Result<TcpStream, String> {
    let addrs = address
        .to_socket_addrs()
        .map_err(|e| format!("resolving {address}: {e}"))?;
    let mut last = format!("{address} resolves to no address");
    for addr in addrs {
        match TcpStream::connect_timeout(&addr, timeout) {
            Ok(s) => return Ok(s),
            Err(e) => last = format!("{addr}: {e}"),
        }
    }
    Err(last)
}
