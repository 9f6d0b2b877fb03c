//! Training by injected output gradients: the critic and the scorer compute the gradient of
//! their losses with respect to the network's outputs and send it; the trainer
//! back-propagates it through the network.

use std::collections::VecDeque;
use std::fmt;
use std::path::Path;

use burn::module::{Module, ModuleVisitor, Param};
use burn::optim::{AdamConfig, GradientsAccumulator, GradientsParams, ModuleOptimizer};
use burn::tensor::{Tensor, TensorData};

use crate::checkpoint::{self, TrainState};
use crate::net::tensor_to_vec;
use crate::{COST_OUTPUT, ForecastNet, ModelConfig, ModelError, OCCUPANCY_OUTPUT, train_device};

/// Optimisation settings (ALGORITHMS.md §8: Adam, lr 5e-4 divided by 10 every 5 epochs).
#[derive(Debug, Clone, PartialEq)]
pub struct TrainConfig {
    /// Learning rate of epoch 0.
    pub lr: f64,
    /// The learning rate is multiplied by `lr_decay` every this many epochs (0: never).
    pub lr_decay_every_epochs: usize,
    /// Factor of each decay.
    pub lr_decay: f64,
    /// Samples whose gradients are averaged into one Adam step (the batch size).
    pub accumulate: usize,
    /// Seed of the weight initialisation ([`ForecastNet::new_seeded`]).
    pub seed: u64,
}

impl Default for TrainConfig {
    /// The paper's schedule with a batch of 36 samples, seed 0.
    fn default() -> Self {
        Self {
            lr: 5e-4,
            lr_decay_every_epochs: 5,
            lr_decay: 0.1,
            accumulate: 36,
            seed: 0,
        }
    }
}

impl TrainConfig {
    /// Learning rate at `epoch`: `lr * lr_decay ^ (epoch / lr_decay_every_epochs)`.
    #[must_use]
    pub fn lr_at(&self, epoch: usize) -> f64 {
        if self.lr_decay_every_epochs == 0 {
            return self.lr;
        }
        let decays = i32::try_from(epoch / self.lr_decay_every_epochs).unwrap_or(i32::MAX);
        self.lr * self.lr_decay.powi(decays)
    }

    fn validate(&self) -> Result<(), ModelError> {
        if !(self.lr.is_finite() && self.lr > 0.0) {
            return Err(ModelError::TrainConfig(format!(
                "lr {} must be positive",
                self.lr
            )));
        }
        if !(self.lr_decay.is_finite() && self.lr_decay > 0.0) {
            return Err(ModelError::TrainConfig(format!(
                "lr_decay {} must be positive",
                self.lr_decay
            )));
        }
        if self.accumulate == 0 {
            return Err(ModelError::TrainConfig(
                "accumulate must be at least 1".into(),
            ));
        }
        Ok(())
    }
}

/// What [`Trainer::backward`] did.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Backward {
    /// The gradients were added; this many samples are pending.
    Accumulated(usize),
    /// The batch was full: an Adam step was applied.
    Stepped,
}

/// Trains a [`ForecastNet`] on the training device ([`train_device`]).
///
/// Per sample: [`Trainer::forward`] (keeps the outputs and their graph), then
/// [`Trainer::backward`] with the gradients of the loss w.r.t. both outputs. Gradients are
/// summed over `accumulate` samples and their mean is applied by one Adam step (done by
/// `backward` when the batch is full; [`Trainer::step`] flushes a partial batch).
///
/// Forwards queue: each `backward` differentiates the oldest forward not yet
/// differentiated. A forward made before the backwards of earlier samples gives the same
/// weights in the end as the sequential order, as long as no Adam step falls between them
/// ([`Trainer::can_forward_ahead`] says when).
/// (A backward on its own thread beside the next forward was tried: on the two cores of
/// the development machine both ran about 1.8 times slower, and training was slower;
/// BENCHMARKS.md.)
///
/// Batch norm runs in training mode with the statistics of the one sample in the forward
/// (over its H x W cells), and updates its running statistics once per sample.
pub struct Trainer {
    net: ForecastNet,
    optim: ModuleOptimizer,
    accum: GradientsAccumulator<ForecastNet>,
    pending: usize,
    /// The outputs (and their graphs) of the forwards not yet differentiated, oldest first.
    queued: VecDeque<(Tensor<4>, Tensor<4>)>,
    config: TrainConfig,
    epoch: usize,
    steps: u64,
}

impl fmt::Debug for Trainer {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("Trainer")
            .field("model", self.net.config())
            .field("config", &self.config)
            .field("epoch", &self.epoch)
            .field("steps", &self.steps)
            .field("pending", &self.pending)
            .finish_non_exhaustive()
    }
}

/// Adam as in PyTorch (the paper's framework): betas 0.9, 0.999, epsilon 1e-8.
fn adam() -> ModuleOptimizer {
    AdamConfig::new()
        .with_beta_1(0.9)
        .with_beta_2(0.999)
        .with_epsilon(1e-8)
        .init()
}

impl Trainer {
    /// A freshly initialised network (seeded by `train.seed`) and optimizer.
    ///
    /// # Errors
    /// [`ModelError::Config`] / [`ModelError::TrainConfig`] on invalid settings.
    pub fn new(config: &ModelConfig, train: TrainConfig) -> Result<Self, ModelError> {
        train.validate()?;
        let net = ForecastNet::new_seeded(config, &train_device(), train.seed)?;
        Ok(Self::from_parts(net, adam(), train, 0, 0))
    }

    fn from_parts(
        net: ForecastNet,
        optim: ModuleOptimizer,
        config: TrainConfig,
        epoch: usize,
        steps: u64,
    ) -> Self {
        Self {
            net,
            optim,
            accum: GradientsAccumulator::new(),
            pending: 0,
            queued: VecDeque::new(),
            config,
            epoch,
            steps,
        }
    }

    /// Forward of one sample `[C, H, W]` (row-major) in training mode; returns the outputs
    /// `(occupancy_logits, residual_cost)`, each `[horizons, H, W]`, and queues them for
    /// a [`Trainer::backward`].
    ///
    /// # Errors
    /// [`ModelError::InputLen`] / [`ModelError::InputShape`] on a bad input.
    pub fn forward(
        &mut self,
        input: &[f32],
        height: usize,
        width: usize,
    ) -> Result<(Vec<f32>, Vec<f32>), ModelError> {
        let x = self.net.input_tensor(input, height, width)?;
        let (occ, cost) = self.net.forward(x);
        let out = (tensor_to_vec(occ.clone())?, tensor_to_vec(cost.clone())?);
        self.queued.push_back((occ, cost));
        Ok(out)
    }

    /// Forwards made and not yet differentiated (nor dropped).
    #[must_use]
    pub fn queued(&self) -> usize {
        self.queued.len()
    }

    /// Whether a forward now computes what it would after the backwards of every queued
    /// forward: true when those backwards cannot fill the batch, so no Adam step changes
    /// the weights between them and the new forward. (Batch norm's running statistics
    /// follow the forwards' order, which stays the same.)
    #[must_use]
    pub fn can_forward_ahead(&self) -> bool {
        self.queued.is_empty() || self.pending + self.queued.len() < self.config.accumulate
    }

    /// Drops the oldest queued forward without differentiating it (a sample without
    /// gradients). Returns false if none was queued.
    pub fn drop_oldest(&mut self) -> bool {
        self.queued.pop_front().is_some()
    }

    /// Back-propagates the injected gradients `dL/d occupancy_logits` and
    /// `dL/d residual_cost` (each `[horizons, H, W]`, like the outputs of the oldest
    /// queued [`Trainer::forward`]) and adds the parameter gradients to the batch. The surrogate
    /// loss `sum(occ * grad_occ) + sum(cost * grad_cost)` has exactly these output
    /// gradients. When `accumulate` samples are in, applies an Adam step.
    ///
    /// # Errors
    /// [`ModelError::NoForward`] without a queued forward, [`ModelError::GradLen`] on a
    /// wrong size (the forward is then consumed too).
    pub fn backward(
        &mut self,
        grad_occ: &[f32],
        grad_cost: &[f32],
    ) -> Result<Backward, ModelError> {
        let grads = self.param_grads(grad_occ, grad_cost)?;
        Ok(self.add_to_batch(grads))
    }

    fn add_to_batch(&mut self, grads: GradientsParams) -> Backward {
        self.accum.accumulate(&self.net, grads);
        self.pending += 1;
        if self.pending >= self.config.accumulate {
            self.step();
            return Backward::Stepped;
        }
        Backward::Accumulated(self.pending)
    }

    /// The parameter gradients of the injected output gradients for the oldest queued
    /// forward, without adding them to the batch (what [`Trainer::backward`] accumulates).
    ///
    /// # Errors
    /// As [`Trainer::backward`].
    pub fn param_grads(
        &mut self,
        grad_occ: &[f32],
        grad_cost: &[f32],
    ) -> Result<GradientsParams, ModelError> {
        let (occ, cost) = self.queued.pop_front().ok_or(ModelError::NoForward)?;
        let g_occ = grad_tensor(&occ, grad_occ, OCCUPANCY_OUTPUT)?;
        let g_cost = grad_tensor(&cost, grad_cost, COST_OUTPUT)?;
        let surrogate = occ.mul(g_occ).sum().add(cost.mul(g_cost).sum());
        Ok(GradientsParams::from_grads(surrogate.backward(), &self.net))
    }

    /// Applies one Adam step with the mean of the pending gradients at the current epoch's
    /// learning rate. Returns false (and does nothing) if none are pending.
    pub fn step(&mut self) -> bool {
        if self.pending == 0 {
            return false;
        }
        let mut grads = self.accum.grads();
        // `pending` is at most `accumulate`, far below f32's exact integer range.
        let factor = 1.0 / self.pending as f32;
        self.net.visit(&mut ScaleGrads {
            grads: &mut grads,
            factor,
        });
        let lr = self.lr();
        self.net = self.optim.step(lr, self.net.clone(), grads);
        self.pending = 0;
        self.steps += 1;
        true
    }

    /// Sets the epoch (0-based), which selects the learning rate of the next steps.
    pub fn set_epoch(&mut self, epoch: usize) {
        self.epoch = epoch;
    }

    /// The current epoch.
    #[must_use]
    pub fn epoch(&self) -> usize {
        self.epoch
    }

    /// The learning rate of the next step.
    #[must_use]
    pub fn lr(&self) -> f64 {
        self.config.lr_at(self.epoch)
    }

    /// Adam steps applied so far (including those before a resume).
    #[must_use]
    pub fn steps(&self) -> u64 {
        self.steps
    }

    /// Samples whose gradients wait for the next step.
    #[must_use]
    pub fn pending(&self) -> usize {
        self.pending
    }

    /// The training config.
    #[must_use]
    pub fn train_config(&self) -> &TrainConfig {
        &self.config
    }

    /// The network being trained (on the autodiff device, in training state).
    #[must_use]
    pub fn net(&self) -> &ForecastNet {
        &self.net
    }

    /// An inference copy of the network: no autodiff, batch norm with running statistics.
    #[must_use]
    pub fn eval_net(&self) -> ForecastNet {
        self.net.valid()
    }

    /// Writes a checkpoint: the weights and batch-norm statistics as safetensors at `path`
    /// (metadata: model config, epoch, steps), and Adam's state (moments, step counts) in
    /// burn's burnpack format at `<path>.adam`. Gradients of a partial batch are not saved
    /// (save after [`Trainer::step`]).
    ///
    /// # Errors
    /// [`ModelError::Checkpoint`] naming the file that could not be written.
    pub fn save(&self, path: &Path) -> Result<(), ModelError> {
        if self.pending > 0 {
            tracing::warn!(
                pending = self.pending,
                "saving a checkpoint with a partial batch: its gradients are not saved"
            );
        }
        let state = TrainState {
            epoch: self.epoch,
            steps: self.steps,
        };
        checkpoint::save(&self.net, Some((&self.optim, state)), path)
    }

    /// Resumes from a checkpoint written by [`Trainer::save`]: weights, batch-norm
    /// statistics, Adam's state, epoch and step count. A weights-only checkpoint
    /// ([`ForecastNet::save`]) starts Adam afresh at epoch 0.
    ///
    /// # Errors
    /// [`ModelError::Checkpoint`] if a file is missing, truncated or corrupt, if the
    /// checkpoint's config differs from `config`, or if a tensor is missing, unexpected or
    /// of the wrong shape; never silently random weights.
    pub fn load(path: &Path, config: &ModelConfig, train: TrainConfig) -> Result<Self, ModelError> {
        train.validate()?;
        let loaded = checkpoint::load(path, config, &train_device(), true)?;
        let (optim, state) = match loaded.optimizer {
            Some(bytes) => {
                let optim = adam()
                    .from_bytes(bytes)
                    .map_err(|e| ModelError::Checkpoint {
                        path: checkpoint::optimizer_path(path),
                        what: format!("optimizer state: {e}"),
                    })?;
                (optim, loaded.state)
            }
            None => (adam(), TrainState::default()),
        };
        Ok(Self::from_parts(
            loaded.net,
            optim,
            train,
            state.epoch,
            state.steps,
        ))
    }
}

fn grad_tensor(
    out: &Tensor<4>,
    grad: &[f32],
    output: &'static str,
) -> Result<Tensor<4>, ModelError> {
    let dims = out.dims();
    let expected = dims.iter().product::<usize>();
    if grad.len() != expected {
        return Err(ModelError::GradLen {
            output,
            got: grad.len(),
            expected,
        });
    }
    // Created without `require_grad`: a constant of the surrogate loss.
    Ok(Tensor::from_data(
        TensorData::new(grad.to_vec(), dims),
        &out.device(),
    ))
}

/// Multiplies every parameter gradient by `factor` (sum -> mean over the batch).
struct ScaleGrads<'a> {
    grads: &'a mut GradientsParams,
    factor: f32,
}

impl ModuleVisitor for ScaleGrads<'_> {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        if let Some(grad) = self.grads.remove::<D>(param.id) {
            self.grads
                .register::<D>(param.id, grad.mul_scalar(self.factor));
        }
    }
}
