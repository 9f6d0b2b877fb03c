//! Checkpoints: weights (and batch-norm running statistics) as safetensors, with the model
//! config and training progress in its metadata; Adam's state beside it as burnpack.
//!
//! `<path>`: safetensors, tensors named by their module path (`blocks.0.layers.0.conv.weight`,
//! `occupancy.head.bias`, `cost.up1.bn.running_var`, ...), metadata:
//! - `occ.format` = [`FORMAT`];
//! - `occ.model_config` = the [`ModelConfig`] as JSON;
//! - with optimizer state: `occ.epoch`, `occ.steps`, and `occ.adam_len` / `occ.adam_fnv1a64`,
//!   the size and FNV-1a hash of `<path>.adam`, so a stale or foreign optimizer file is
//!   refused rather than applied.
//!
//! `<path>.adam`: `ModuleOptimizer::into_bytes` (burnpack): Adam's moments and per-parameter
//! step counts, keyed by parameter id (ids are assigned in a fixed order, see
//! [`ForecastNet::new`], so they match across processes). Both files are written to a
//! temporary sibling and renamed into place.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use burn::module::Module;
use burn::optim::ModuleOptimizer;
use burn::store::{ModuleSnapshot, SafetensorsStore};
use burn::tensor::{Bytes, Device};

use crate::{ForecastNet, ModelConfig, ModelError};

/// Value of the `occ.format` metadata key.
pub const FORMAT: &str = "occ-model/1";
const FORMAT_KEY: &str = "occ.format";
const CONFIG_KEY: &str = "occ.model_config";
const EPOCH_KEY: &str = "occ.epoch";
const STEPS_KEY: &str = "occ.steps";
const ADAM_LEN_KEY: &str = "occ.adam_len";
const ADAM_HASH_KEY: &str = "occ.adam_fnv1a64";

/// Training progress stored with the optimizer state.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub(crate) struct TrainState {
    pub epoch: usize,
    pub steps: u64,
}

/// What [`load`] read.
pub(crate) struct Loaded {
    pub net: ForecastNet,
    pub optimizer: Option<Bytes>,
    pub state: TrainState,
}

/// The optimizer state file of checkpoint `path`: `<path>.adam`.
pub(crate) fn optimizer_path(path: &Path) -> PathBuf {
    let mut name = path.as_os_str().to_owned();
    name.push(".adam");
    PathBuf::from(name)
}

fn err(path: &Path, what: impl Into<String>) -> ModelError {
    ModelError::Checkpoint {
        path: path.to_path_buf(),
        what: what.into(),
    }
}

fn fnv1a64(bytes: &[u8]) -> u64 {
    bytes.iter().fold(0xcbf2_9ce4_8422_2325_u64, |h, &b| {
        (h ^ u64::from(b)).wrapping_mul(0x0000_0100_0000_01b3)
    })
}

/// Writes `bytes` to a temporary sibling of `path`, then renames it into place.
fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), ModelError> {
    let mut tmp = path.as_os_str().to_owned();
    tmp.push(format!(".{}.tmp", std::process::id()));
    let tmp = PathBuf::from(tmp);
    std::fs::write(&tmp, bytes)
        .map_err(|e| err(path, format!("cannot write {}: {e}", tmp.display())))?;
    std::fs::rename(&tmp, path).map_err(|e| {
        let _ = std::fs::remove_file(&tmp);
        err(
            path,
            format!("cannot rename {} into place: {e}", tmp.display()),
        )
    })
}

/// Saves `net` (its inference view: batch-norm statistics synchronised) at `path`, and the
/// optimizer state at `<path>.adam` if given.
pub(crate) fn save(
    net: &ForecastNet,
    optimizer: Option<(&ModuleOptimizer, TrainState)>,
    path: &Path,
) -> Result<(), ModelError> {
    let mut store = SafetensorsStore::from_file(path)
        .overwrite(true)
        .metadata(FORMAT_KEY, FORMAT)
        .metadata(CONFIG_KEY, net.config().to_json()?);
    if let Some((optim, state)) = optimizer {
        let adam_path = optimizer_path(path);
        let bytes = optim
            .into_bytes()
            .map_err(|e| err(&adam_path, format!("optimizer state: {e}")))?;
        write_atomic(&adam_path, &bytes)?;
        store = store
            .metadata(EPOCH_KEY, state.epoch.to_string())
            .metadata(STEPS_KEY, state.steps.to_string())
            .metadata(ADAM_LEN_KEY, bytes.len().to_string())
            .metadata(ADAM_HASH_KEY, format!("{:016x}", fnv1a64(&bytes)));
    }
    net.valid()
        .save_into(&mut store)
        .map_err(|e| err(path, format!("cannot save weights: {e}")))
}

fn meta_parse<T: std::str::FromStr>(
    meta: &HashMap<String, String>,
    key: &str,
    path: &Path,
) -> Result<T, ModelError> {
    let value = meta
        .get(key)
        .ok_or_else(|| err(path, format!("metadata `{key}` missing")))?;
    value
        .parse()
        .map_err(|_| err(path, format!("metadata `{key}` = {value:?} is not valid")))
}

/// Loads a checkpoint for `config` onto `device`; reads the optimizer state if
/// `with_optimizer` and the checkpoint has one.
pub(crate) fn load(
    path: &Path,
    config: &ModelConfig,
    device: &Device,
    with_optimizer: bool,
) -> Result<Loaded, ModelError> {
    let bytes = std::fs::read(path).map_err(|e| err(path, format!("cannot read: {e}")))?;
    let (_, header) = safetensors::SafeTensors::read_metadata(&bytes).map_err(|e| {
        err(
            path,
            format!("not a complete safetensors file ({e}); truncated or corrupt"),
        )
    })?;
    let meta = header.metadata().clone().unwrap_or_default();
    match meta.get(FORMAT_KEY) {
        Some(f) if f == FORMAT => {}
        Some(f) => return Err(err(path, format!("format {f:?}, expected {FORMAT:?}"))),
        None => {
            return Err(err(
                path,
                format!("no `{FORMAT_KEY}` metadata: not an occ-model checkpoint"),
            ));
        }
    }
    let saved_json = meta
        .get(CONFIG_KEY)
        .ok_or_else(|| err(path, format!("metadata `{CONFIG_KEY}` missing")))?;
    let saved = ModelConfig::from_json(saved_json)
        .map_err(|e| err(path, format!("metadata `{CONFIG_KEY}`: {e}")))?;
    if saved != *config {
        return Err(err(
            path,
            format!(
                "model config mismatch: checkpoint has {saved_json}, expected {}",
                config.to_json()?
            ),
        ));
    }

    let mut net = ForecastNet::new(config, device)?;
    let mut store = SafetensorsStore::from_bytes(Some(bytes))
        .validate(true)
        .allow_partial(false);
    let result = net
        .load_from(&mut store)
        .map_err(|e| err(path, format!("weights: {e}")))?;
    if !result.errors.is_empty() || !result.missing.is_empty() || !result.unused.is_empty() {
        return Err(err(
            path,
            format!("weights do not match the network: {result}"),
        ));
    }

    let mut optimizer = None;
    let mut state = TrainState::default();
    if with_optimizer && meta.contains_key(ADAM_HASH_KEY) {
        let adam_path = optimizer_path(path);
        let len: usize = meta_parse(&meta, ADAM_LEN_KEY, path)?;
        let hash = meta.get(ADAM_HASH_KEY).cloned().unwrap_or_default();
        let adam = std::fs::read(&adam_path).map_err(|e| {
            err(
                &adam_path,
                format!("optimizer state of {}: {e}", path.display()),
            )
        })?;
        if adam.len() != len || format!("{:016x}", fnv1a64(&adam)) != hash {
            return Err(err(
                &adam_path,
                format!(
                    "optimizer state does not belong to {} ({} bytes, expected {len} with hash {hash})",
                    path.display(),
                    adam.len()
                ),
            ));
        }
        optimizer = Some(Bytes::from_bytes_vec(adam));
        state = TrainState {
            epoch: meta_parse(&meta, EPOCH_KEY, path)?,
            steps: meta_parse(&meta, STEPS_KEY, path)?,
        };
    }
    Ok(Loaded {
        net,
        optimizer,
        state,
    })
}

impl ForecastNet {
    /// Saves the weights and batch-norm statistics as safetensors at `path` (metadata:
    /// format and model config; no optimizer state).
    ///
    /// # Errors
    /// [`ModelError::Checkpoint`] if the file cannot be written.
    pub fn save(&self, path: &Path) -> Result<(), ModelError> {
        save(self, None, path)
    }

    /// Loads a checkpoint written by [`ForecastNet::save`] or [`crate::Trainer::save`] onto
    /// `device` ([`crate::cpu_device`] for inference: the result is in eval mode there).
    ///
    /// # Errors
    /// [`ModelError::Checkpoint`] if the file is missing, truncated or corrupt, was written
    /// for another config, or its tensors do not match the network.
    pub fn load(path: &Path, config: &ModelConfig, device: &Device) -> Result<Self, ModelError> {
        let net = load(path, config, device, false)?.net;
        Ok(if device.is_autodiff() {
            net
        } else {
            net.valid()
        })
    }
}
