//! The critic's state on disk in lock-step (`--state-dir`): what a restarted critic needs
//! to continue its predecessor's run exactly (ARCHITECTURE.md, "A restarted stage gets its
//! input again").
//!
//! The critic holds a window of up to the longest horizon's worth of sweeps and the
//! forecasts that wait for them, and sums the run's metrics. The edges' restart history
//! holds only the voxelizer's stack of sweeps and one forecast, so the critic keeps its
//! own copy of what it holds, in a directory private to the user that the supervisor
//! makes for the run and removes at its end:
//! - `sweep-<id>.bin`: a sweep as it came, its header's bytes then its valid rows (f32,
//!   this machine's byte order);
//! - `forecast-<id>.bin`: a forecast as it came, its header's bytes then the occupancy
//!   logits (channel 0 of `[2, T, L, W]`, the only one the critic reads);
//! - `state.json`: written after every step that changed something (to a temporary name,
//!   then renamed, so a kill leaves the old or the new one whole): the ids held and waiting,
//!   the newest ids taken in, the run's sums and counters ([`RunState`]) and the output
//!   sequences. A file no longer listed is removed after the state that drops it.
//!
//! A restart reads `state.json`, gives the critic the listed sweeps and forecasts again,
//! and restores the sums. What came after the last state (a file not listed) comes again
//! from the producers' history.

use std::collections::BTreeSet;
use std::io::Write as _;
use std::os::unix::fs::{DirBuilderExt as _, OpenOptionsExt as _};
use std::path::{Path, PathBuf};

use occ_msg::{PlainHeader, SWEEP_POINT_VALUES, SweepHeader, TensorHeader};

use crate::online::RunState;

const STATE_FILE: &str = "state.json";
const STATE_VERSION: u32 = 1;

/// A failure of the state directory.
#[derive(Debug, thiserror::Error)]
pub enum SpoolError {
    /// A file could not be read or written.
    #[error("{path}: {source}")]
    Io {
        /// The file or directory.
        path: PathBuf,
        /// The failure.
        source: std::io::Error,
    },
    /// A file is not what this module writes.
    #[error("{path}: {reason}")]
    Corrupt {
        /// The file.
        path: PathBuf,
        /// What is wrong.
        reason: String,
    },
}

/// What `state.json` holds.
#[derive(Debug, Clone, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct SavedState {
    /// The layout of this file.
    pub version: u32,
    /// The newest sweep id taken in (stored, refused or a duplicate).
    pub newest_sweep_in: Option<u64>,
    /// The newest forecast sweep id taken in.
    pub newest_forecast_in: Option<u64>,
    /// The sweeps held, oldest first.
    pub held_sweeps: Vec<u64>,
    /// The forecasts waiting for their futures, oldest first.
    pub pending_forecasts: Vec<u64>,
    /// The run's sums and counters.
    pub run: RunState,
    /// The next `sequence` of the freespace output.
    pub freespace_sequence: u64,
    /// The next `sequence` of the metrics output.
    pub metrics_sequence: u64,
}

impl SavedState {
    /// A state of this layout.
    pub fn new(run: RunState) -> SavedState {
        SavedState {
            version: STATE_VERSION,
            newest_sweep_in: None,
            newest_forecast_in: None,
            held_sweeps: Vec::new(),
            pending_forecasts: Vec::new(),
            run,
            freespace_sequence: 0,
            metrics_sequence: 0,
        }
    }
}

/// The state directory of one critic.
#[derive(Debug)]
pub struct Spool {
    dir: PathBuf,
    /// Sample files on disk.
    sweeps: BTreeSet<u64>,
    forecasts: BTreeSet<u64>,
}

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> SpoolError + '_ {
    move |source| SpoolError::Io {
        path: path.to_path_buf(),
        source,
    }
}

impl Spool {
    /// A first start: the directory made (0700) or emptied.
    pub fn create(dir: &Path) -> Result<Spool, SpoolError> {
        if dir.exists() {
            std::fs::remove_dir_all(dir).map_err(io(dir))?;
        }
        std::fs::DirBuilder::new()
            .recursive(true)
            .mode(0o700)
            .create(dir)
            .map_err(io(dir))?;
        Ok(Spool {
            dir: dir.to_path_buf(),
            sweeps: BTreeSet::new(),
            forecasts: BTreeSet::new(),
        })
    }

    /// A restart: the directory as the previous process left it, and its last state
    /// (`None` when it wrote none).
    pub fn reopen(dir: &Path) -> Result<(Spool, Option<SavedState>), SpoolError> {
        let mut spool = Spool {
            dir: dir.to_path_buf(),
            sweeps: BTreeSet::new(),
            forecasts: BTreeSet::new(),
        };
        for entry in std::fs::read_dir(dir).map_err(io(dir))? {
            let entry = entry.map_err(io(dir))?;
            let name = entry.file_name();
            let name = name.to_string_lossy();
            let id = |prefix: &str| {
                name.strip_prefix(prefix)
                    .and_then(|rest| rest.strip_suffix(".bin"))
                    .and_then(|id| id.parse::<u64>().ok())
            };
            if let Some(id) = id("sweep-") {
                spool.sweeps.insert(id);
            } else if let Some(id) = id("forecast-") {
                spool.forecasts.insert(id);
            }
        }
        let path = dir.join(STATE_FILE);
        let state = match std::fs::read(&path) {
            Ok(bytes) => {
                let state: SavedState =
                    serde_json::from_slice(&bytes).map_err(|e| SpoolError::Corrupt {
                        path: path.clone(),
                        reason: e.to_string(),
                    })?;
                if state.version != STATE_VERSION {
                    return Err(SpoolError::Corrupt {
                        path,
                        reason: format!(
                            "layout {}, this critic writes {STATE_VERSION}",
                            state.version
                        ),
                    });
                }
                Some(state)
            }
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => None,
            Err(e) => return Err(io(&path)(e)),
        };
        Ok((spool, state))
    }

    /// The directory.
    pub fn dir(&self) -> &Path {
        &self.dir
    }

    fn sweep_path(&self, id: u64) -> PathBuf {
        self.dir.join(format!("sweep-{id}.bin"))
    }

    fn forecast_path(&self, id: u64) -> PathBuf {
        self.dir.join(format!("forecast-{id}.bin"))
    }

    /// Keeps a sweep as it came: `rows` are its valid rows.
    pub fn put_sweep(&mut self, header: &SweepHeader, rows: &[f32]) -> Result<(), SpoolError> {
        let id = header.frame.sweep_id;
        write_private(&self.sweep_path(id), &header.to_bytes(), rows)?;
        self.sweeps.insert(id);
        Ok(())
    }

    /// Keeps a forecast as it came: `logits` are its occupancy logits (channel 0).
    pub fn put_forecast(
        &mut self,
        header: &TensorHeader,
        logits: &[f32],
    ) -> Result<(), SpoolError> {
        let id = header.frame.sweep_id;
        write_private(&self.forecast_path(id), &header.to_bytes(), logits)?;
        self.forecasts.insert(id);
        Ok(())
    }

    /// A kept sweep: its header and `[points, 4]` rows.
    pub fn read_sweep(&self, id: u64) -> Result<(SweepHeader, Vec<f32>), SpoolError> {
        let path = self.sweep_path(id);
        let (header, rows): (SweepHeader, Vec<f32>) = read_sample(&path)?;
        if rows.len() != header.points as usize * SWEEP_POINT_VALUES {
            return Err(SpoolError::Corrupt {
                path,
                reason: format!(
                    "{} values for {} points of {SWEEP_POINT_VALUES}",
                    rows.len(),
                    header.points
                ),
            });
        }
        Ok((header, rows))
    }

    /// A kept forecast: its header and the `[2, T, L, W]` payload the critic takes, with
    /// the occupancy logits of `maps_len` values and zeros for the second channel.
    pub fn read_forecast(
        &self,
        id: u64,
        maps_len: usize,
    ) -> Result<(TensorHeader, Vec<f32>), SpoolError> {
        let path = self.forecast_path(id);
        let (header, mut payload): (TensorHeader, Vec<f32>) = read_sample(&path)?;
        if payload.len() != maps_len {
            return Err(SpoolError::Corrupt {
                path,
                reason: format!("{} logits, expected {maps_len}", payload.len()),
            });
        }
        payload.resize(2 * maps_len, 0.0);
        Ok((header, payload))
    }

    /// Writes `state` (whole, or not at all), then removes the samples it no longer lists.
    pub fn save(&mut self, state: &SavedState) -> Result<(), SpoolError> {
        let path = self.dir.join(STATE_FILE);
        let tmp = self.dir.join("state.json.tmp");
        let json = serde_json::to_vec(state).map_err(|e| SpoolError::Corrupt {
            path: path.clone(),
            reason: e.to_string(),
        })?;
        write_private(&tmp, &json, &[])?;
        std::fs::rename(&tmp, &path).map_err(io(&path))?;
        let held: BTreeSet<u64> = state.held_sweeps.iter().copied().collect();
        let pending: BTreeSet<u64> = state.pending_forecasts.iter().copied().collect();
        for id in self.sweeps.difference(&held).copied().collect::<Vec<_>>() {
            remove(&self.sweep_path(id))?;
            self.sweeps.remove(&id);
        }
        for id in self
            .forecasts
            .difference(&pending)
            .copied()
            .collect::<Vec<_>>()
        {
            remove(&self.forecast_path(id))?;
            self.forecasts.remove(&id);
        }
        Ok(())
    }
}

fn remove(path: &Path) -> Result<(), SpoolError> {
    match std::fs::remove_file(path) {
        Ok(()) => Ok(()),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(()),
        Err(e) => Err(io(path)(e)),
    }
}

/// Writes `head` then `values` (native byte order) to `path`, readable by the user alone.
fn write_private(path: &Path, head: &[u8], values: &[f32]) -> Result<(), SpoolError> {
    let mut file = std::fs::OpenOptions::new()
        .write(true)
        .create(true)
        .truncate(true)
        .mode(0o600)
        .open(path)
        .map_err(io(path))?;
    let mut bytes = Vec::with_capacity(head.len() + size_of_val(values));
    bytes.extend_from_slice(head);
    for v in values {
        bytes.extend_from_slice(&v.to_ne_bytes());
    }
    file.write_all(&bytes).map_err(io(path))
}

/// A file of [`write_private`]: the header, then the values.
fn read_sample<H: PlainHeader>(path: &Path) -> Result<(H, Vec<f32>), SpoolError> {
    let bytes = std::fs::read(path).map_err(io(path))?;
    let n = size_of::<H>();
    let corrupt = |reason: String| SpoolError::Corrupt {
        path: path.to_path_buf(),
        reason,
    };
    if bytes.len() < n || !(bytes.len() - n).is_multiple_of(size_of::<f32>()) {
        return Err(corrupt(format!("{} bytes", bytes.len())));
    }
    let header = H::from_bytes(&bytes[..n]).ok_or_else(|| corrupt("header".into()))?;
    let values = bytes[n..]
        .chunks_exact(size_of::<f32>())
        .map(|c| f32::from_ne_bytes([c[0], c[1], c[2], c[3]]))
        .collect();
    Ok((header, values))
}

#[cfg(test)]
mod tests {
    use super::*;
    use occ_msg::{DType, FrameHeader};

    #[test]
    fn samples_and_state_survive_a_reopen_and_unlisted_files_go() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("critic");
        let mut spool = Spool::create(&path).unwrap();
        let mut sweep = SweepHeader {
            points: 2,
            ..SweepHeader::default()
        };
        for id in [3, 4] {
            sweep.frame.sweep_id = id;
            spool
                .put_sweep(&sweep, &[1.0, 2.0, 3.0, 4.0, 5.0, f32::NAN, 7.0, 8.0])
                .unwrap();
        }
        let frame = FrameHeader {
            sweep_id: 4,
            ..FrameHeader::default()
        };
        let forecast = TensorHeader::new(frame, DType::F32, &[2, 1, 1, 2], [0.0; 12]).unwrap();
        spool.put_forecast(&forecast, &[0.5, -0.5]).unwrap();
        let run = RunState {
            counters: Default::default(),
            sums: vec![1, u64::MAX],
            covers: Some((1, 2)),
            loss_sum_bits: 0.25f64.to_bits(),
        };
        let mut state = SavedState::new(run);
        state.held_sweeps = vec![4];
        state.pending_forecasts = vec![4];
        state.newest_sweep_in = Some(4);
        spool.save(&state).unwrap();
        assert!(!path.join("sweep-3.bin").exists(), "not held: removed");

        let (again, saved) = Spool::reopen(&path).unwrap();
        assert_eq!(saved.as_ref(), Some(&state));
        let (h, rows) = again.read_sweep(4).unwrap();
        assert_eq!(h.frame.sweep_id, 4);
        assert_eq!(rows[..5], [1.0, 2.0, 3.0, 4.0, 5.0]);
        assert!(rows[5].is_nan());
        let (h, payload) = again.read_forecast(4, 2).unwrap();
        assert_eq!(h, forecast);
        assert_eq!(payload, [0.5, -0.5, 0.0, 0.0]);
        assert!(matches!(
            again.read_forecast(4, 3),
            Err(SpoolError::Corrupt { .. })
        ));
        assert!(matches!(again.read_sweep(3), Err(SpoolError::Io { .. })));

        use std::os::unix::fs::PermissionsExt as _;
        let mode = std::fs::metadata(&path).unwrap().permissions().mode() & 0o777;
        assert_eq!(mode, 0o700);
        let mode = std::fs::metadata(path.join("state.json"))
            .unwrap()
            .permissions()
            .mode()
            & 0o777;
        assert_eq!(mode, 0o600);

        // a first start forgets everything
        Spool::create(&path).unwrap();
        assert_eq!(Spool::reopen(&path).unwrap().1, None);
    }

    #[test]
    fn a_damaged_state_or_sample_is_an_error_not_a_panic() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().to_path_buf();
        let mut spool = Spool::create(&path).unwrap();
        spool.put_sweep(&SweepHeader::default(), &[]).unwrap();
        std::fs::write(path.join("sweep-0.bin"), [1u8; 7]).unwrap();
        assert!(matches!(
            spool.read_sweep(0),
            Err(SpoolError::Corrupt { .. })
        ));
        std::fs::write(path.join("state.json"), b"{\"version\": 1").unwrap();
        assert!(matches!(
            Spool::reopen(&path),
            Err(SpoolError::Corrupt { .. })
        ));
    }
}
