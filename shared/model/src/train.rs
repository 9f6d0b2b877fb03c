//! Training by injected output gradients: the critic and the scorer compute the gradient of
//! their losses with respect to the network's outputs and send it; the trainer
//! back-propagates it through the network.

use std::collections::VecDeque;
use std::fmt;
use std::path::Path;
use std::thread::JoinHandle;
use std::time::Duration;

use crossbeam_channel::{Receiver, RecvTimeoutError, Sender};
use occ_clock::Stopwatch;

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
///
/// Each forward runs on a fork of the network: the same weights and batch-norm running
/// statistics, its own autodiff leaves. burn's autodiff keeps the graphs that share a
/// node under one lock and a backward holds it throughout, so forwards of the one
/// network would wait for the backward before them; on forks they do not. With
/// [`Trainer::spawn_backward_worker`], [`Trainer::submit_backward`] hands a backward to a
/// thread of its own, to run beside the next forward, and [`Trainer::collect_backward`]
/// adds the results to the batch in the order they were submitted, so the weights are
/// those of the sequential order.
///
/// Batch norm runs in training mode with the statistics of the one sample in the forward
/// (over its H x W cells), and updates its running statistics once per sample.
pub struct Trainer {
    net: ForecastNet,
    optim: ModuleOptimizer,
    accum: GradientsAccumulator<ForecastNet>,
    pending: usize,
    /// The forwards not yet differentiated, oldest first.
    queued: VecDeque<Forwarded>,
    /// The thread backwards are handed to, if started.
    worker: Option<BackwardWorker>,
    /// Backwards submitted and not yet collected (on the worker, or done inline and kept
    /// in `ready`).
    running: usize,
    /// Backwards done inline by `submit_backward` (no worker), to be collected.
    ready: VecDeque<BackwardDone>,
    config: TrainConfig,
    epoch: usize,
    steps: u64,
    /// The all-reduce of a data-parallel job ([`Trainer::set_reduce`]); `None` alone.
    reduce: Option<Box<dyn GradReduce>>,
}

/// The all-reduce of a data-parallel job, as the trainer uses it: the element-wise sum of
/// every rank's buffer, the same on every rank (occ-collective's, through the stage's
/// `--grad-reduce` socket).
pub trait GradReduce: Send {
    /// Sums `buf` across the ranks. Every rank calls it as often, with one length.
    ///
    /// # Errors
    /// Why the ranks could not sum (a peer died, a time limit).
    fn all_reduce_sum(&mut self, buf: Vec<f32>) -> Result<Vec<f32>, String>;
    /// The number of ranks.
    fn world(&self) -> usize;
}

impl fmt::Debug for Trainer {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("Trainer")
            .field("model", self.net.config())
            .field("config", &self.config)
            .field("epoch", &self.epoch)
            .field("steps", &self.steps)
            .field("pending", &self.pending)
            .field("world", &self.reduce.as_ref().map_or(1, |r| r.world()))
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
            worker: None,
            running: 0,
            ready: VecDeque::new(),
            config,
            epoch,
            steps,
            reduce: None,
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
        let net = self.net.clone().fork(&train_device());
        let x = net.input_tensor(input, height, width)?;
        let (occ, cost) = net.forward(x);
        let out = (tensor_to_vec(occ.clone())?, tensor_to_vec(cost.clone())?);
        self.queued.push_back(Forwarded { occ, cost, net });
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
        let behind = self.queued.len() + self.running;
        behind == 0 || self.pending + behind < self.config.accumulate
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
    /// gradients. When `accumulate` samples are in, applies an Adam step. Runs on the
    /// calling thread.
    ///
    /// # Errors
    /// [`ModelError::NoForward`] without a queued forward, [`ModelError::GradLen`] on a
    /// wrong size (the forward is then consumed too), [`ModelError::BackwardWorker`] while
    /// submitted backwards are not all collected (the batch's order would change).
    pub fn backward(
        &mut self,
        grad_occ: &[f32],
        grad_cost: &[f32],
    ) -> Result<Backward, ModelError> {
        if self.running > 0 {
            return Err(ModelError::BackwardWorker(format!(
                "{} submitted backwards are not collected yet",
                self.running
            )));
        }
        let grads = self.param_grads(grad_occ, grad_cost)?;
        self.add_to_batch(grads)
    }

    /// Starts the thread that [`Trainer::submit_backward`] hands backwards to, with a
    /// rayon pool of `threads` (that thread its worker 0) for their kernels. Without it,
    /// `submit_backward` runs the backward on the calling thread.
    ///
    /// # Errors
    /// [`ModelError::BackwardWorker`] if `threads` is 0, a worker runs already, or the
    /// thread or its pool could not be made.
    pub fn spawn_backward_worker(&mut self, threads: usize) -> Result<(), ModelError> {
        if threads == 0 {
            return Err(ModelError::BackwardWorker(
                "the backward worker needs at least 1 thread".into(),
            ));
        }
        if self.worker.is_some() {
            return Err(ModelError::BackwardWorker(
                "a backward worker runs already".into(),
            ));
        }
        self.worker = Some(BackwardWorker::spawn(threads)?);
        Ok(())
    }

    /// Whether backwards go to a worker thread ([`Trainer::spawn_backward_worker`]).
    #[must_use]
    pub fn has_backward_worker(&self) -> bool {
        self.worker.is_some()
    }

    /// Hands the backward of the oldest queued forward, with these injected output
    /// gradients (as [`Trainer::backward`]), to the worker thread, or runs it now without
    /// one. Its parameter gradients join the batch at [`Trainer::collect_backward`].
    ///
    /// # Errors
    /// [`ModelError::NoForward`], [`ModelError::GradLen`] (the forward is then consumed
    /// too), [`ModelError::BackwardWorker`] if the worker is gone.
    pub fn submit_backward(
        &mut self,
        grad_occ: &[f32],
        grad_cost: &[f32],
    ) -> Result<(), ModelError> {
        let job = self.take_job(grad_occ, grad_cost)?;
        match &self.worker {
            Some(worker) => worker.submit(job)?,
            None => self.ready.push_back(job.run()),
        }
        self.running += 1;
        Ok(())
    }

    /// Backwards submitted and not yet collected.
    #[must_use]
    pub fn backwards_running(&self) -> usize {
        self.running
    }

    /// Waits at most `timeout` for the oldest submitted backward and adds its parameter
    /// gradients to the batch (an Adam step when it is full, as [`Trainer::backward`]).
    /// Returns what it did and the backward's own seconds, or `None` if none is submitted
    /// or it did not end in time.
    ///
    /// # Errors
    /// The backward's own error, or [`ModelError::BackwardWorker`] if the worker died.
    pub fn collect_backward(
        &mut self,
        timeout: Duration,
    ) -> Result<Option<(Backward, f64)>, ModelError> {
        if self.running == 0 {
            return Ok(None);
        }
        let done = match (self.ready.pop_front(), &self.worker) {
            (Some(done), _) => done,
            (None, Some(worker)) => match worker.done.recv_timeout(timeout) {
                Ok(done) => done,
                Err(RecvTimeoutError::Timeout) => return Ok(None),
                Err(RecvTimeoutError::Disconnected) => {
                    self.running = 0;
                    return Err(ModelError::BackwardWorker(
                        "the backward worker thread ended (it panicked)".into(),
                    ));
                }
            },
            (None, None) => {
                self.running = 0;
                return Err(ModelError::BackwardWorker(
                    "a submitted backward has no result".into(),
                ));
            }
        };
        self.running -= 1;
        let (grads, seconds) = done?;
        Ok(Some((self.add_to_batch(grads)?, seconds)))
    }

    fn add_to_batch(&mut self, grads: GradientsParams) -> Result<Backward, ModelError> {
        self.accum.accumulate(&self.net, grads);
        self.pending += 1;
        if self.pending >= self.config.accumulate {
            if self.reduce.is_some() {
                self.reduce_step(false)?;
            } else {
                self.step();
            }
            return Ok(Backward::Stepped);
        }
        Ok(Backward::Accumulated(self.pending))
    }

    /// Makes this trainer one rank of a data-parallel job: from now on a full batch (or
    /// [`Trainer::finish_batch`]) sums the batch gradients and sample counts of every rank
    /// and applies one Adam step with their mean, the same step on every rank. Ranks that
    /// start from the same weights and optimizer state therefore keep the same weights: `N`
    /// ranks with batch `B` train as one trainer with batch `N x B` on the same samples.
    pub fn set_reduce(&mut self, reduce: Box<dyn GradReduce>) {
        self.reduce = Some(reduce);
    }

    /// One data-parallel step: this rank's summed gradients, its sample count and whether it
    /// is `done` (no more samples this run) are all-reduced; a step is applied with the mean
    /// over every rank's samples when there are any. Returns (stepped, every rank is done).
    fn reduce_step(&mut self, done: bool) -> Result<(bool, bool), ModelError> {
        let grads = self.accum.grads();
        let mut buf = Vec::new();
        let mut flatten = FlattenGrads {
            grads: &grads,
            out: &mut buf,
            error: None,
        };
        self.net.visit(&mut flatten);
        if let Some(e) = flatten.error {
            return Err(e);
        }
        drop(grads);
        let n = buf.len();
        // counts are at most `accumulate` per rank: exact in f32
        buf.push(self.pending as f32);
        buf.push(if done { 1.0 } else { 0.0 });
        let reduce = self
            .reduce
            .as_mut()
            .ok_or_else(|| ModelError::Reduce("no all-reduce set".into()))?;
        let world = reduce.world();
        let sum = reduce.all_reduce_sum(buf).map_err(ModelError::Reduce)?;
        if sum.len() != n + 2 {
            return Err(ModelError::Reduce(format!(
                "{} values came back for {}",
                sum.len(),
                n + 2
            )));
        }
        self.pending = 0;
        let (total, dones) = (sum[n], sum[n + 1]);
        let stepped = total > 0.0;
        if stepped {
            let mut grads = GradientsParams::new();
            let mut unflatten = UnflattenGrads {
                values: &sum[..n],
                at: 0,
                grads: &mut grads,
            };
            self.net.visit(&mut unflatten);
            self.apply_step(grads, 1.0 / total);
        }
        // `world` is at most a few thousand ranks: exact in f32
        Ok((stepped, dones >= world as f32))
    }

    /// Ends this run's batches. Alone: the pending partial batch is applied (as
    /// [`Trainer::step`]). In a data-parallel job: this rank says it is done and keeps
    /// taking part in the steps of the ranks that are not, until every rank is done; so
    /// every rank applies the same steps. Returns the number of steps applied.
    ///
    /// # Errors
    /// [`ModelError::Reduce`] when the all-reduce fails.
    pub fn finish_batch(&mut self) -> Result<u64, ModelError> {
        if self.reduce.is_none() {
            return Ok(u64::from(self.step()));
        }
        let mut steps = 0;
        loop {
            let (stepped, all_done) = self.reduce_step(true)?;
            steps += u64::from(stepped);
            if all_done {
                return Ok(steps);
            }
        }
    }

    /// The oldest queued forward with its injected output gradients, as a backward to run
    /// ([`ModelError::NoForward`] without one; on [`ModelError::GradLen`] the forward is
    /// consumed too).
    fn take_job(&mut self, grad_occ: &[f32], grad_cost: &[f32]) -> Result<BackwardJob, ModelError> {
        let forwarded = self.queued.pop_front().ok_or(ModelError::NoForward)?;
        Ok(BackwardJob {
            grad_occ: grad_tensor(&forwarded.occ, grad_occ, OCCUPANCY_OUTPUT)?,
            grad_cost: grad_tensor(&forwarded.cost, grad_cost, COST_OUTPUT)?,
            forwarded,
        })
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
        Ok(self.take_job(grad_occ, grad_cost)?.backward())
    }

    /// Applies one Adam step with the mean of the pending gradients at the current epoch's
    /// learning rate. Returns false (and does nothing) if none are pending.
    pub fn step(&mut self) -> bool {
        if self.pending == 0 {
            return false;
        }
        let grads = self.accum.grads();
        // `pending` is at most `accumulate`, far below f32's exact integer range.
        let factor = 1.0 / self.pending as f32;
        self.apply_step(grads, factor);
        self.pending = 0;
        true
    }

    /// One Adam step with `grads` scaled by `factor` (sum -> mean).
    fn apply_step(&mut self, mut grads: GradientsParams, factor: f32) {
        self.net.visit(&mut ScaleGrads {
            grads: &mut grads,
            factor,
        });
        let lr = self.lr();
        self.net = self.optim.step(lr, self.net.clone(), grads);
        self.steps += 1;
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

/// One forward not yet differentiated: its outputs (with their graph) and the fork of the
/// network that made them.
struct Forwarded {
    occ: Tensor<4>,
    cost: Tensor<4>,
    net: ForecastNet,
}

/// A backward to run: a forward and the injected gradients of its two outputs.
struct BackwardJob {
    forwarded: Forwarded,
    grad_occ: Tensor<4>,
    grad_cost: Tensor<4>,
}

/// A backward's parameter gradients and its own seconds.
type BackwardDone = Result<(GradientsParams, f64), ModelError>;

impl BackwardJob {
    fn backward(self) -> GradientsParams {
        let Forwarded { occ, cost, net } = self.forwarded;
        let surrogate = occ
            .mul(self.grad_occ)
            .sum()
            .add(cost.mul(self.grad_cost).sum());
        GradientsParams::from_grads(surrogate.backward(), &net)
    }

    fn run(self) -> BackwardDone {
        let watch = Stopwatch::start();
        let grads = self.backward();
        Ok((grads, watch.elapsed_s()))
    }
}

/// The thread backwards run on, in submission order, in a rayon pool of its own.
struct BackwardWorker {
    /// `None` once dropping: closing it ends the thread's loop.
    jobs: Option<Sender<BackwardJob>>,
    done: Receiver<BackwardDone>,
    thread: Option<JoinHandle<()>>,
}

impl BackwardWorker {
    fn spawn(threads: usize) -> Result<Self, ModelError> {
        let (jobs, job_rx) = crossbeam_channel::unbounded::<BackwardJob>();
        let (done_tx, done) = crossbeam_channel::unbounded::<BackwardDone>();
        let (ready_tx, ready_rx) = crossbeam_channel::bounded::<Result<(), String>>(1);
        let thread = std::thread::Builder::new()
            .name("occ-backward".into())
            .spawn(move || {
                let pool = match rayon::ThreadPoolBuilder::new()
                    .num_threads(threads)
                    .use_current_thread()
                    .thread_name(|i| format!("occ-backward-{i}"))
                    .build()
                {
                    Ok(pool) => pool,
                    Err(e) => {
                        let _ = ready_tx.send(Err(e.to_string()));
                        return;
                    }
                };
                let _ = ready_tx.send(Ok(()));
                for job in job_rx {
                    if done_tx.send(pool.install(|| job.run())).is_err() {
                        return;
                    }
                }
            })
            .map_err(|e| ModelError::BackwardWorker(format!("spawning its thread: {e}")))?;
        match ready_rx.recv() {
            Ok(Ok(())) => {}
            Ok(Err(e)) => return Err(ModelError::BackwardWorker(format!("its thread pool: {e}"))),
            Err(_) => {
                return Err(ModelError::BackwardWorker(
                    "its thread ended before it was ready".into(),
                ));
            }
        }
        Ok(Self {
            jobs: Some(jobs),
            done,
            thread: Some(thread),
        })
    }

    fn submit(&self, job: BackwardJob) -> Result<(), ModelError> {
        self.jobs
            .as_ref()
            .ok_or_else(|| ModelError::BackwardWorker("it is stopping".into()))?
            .send(job)
            .map_err(|_| {
                ModelError::BackwardWorker("the backward worker thread ended (it panicked)".into())
            })
    }
}

impl Drop for BackwardWorker {
    fn drop(&mut self) {
        // closing the queue ends the thread after the backwards it holds
        self.jobs = None;
        if let Some(thread) = self.thread.take() {
            let _ = thread.join();
        }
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

/// Appends every trainable parameter's gradient to `out`, in the network's parameter order
/// (zeros for one without a gradient): the buffer a data-parallel step all-reduces.
struct FlattenGrads<'a> {
    grads: &'a GradientsParams,
    out: &'a mut Vec<f32>,
    error: Option<ModelError>,
}

impl ModuleVisitor for FlattenGrads<'_> {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        if !param.is_require_grad() {
            return;
        }
        let numel = param.val().shape().num_elements();
        match self.grads.get::<D>(param.id) {
            Some(grad) => match tensor_to_vec(grad) {
                Ok(values) if values.len() == numel => self.out.extend_from_slice(&values),
                Ok(values) => {
                    self.error = Some(ModelError::Reduce(format!(
                        "a gradient of {} values for a parameter of {numel}",
                        values.len()
                    )));
                    self.out.extend(std::iter::repeat_n(0.0, numel));
                }
                Err(e) => {
                    self.error = Some(e);
                    self.out.extend(std::iter::repeat_n(0.0, numel));
                }
            },
            None => self.out.extend(std::iter::repeat_n(0.0, numel)),
        }
    }
}

/// Registers every parameter's gradient from a buffer made by [`FlattenGrads`].
struct UnflattenGrads<'a> {
    values: &'a [f32],
    at: usize,
    grads: &'a mut GradientsParams,
}

impl ModuleVisitor for UnflattenGrads<'_> {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        if !param.is_require_grad() {
            return;
        }
        let value = param.val();
        let shape = value.shape();
        let numel = shape.num_elements();
        let end = (self.at + numel).min(self.values.len());
        let mut data = self.values[self.at..end].to_vec();
        data.resize(numel, 0.0);
        self.at = end;
        let grad = Tensor::<D>::from_data(TensorData::new(data, shape), &value.device());
        self.grads.register::<D>(param.id, grad);
    }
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
