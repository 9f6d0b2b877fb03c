//! Data-driven candidates: expert trajectories from logs, bucketed by the ego's speed
//! and heading change (yaw rate), saved as JSON; at plan time 200 candidates come from
//! the nearest bucket with at least 200 members (ALGORITHMS.md §6).
//!
//! Keys: `speed_bin = floor(speed / speed_bin_mps)`, `yaw_rate_bin =
//! floor(speed · curvature / yaw_rate_bin_rad_per_s)`, both of the ego state at the
//! trajectory's start, the only state known at plan time. Nearest bucket: the smallest
//! Euclidean distance in bin units from the query to the bucket's centre, ties to the
//! lowest (speed, yaw-rate) key. Members are drawn without replacement with a seeded
//! SplitMix64 (the first 200 of a partial Fisher-Yates shuffle), returned in draw order.

use std::collections::BTreeMap;
use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::rng::SplitMix64;
use crate::{Candidates, EgoState, PlanError, Trajectory, fine_stamps_s};

/// Bank file format version.
pub const BANK_VERSION: u32 = 1;

/// Bucketing parameters.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BankConfig {
    /// Speed bin width, m/s.
    pub speed_bin_mps: f64,
    /// Yaw-rate bin width, rad/s.
    pub yaw_rate_bin_rad_per_s: f64,
    /// A bucket serves queries only with at least this many members.
    pub min_members: usize,
    /// Candidates returned per query.
    pub per_query: usize,
    /// Time stamps of the trajectories, seconds (0, 0.5, ..., 3).
    pub stamps_s: Vec<f64>,
}

impl Default for BankConfig {
    fn default() -> Self {
        Self {
            speed_bin_mps: 1.0,
            yaw_rate_bin_rad_per_s: 0.05,
            min_members: 200,
            per_query: 200,
            stamps_s: fine_stamps_s(3.0).into_iter().step_by(10).collect(),
        }
    }
}

/// One bucket of expert trajectories.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Bucket {
    /// `floor(speed / speed_bin_mps)`.
    pub speed_bin: i64,
    /// `floor(yaw_rate / yaw_rate_bin_rad_per_s)`.
    pub yaw_rate_bin: i64,
    /// Members, each one waypoint per stamp.
    pub trajectories: Vec<Trajectory>,
}

/// The speed/heading bank.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Bank {
    /// File format version, [`BANK_VERSION`].
    pub version: u32,
    /// Bucketing parameters.
    pub config: BankConfig,
    /// Buckets in increasing (speed_bin, yaw_rate_bin) order.
    pub buckets: Vec<Bucket>,
    /// Trajectories left out while building: non-finite values or the wrong length.
    pub skipped: u64,
}

fn bin(v: f64, width: f64) -> i64 {
    (v / width).floor() as i64
}

/// Builds a bank with the default configuration.
pub fn build_bank(trajectories: impl IntoIterator<Item = (EgoState, Trajectory)>) -> Bank {
    build_bank_with(BankConfig::default(), trajectories)
}

/// Builds a bank; non-finite or wrongly sized trajectories are skipped and counted.
pub fn build_bank_with(
    config: BankConfig,
    trajectories: impl IntoIterator<Item = (EgoState, Trajectory)>,
) -> Bank {
    let mut map: BTreeMap<(i64, i64), Vec<Trajectory>> = BTreeMap::new();
    let mut skipped = 0u64;
    for (ego, traj) in trajectories {
        let ok = ego.validate().is_ok()
            && traj.len() == config.stamps_s.len()
            && traj.iter().all(|w| w.is_finite());
        if !ok {
            skipped += 1;
            continue;
        }
        let key = (
            bin(ego.speed_mps, config.speed_bin_mps),
            bin(ego.yaw_rate_rad_per_s(), config.yaw_rate_bin_rad_per_s),
        );
        map.entry(key).or_default().push(traj);
    }
    Bank {
        version: BANK_VERSION,
        config,
        buckets: map
            .into_iter()
            .map(|((speed_bin, yaw_rate_bin), trajectories)| Bucket {
                speed_bin,
                yaw_rate_bin,
                trajectories,
            })
            .collect(),
        skipped,
    }
}

impl Bank {
    /// Trajectories in the bank.
    pub fn len(&self) -> usize {
        self.buckets.iter().map(|b| b.trajectories.len()).sum()
    }

    /// Whether the bank holds no trajectory.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Writes the bank as JSON.
    pub fn save(&self, path: &Path) -> Result<(), PlanError> {
        let io = |source| PlanError::Io {
            path: path.to_path_buf(),
            source,
        };
        let file = std::fs::File::create(path).map_err(io)?;
        let mut w = std::io::BufWriter::new(file);
        serde_json::to_writer(&mut w, self).map_err(|source| PlanError::Json {
            path: path.to_path_buf(),
            source,
        })?;
        std::io::Write::flush(&mut w).map_err(io)
    }

    /// Reads a bank written by [`Bank::save`]; checks the version and the config.
    pub fn load(path: &Path) -> Result<Bank, PlanError> {
        let file = std::fs::File::open(path).map_err(|source| PlanError::Io {
            path: path.to_path_buf(),
            source,
        })?;
        let bank: Bank =
            serde_json::from_reader(std::io::BufReader::new(file)).map_err(|source| {
                PlanError::Json {
                    path: path.to_path_buf(),
                    source,
                }
            })?;
        if bank.version != BANK_VERSION {
            return Err(PlanError::InvalidConfig {
                field: "bank.version",
                value: f64::from(bank.version),
                reason: "unsupported bank version",
            });
        }
        bank.validate()?;
        Ok(bank)
    }

    fn validate(&self) -> Result<(), PlanError> {
        let c = &self.config;
        for (field, v) in [
            ("bank.speed_bin_mps", c.speed_bin_mps),
            ("bank.yaw_rate_bin_rad_per_s", c.yaw_rate_bin_rad_per_s),
        ] {
            if !(v.is_finite() && v > 0.0) {
                return Err(PlanError::InvalidConfig {
                    field,
                    value: v,
                    reason: "must be finite and > 0",
                });
            }
        }
        if c.per_query > c.min_members {
            return Err(PlanError::InvalidConfig {
                field: "bank.per_query",
                value: c.per_query as f64,
                reason: "must not exceed min_members",
            });
        }
        for b in &self.buckets {
            for t in &b.trajectories {
                if t.len() != c.stamps_s.len() {
                    return Err(PlanError::ShapeMismatch {
                        what: "bank trajectory waypoints",
                        expected: c.stamps_s.len(),
                        got: t.len(),
                    });
                }
                crate::check_finite("bank trajectory", t)?;
            }
        }
        Ok(())
    }

    /// The bucket that serves `ego`: the nearest with at least `min_members`.
    pub fn nearest_bucket(&self, ego: &EgoState) -> Result<&Bucket, PlanError> {
        ego.validate()?;
        let c = &self.config;
        let qs = ego.speed_mps / c.speed_bin_mps;
        let qy = ego.yaw_rate_rad_per_s() / c.yaw_rate_bin_rad_per_s;
        let mut best: Option<(f64, &Bucket)> = None;
        for b in self
            .buckets
            .iter()
            .filter(|b| b.trajectories.len() >= c.min_members.max(1))
        {
            let ds = qs - (b.speed_bin as f64 + 0.5);
            let dy = qy - (b.yaw_rate_bin as f64 + 0.5);
            let d = ds * ds + dy * dy;
            if best.is_none_or(|(bd, _)| d < bd) {
                best = Some((d, b));
            }
        }
        best.map(|(_, b)| b).ok_or(PlanError::NoBucket {
            min_members: c.min_members,
            largest: self
                .buckets
                .iter()
                .map(|b| b.trajectories.len())
                .max()
                .unwrap_or(0),
        })
    }

    /// `per_query` candidates for `ego` from its nearest bucket, drawn with `seed`.
    pub fn candidates(&self, ego: &EgoState, seed: u64) -> Result<Candidates, PlanError> {
        let bucket = self.nearest_bucket(ego)?;
        let n = bucket.trajectories.len();
        let take = self.config.per_query.min(n);
        let mut idx: Vec<usize> = (0..n).collect();
        let mut rng = SplitMix64::new(seed);
        let mut out = Candidates::with_capacity(self.config.stamps_s.clone(), take);
        for i in 0..take {
            let j = i + rng.below(n - i);
            idx.swap(i, j);
            if let Some(t) = idx.get(i).and_then(|&k| bucket.trajectories.get(k)) {
                out.push(t)?;
            }
        }
        Ok(out)
    }
}
