//! The trainable backend of the forecaster stage (`--backend trainable`, train mode).
//!
//! Per frame: the BEV input `k` goes through the network ([`occ_model::Trainer::forward`]),
//! the forecast is published, and the stage waits for the frame's gradients, one message
//! each on `--grad-occ` (the critic: d loss / d occupancy logits) and `--grad-cost` (the
//! scorer: d loss / d residual cost), whichever of the two the graph wires (variant `il`
//! has no critic gradient). While it waits it forwards the next frame (`--in-flight 2`,
//! the default), unless the awaited frames' backwards could fill the batch: no Adam step
//! falls between a forward and the backwards before it, so the weights are those of the
//! sequential order ([`occ_model::Trainer::can_forward_ahead`]). The gradients are scaled
//! by `--occ-weight` / `--cost-weight`, injected
//! ([`occ_model::Trainer::submit_backward`]: on the backward worker thread beside the next
//! forward, `--backward-threads`, or on the stage thread with 0; gradient accumulation over
//! `--accumulate` frames in the frames' order, then an Adam step at the scheduled learning
//! rate of `--epoch`), and when the backward ends the frame is done: its lineage stamp is
//! what lets lock-step ingest publish further. A gradient flagged
//! `NO_GRADIENT` (the frame's future never came) skips the frame. When every gradient of a
//! frame is missing and one says `PAST_END` (the log ends before its future: the critic
//! saw the sweep flagged `END_OF_LOG`), no later frame of the log can be trained, and the
//! network no longer runs after one more frame ([`FORWARDS_PAST_END`]): the later
//! forecasts are zeros flagged `NOT_FORECAST`, each skipped when its messages come (28 of
//! a 20 s log's 200 frames, whose batch-norm statistics are then not taken). A frame
//! whose gradient a
//! restarted critic or scorer lost is skipped and counted (`lost`), never trained partly:
//! the restarted process first sends `LOST_THROUGH` (its predecessor's last input), or a
//! later frame's gradient comes first.
//!
//! Each trained frame appends a JSON line to `--train-log` (epoch, sweep, the weighted
//! `losses` and the unweighted `raw_losses` per gradient source (the critic's, the
//! scorer's max-margin loss), lr, Adam steps). At the end of the log, and on a stop request, the trainer is saved to
//! `--checkpoint-out` (safetensors); after the last frame the network is also exported to
//! `--export-onnx` (occ-onnx, batch norm folded). `--model CKPT` resumes a checkpoint;
//! without it the weights start from the seeded initialisation, and the log says so.

use std::collections::VecDeque;
use std::io::Write as _;
use std::path::PathBuf;
use std::time::Duration;

use occ_clock::Stopwatch;
use occ_geom::Grid;
use occ_graph::MessageType;
use occ_model::{ModelConfig, TrainConfig, Trainer};
use occ_msg::{FrameFlags, FrameHeader, TensorHeader};
use occ_stage::edges::grid_edge_spec;
use occ_stage::{InputId, StageContext, StageError};
use occ_transport::Subscriber;

/// The training settings of the forecaster stage.
#[derive(Debug, Clone, clap::Args)]
pub struct TrainArgs {
    /// The critic's gradient service (train mode).
    #[arg(long)]
    pub grad_occ: Option<String>,
    /// The scorer's gradient service (train mode).
    #[arg(long)]
    pub grad_cost: Option<String>,
    /// Weight of the critic's loss.
    #[arg(long, default_value_t = 1.0)]
    pub occ_weight: f32,
    /// Weight of the planner's loss.
    #[arg(long, default_value_t = 1.0)]
    pub cost_weight: f32,
    /// Frames whose gradients make one Adam step (the batch).
    #[arg(long, default_value_t = 8)]
    pub accumulate: usize,
    /// Learning rate of epoch 0 (divided by 10 every `--lr-decay-every` epochs).
    #[arg(long, default_value_t = 5e-4)]
    pub lr: f64,
    /// Epochs between the learning rate's divisions by 10 (0: never divided).
    #[arg(long, default_value_t = 5)]
    pub lr_decay_every: usize,
    /// The epoch, for the learning-rate schedule.
    #[arg(long, default_value_t = 0)]
    pub epoch: usize,
    /// Seed of the weight initialisation (without --model).
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Where to save the trainer (safetensors) at the end and on stop.
    #[arg(long)]
    pub checkpoint_out: Option<PathBuf>,
    /// Where to export the network as ONNX after the last frame.
    #[arg(long)]
    pub export_onnx: Option<PathBuf>,
    /// The JSON-lines training log to append to.
    #[arg(long)]
    pub train_log: Option<PathBuf>,
    /// What the network is trained for: ours, ff or il (a label stored in the checkpoint
    /// and the exported model; the gradients the graph wires make the difference).
    #[arg(long, default_value = "ours", value_parser = parse_variant)]
    pub variant: occ_model::Variant,
    /// The training forward's layers: fused (3x3 and transposed convolutions, batch
    /// norm with ReLU, each one op with its own backward), gemm (matrix products of burn
    /// ops) or burn (burn's conv modules; the slowest), for timing one against another
    /// (`occ_model::gemm::ConvPath`).
    #[arg(long, default_value = "fused", value_parser = ["fused", "gemm", "burn"])]
    pub train_conv: String,
    /// occ's option beyond the paper: the read-outs also see the input voxels and start
    /// as persistence (`ModelConfig::present_prior`). Give it to every run of one
    /// training: a checkpoint resumes only into the config it was saved with.
    #[arg(long)]
    pub present_prior: bool,
    /// Data-parallel training: the Unix socket of this worker's all-reduce bridge (`occ
    /// train --workers N` and `--rank R --world N` pass it). A full batch's gradients and
    /// sample count are summed with every other rank's before the one Adam step all ranks
    /// take; at the end of the log this rank goes on taking part until every rank is done.
    #[arg(long)]
    pub grad_reduce: Option<PathBuf>,
    /// Frames forwarded and awaiting their gradients at most: 2 forwards the next frame
    /// while the critic and the scorer work on the last one (the same weights as 1, the
    /// sequential order).
    #[arg(long, default_value_t = 2, value_parser = clap::value_parser!(u64).range(1..=2))]
    pub in_flight: u64,
    /// glibc's allocator: kept (large freed blocks stay with the process,
    /// `occ_model::alloc`) or default (glibc's own thresholds; to time one against the
    /// other).
    #[arg(long, default_value = "kept", value_parser = ["kept", "default"])]
    pub malloc: String,
    /// Threads of the backward worker: each frame's backward runs on a thread of its own
    /// beside the next frame's forward, and the batch adds them in the frames' order (the
    /// weights of the sequential order). 0 runs the backwards on the stage's thread.
    #[arg(long, default_value_t = 1)]
    pub backward_threads: usize,
}

fn parse_variant(name: &str) -> Result<occ_model::Variant, String> {
    occ_model::Variant::from_name(name)
        .ok_or_else(|| format!("unknown variant {name:?} (expected ours, ff or il)"))
}

/// Frames whose gradients came but whose backward has not ended, at most, when the next
/// frame is forwarded: the backward worker runs one at a time, and each held frame keeps
/// its forward's graph in memory.
const BACKWARDS_BEHIND: usize = 1;

/// Inputs still forwarded after the first frame whose future lies past the log's end,
/// whatever `--in-flight`: with 2 in flight the next one is forwarded before that is
/// known, and every forward updates batch norm's running statistics, so 1 in flight
/// forwards it too and both export the same model.
const FORWARDS_PAST_END: usize = 1;

/// The longest wait for a running backward when the trainer finishes.
const FINISH_BACKWARD_WAIT: Duration = Duration::from_secs(600);

/// One awaited gradient.
#[derive(Debug)]
struct GradInput {
    /// Whether this is the occupancy head's gradient (else the residual cost's).
    occupancy: bool,
    subscriber: Subscriber<TensorHeader>,
    id: InputId,
    weight: f32,
    /// The gradient of the awaited frame, once it came: `None` inside = NO_GRADIENT.
    got: Option<Option<FrameGradient>>,
    /// A gradient for a later frame (its sweep id) than the awaited one, kept for that
    /// frame: the awaited frames before it lost theirs (a restarted critic lost them).
    early: Option<(u64, Option<FrameGradient>)>,
    /// A restarted producer's [`FrameFlags::LOST_THROUGH`]: the gradients of the frames up
    /// to this sweep id that had not come are lost with its previous process.
    lost_through: Option<u64>,
    /// The awaited frame's message said `PAST_END`: its future lies past the log's end.
    past_end: bool,
}

/// One frame's gradient from one service: the weighted values and the loss it carried.
type FrameGradient = (Vec<f32>, Option<f32>);

/// The frame whose gradients are awaited.
#[derive(Debug, Clone, Copy)]
struct Awaiting {
    frame: FrameHeader,
    /// Whether the network ran (else the forecast was zeros flagged `NOT_FORECAST`, and
    /// the trainer holds no forward for it).
    forwarded: bool,
    /// Milliseconds of the forward (input conversion, network, read-back).
    forward_ms: f64,
    /// Seconds the stage has blocked waiting for this frame's gradients (with nothing
    /// else it could do).
    waited_s: f64,
    /// Seconds the stage has blocked waiting for this frame's backward to end.
    waited_backward_s: f64,
    /// Whether it was forwarded while an earlier frame awaited its gradients or its
    /// backward.
    ahead: bool,
}

/// A frame whose gradients are all in: its backward runs, or it was skipped. Frames are
/// done in the order they were forwarded.
#[derive(Debug)]
struct Behind {
    awaiting: Awaiting,
    /// The weighted and the raw losses of its gradients, while its backward runs; `None`
    /// for a frame skipped (counted when its gradients came).
    losses: Option<Losses>,
}

/// A frame's losses, one per gradient service: weighted, and raw.
type Losses = (Vec<Option<f32>>, Vec<Option<f32>>);

/// One trained sample's line in `--train-log`.
///
/// Where its time went, milliseconds: the forward; the wait, the time the stage blocked
/// for the frame's gradients with nothing else to do (the critic's and the scorer's work
/// and the hand-offs, less what the next frame's forward covered); the backward's own
/// time (on the backward worker, beside the next forward); the backward wait, the time
/// the stage blocked for that backward to end. Whether the frame was forwarded ahead,
/// while an earlier one awaited its gradients or its backward.
#[derive(Debug, Clone)]
struct SampleLog {
    sweep_id: u64,
    sample: u64,
    losses: Vec<Option<f32>>,
    raw_losses: Vec<Option<f32>>,
    loss: f32,
    forward_ms: f64,
    wait_ms: f64,
    backward_wait_ms: f64,
    ahead: bool,
}

/// The trainer inside the forecaster stage.
pub struct TrainableBackend {
    trainer: Trainer,
    /// The pool the network's forward and backward run in (`--threads`), the stage's own
    /// thread its worker 0. burn's CPU backend splits its kernels with rayon; from a
    /// thread outside a pool each of the hundreds of kernels of a sample is handed to
    /// rayon's global pool while the stage thread waits, and a sample took 1.2 to 1.7
    /// times as long (BENCHMARKS.md). The network itself must run on one thread: burn
    /// keeps a batch norm's running statistics per thread and averages them, so forwards
    /// on changing workers of a pool would change the exported model.
    pool: rayon::ThreadPool,
    grid: Grid,
    grads: Vec<GradInput>,
    /// The frames forwarded and awaiting their gradients, oldest first (the trainer's
    /// queue of forwards, in the same order; the frames not forwarded come after them).
    awaiting: VecDeque<Awaiting>,
    /// The frames before them whose gradients came, oldest first: backwards running, or
    /// skipped frames waiting for the backwards before them.
    behind: VecDeque<Behind>,
    input_f32: Vec<f32>,
    args: TrainArgs,
    trained: u64,
    skipped: u64,
    /// Frames skipped because a gradient service sent a later frame's gradient first: the
    /// awaited frame's was lost (a restart). Counted and warned, never trained on partly.
    lost: u64,
    /// The awaited frame lost a gradient ([`Self::lost`]).
    awaited_lost: bool,
    /// A frame's gradients all came without a gradient, one flagged `PAST_END`: the log
    /// ends before its future, so no later frame can be trained, and the later inputs are
    /// not forwarded (their forecasts are zeros flagged `NOT_FORECAST`).
    past_end: bool,
    /// Inputs still to forward since [`Self::past_end`] ([`FORWARDS_PAST_END`]).
    forwards_past_end: usize,
    /// Inputs not forwarded since [`Self::past_end`] (also counted in `skipped`).
    not_forwarded: u64,
    saved: bool,
}

impl std::fmt::Debug for TrainableBackend {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("TrainableBackend")
            .field("trained", &self.trained)
            .field("skipped", &self.skipped)
            .field("lost", &self.lost)
            .finish_non_exhaustive()
    }
}

/// The model config of a grid: the paper's network for `reference`, the small one otherwise.
pub fn model_config(grid: &Grid, reference: bool) -> ModelConfig {
    let channels = grid.input_channels();
    if reference {
        ModelConfig::reference(channels, grid.horizons())
    } else {
        ModelConfig::cpu(channels, grid.horizons())
    }
}

impl TrainableBackend {
    /// Builds (or resumes, with `model`) the trainer, running the network on `threads`,
    /// and subscribes to the gradients (`edge`: subscribers and queue depth of each).
    pub fn open(
        ctx: &mut StageContext,
        grid: &Grid,
        reference: bool,
        model: Option<&PathBuf>,
        args: &TrainArgs,
        threads: usize,
        edge: (usize, usize),
    ) -> Result<Self, StageError> {
        let (subscribers, depth) = edge;
        if threads == 0 {
            return Err(StageError::config("--threads", "must be at least 1"));
        }
        // `install` then runs on this thread; the pool (one a process) is never freed
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .use_current_thread()
            .thread_name(|i| format!("occ-train-{i}"))
            .build()
            .map_err(|e| StageError::runtime("the trainer's thread pool", e))?;
        if args.malloc == "kept" && !occ_model::alloc::keep_freed_memory() {
            tracing::debug!("the allocator's thresholds were not set (not glibc)");
        }
        let mut config = model_config(grid, reference).with_variant(args.variant);
        if args.present_prior {
            config = config.with_present_prior(crate::persistence::present_channels(grid));
        }
        let train = TrainConfig {
            lr: args.lr,
            lr_decay_every_epochs: args.lr_decay_every,
            accumulate: args.accumulate,
            seed: args.seed,
            ..TrainConfig::default()
        };
        let mut trainer = match model {
            Some(path) => Trainer::load(path, &config, train)
                .map_err(|e| StageError::config(format!("--model {}", path.display()), e))?,
            None => {
                tracing::warn!(
                    seed = args.seed,
                    "no --model: training starts from random weights"
                );
                Trainer::new(&config, train).map_err(|e| StageError::config("model", e))?
            }
        };
        trainer.set_epoch(args.epoch);
        if let Some(path) = &args.grad_reduce {
            let reduce = crate::reduce::SocketReduce::connect(path)
                .map_err(|e| StageError::config("--grad-reduce", e))?;
            trainer.set_reduce(Box::new(reduce));
        }
        if args.backward_threads > 0 {
            trainer
                .spawn_backward_worker(args.backward_threads)
                .map_err(|e| StageError::runtime("--backward-threads", e))?;
        }
        occ_model::gemm::set_path(
            occ_model::gemm::ConvPath::from_name(&args.train_conv)
                .unwrap_or(occ_model::gemm::ConvPath::Fused),
        );
        let hash = ctx.args().graph_hash.clone();
        let mut grads = Vec::new();
        for (service, message, weight) in [
            (&args.grad_occ, MessageType::GradOcc, args.occ_weight),
            (&args.grad_cost, MessageType::GradCost, args.cost_weight),
        ] {
            if let Some(service) = service {
                let spec = grid_edge_spec(message, service, grid, &hash, subscribers, depth)
                    .with_history(ctx.args().grid_history());
                let subscriber = ctx.transport().subscriber::<TensorHeader>(&spec)?;
                grads.push(GradInput {
                    occupancy: message == MessageType::GradOcc,
                    subscriber,
                    id: ctx.input(),
                    weight,
                    got: None,
                    early: None,
                    lost_through: None,
                    past_end: false,
                });
            }
        }
        if grads.is_empty() {
            return Err(StageError::config(
                "--grad-occ / --grad-cost",
                "the trainable backend needs at least one gradient service",
            ));
        }
        tracing::info!(
            epoch = args.epoch,
            lr = trainer.lr(),
            steps = trainer.steps(),
            params = config.param_count(),
            gradients = grads.len(),
            "trainer ready"
        );
        Ok(Self {
            trainer,
            pool,
            grid: grid.clone(),
            grads,
            awaiting: VecDeque::new(),
            behind: VecDeque::new(),
            input_f32: Vec::new(),
            args: args.clone(),
            trained: 0,
            skipped: 0,
            lost: 0,
            past_end: false,
            forwards_past_end: 0,
            not_forwarded: 0,
            awaited_lost: false,
            saved: false,
        })
    }

    /// Whether a forwarded frame is not done yet: its gradients or its backward are
    /// awaited.
    pub fn is_awaiting(&self) -> bool {
        !self.awaiting.is_empty() || !self.behind.is_empty()
    }

    /// Whether the next input may be forwarded now: fewer than `--in-flight` frames
    /// await their gradients, at most [`BACKWARDS_BEHIND`] frames wait for their backward,
    /// the last one forwarded is not the log's last, and no Adam step can fall between
    /// their backwards and the new forward.
    pub fn can_take_input(&self) -> bool {
        let last = self
            .awaiting
            .back()
            .or_else(|| self.behind.back().map(|b| &b.awaiting));
        usize::try_from(self.args.in_flight)
            .is_ok_and(|n| self.awaiting.len() < n && self.behind.len() <= BACKWARDS_BEHIND)
            && last.is_none_or(|a| a.frame.flags & FrameFlags::END_OF_LOG == 0)
            && self.trainer.can_forward_ahead()
    }

    /// Forward of one BEV input into the two heads; the frame is then awaited. Returns
    /// whether the network ran: past the log's end ([`Self::past_end`]) the heads are
    /// zeros, and the stage flags the forecast `NOT_FORECAST`.
    pub fn forward(
        &mut self,
        frame: FrameHeader,
        input_u8: &[u8],
        logits: &mut [f32],
        residual: &mut [f32],
    ) -> Result<bool, StageError> {
        let watch = Stopwatch::start();
        if self.past_end && self.forwards_past_end > 0 {
            self.forwards_past_end -= 1;
        } else if self.past_end {
            // no later frame of this log can be trained: the network does not run
            logits.fill(0.0);
            residual.fill(0.0);
            self.not_forwarded += 1;
            self.awaiting.push_back(Awaiting {
                frame,
                forwarded: false,
                forward_ms: 0.0,
                waited_s: 0.0,
                waited_backward_s: 0.0,
                ahead: false,
            });
            return Ok(false);
        }
        self.input_f32.clear();
        self.input_f32
            .extend(input_u8.iter().map(|&v| f32::from(v)));
        let (input, length, width) = (&self.input_f32, self.grid.length, self.grid.width);
        let trainer = &mut self.trainer;
        let (occ, cost) = self
            .pool
            .install(|| trainer.forward(input, length, width))
            .map_err(|e| StageError::runtime("forward", e))?;
        if occ.len() != logits.len() || cost.len() != residual.len() {
            return Err(StageError::runtime(
                "forward",
                format!(
                    "the network gave {} + {} values, the forecast holds {} + {}",
                    occ.len(),
                    cost.len(),
                    logits.len(),
                    residual.len()
                ),
            ));
        }
        logits.copy_from_slice(&occ);
        residual.copy_from_slice(&cost);
        let ahead = self.is_awaiting();
        self.awaiting.push_back(Awaiting {
            frame,
            forwarded: true,
            forward_ms: watch.elapsed_s() * 1e3,
            waited_s: 0.0,
            waited_backward_s: 0.0,
            ahead,
        });
        Ok(true)
    }

    /// Takes the gradients that came and hands their frames' backwards on; returns the
    /// oldest frame once it is done (trained, or skipped), whose stamp the stage then
    /// publishes. When the stage has nothing else to do (it cannot take the next input,
    /// [`TrainableBackend::can_take_input`], once the gradients that came are handed on)
    /// it waits, bounded, for what the oldest frame awaits: its backward, or its gradients.
    pub fn poll_gradients(
        &mut self,
        ctx: &mut StageContext,
    ) -> Result<Option<FrameHeader>, StageError> {
        self.dispatch_ready(ctx, false)?;
        if let Some(frame) = self.finish_oldest(Duration::ZERO)? {
            return Ok(Some(frame));
        }
        if self.can_take_input() {
            return Ok(None);
        }
        let bound = ctx.wait_budget().min(Duration::from_millis(50));
        let watch = Stopwatch::start();
        if self.behind.is_empty() {
            let dispatched = self.dispatch_ready(ctx, true);
            if let Some(front) = self.behind.front_mut().map(|b| &mut b.awaiting) {
                front.waited_s += watch.elapsed_s();
            } else if let Some(front) = self.awaiting.front_mut() {
                front.waited_s += watch.elapsed_s();
            }
            dispatched?;
            return self.finish_oldest(Duration::ZERO);
        }
        let done = self.finish_oldest(bound);
        if let Some(front) = self.behind.front_mut() {
            front.awaiting.waited_backward_s += watch.elapsed_s();
        }
        done
    }

    /// Hands on every awaited frame whose gradients are all in, oldest first; with
    /// `block`, waits (bounded) for the oldest one's.
    fn dispatch_ready(&mut self, ctx: &mut StageContext, block: bool) -> Result<(), StageError> {
        let mut block = block;
        while !self.awaiting.is_empty() {
            if !self.receive_gradients(ctx, std::mem::take(&mut block))? {
                return Ok(());
            }
            let Some(awaiting) = self.awaiting.pop_front() else {
                return Ok(());
            };
            self.dispatch(awaiting)?;
        }
        Ok(())
    }

    /// The oldest frame behind, once done: a skipped one at once, a trained one when its
    /// backward ends (waiting at most `timeout`), logged.
    fn finish_oldest(&mut self, timeout: Duration) -> Result<Option<FrameHeader>, StageError> {
        let Some(front) = self.behind.front() else {
            return Ok(None);
        };
        if front.losses.is_none() {
            return Ok(self.behind.pop_front().map(|b| b.awaiting.frame));
        }
        let trainer = &mut self.trainer;
        let Some((backward, backward_s)) = self
            .pool
            .install(|| trainer.collect_backward(timeout))
            .map_err(|e| reduce_error("backward", e))?
        else {
            return Ok(None);
        };
        let Some(Behind {
            awaiting,
            losses: Some((losses, raw_losses)),
        }) = self.behind.pop_front()
        else {
            return Err(StageError::runtime(
                "backward",
                "a backward ended for a frame that had none",
            ));
        };
        self.trained += 1;
        let sample = SampleLog {
            sweep_id: awaiting.frame.sweep_id,
            sample: self.trained,
            loss: losses.iter().flatten().sum(),
            losses,
            raw_losses,
            forward_ms: awaiting.forward_ms,
            wait_ms: awaiting.waited_s * 1e3,
            backward_wait_ms: awaiting.waited_backward_s * 1e3,
            ahead: awaiting.ahead,
        };
        self.log_line(
            &sample,
            matches!(backward, occ_model::Backward::Stepped),
            backward_s * 1e3,
        )?;
        Ok(Some(awaiting.frame))
    }

    /// Receives what came of the oldest awaited frame's gradients; true when all are in.
    fn receive_gradients(
        &mut self,
        ctx: &mut StageContext,
        block: bool,
    ) -> Result<bool, StageError> {
        let Some(awaiting) = self.awaiting.front() else {
            return Ok(false);
        };
        let want = awaiting.frame.sweep_id;
        for g in &mut self.grads {
            while g.got.is_none() {
                // a later frame's gradient that came first: this frame's is lost
                match g.early.take() {
                    Some((id, _)) if id < want => {}
                    Some((id, got)) if id == want => {
                        g.got = Some(got);
                        break;
                    }
                    Some(early) => {
                        g.early = Some(early);
                        g.got = Some(None);
                        self.awaited_lost = true;
                        break;
                    }
                    None => {}
                }
                if g.lost_through.is_some_and(|through| through >= want) {
                    g.got = Some(None);
                    self.awaited_lost = true;
                    break;
                }
                let timeout = if block {
                    ctx.wait_budget().min(Duration::from_millis(50))
                } else {
                    Duration::ZERO
                };
                let Some(sample) = ctx.receive(&g.subscriber, g.id, timeout)? else {
                    break;
                };
                let h = *sample.header();
                if h.frame.flags & FrameFlags::LOST_THROUGH != 0 {
                    let through = h.frame.sweep_id;
                    tracing::warn!(
                        service = g.subscriber.service(),
                        through,
                        want,
                        "a restarted stage lost the gradients its previous process had not sent: \
                         the awaited frames up to this sweep are skipped, not trained"
                    );
                    g.lost_through = Some(g.lost_through.map_or(through, |t| t.max(through)));
                    continue;
                }
                if h.frame.sweep_id < want {
                    tracing::warn!(got = h.frame.sweep_id, want, "stale gradient dropped");
                    continue;
                }
                let no_gradient = h.frame.flags & FrameFlags::NO_GRADIENT != 0;
                let got = if no_gradient {
                    None
                } else {
                    let values = sample.payload_f32()?;
                    Some((
                        values.iter().map(|v| v * g.weight).collect(),
                        h.frame.loss(),
                    ))
                };
                if h.frame.sweep_id > want {
                    tracing::warn!(
                        service = g.subscriber.service(),
                        got = h.frame.sweep_id,
                        want,
                        "a later frame's gradient came first: the awaited frame's was lost \
                         (a restarted stage lost it); the frame is skipped, not trained"
                    );
                    g.early = Some((h.frame.sweep_id, got));
                    continue;
                }
                g.past_end = no_gradient && h.frame.flags & FrameFlags::PAST_END != 0;
                g.got = Some(got);
            }
            if g.got.is_none() {
                return Ok(false);
            }
        }
        Ok(true)
    }

    /// Hands the backward of `awaiting` (the trainer's oldest forward) with the gradients
    /// received to the trainer; a frame without any gradient, or that lost one, is
    /// skipped and counted.
    fn dispatch(&mut self, awaiting: Awaiting) -> Result<(), StageError> {
        let want = awaiting.frame.sweep_id;
        let cells = self.grid.horizons() * self.grid.cells();
        let mut grad_occ = vec![0.0f32; cells];
        let mut grad_cost = vec![0.0f32; cells];
        let mut losses: Vec<Option<f32>> = Vec::new();
        let mut raw_losses: Vec<Option<f32>> = Vec::new();
        let mut any = false;
        for g in &mut self.grads {
            match g.got.take().flatten() {
                Some((values, loss)) => {
                    any = true;
                    losses.push(loss.map(|l| l * g.weight));
                    raw_losses.push(loss);
                    let target = if g.occupancy {
                        &mut grad_occ
                    } else {
                        &mut grad_cost
                    };
                    if values.len() != target.len() {
                        return Err(StageError::runtime(
                            "gradients",
                            format!(
                                "a gradient of {} values, the heads hold {}",
                                values.len(),
                                target.len()
                            ),
                        ));
                    }
                    target.copy_from_slice(&values);
                }
                None => {
                    losses.push(None);
                    raw_losses.push(None);
                }
            }
        }
        let past_end = self
            .grads
            .iter_mut()
            .fold(false, |seen, g| std::mem::take(&mut g.past_end) | seen);
        let forwarded = awaiting.forwarded;
        let skipped = Behind {
            awaiting,
            losses: None,
        };
        if forwarded && past_end && !any && !self.past_end {
            self.past_end = true;
            let ahead = self.awaiting.iter().filter(|a| a.forwarded).count();
            self.forwards_past_end = FORWARDS_PAST_END.saturating_sub(ahead);
            tracing::debug!(
                sweep_id = want,
                "the log ends before this frame's future: the later inputs are not forwarded"
            );
        }
        if !forwarded {
            if any {
                tracing::warn!(
                    sweep_id = want,
                    "a gradient for a frame that was not forwarded (past the log's end): ignored"
                );
            }
            std::mem::take(&mut self.awaited_lost);
            self.skipped += 1;
            self.behind.push_back(skipped);
            return Ok(());
        }
        if std::mem::take(&mut self.awaited_lost) {
            self.trainer.drop_oldest();
            self.lost += 1;
            tracing::warn!(
                sweep_id = want,
                lost = self.lost,
                "frame skipped: a gradient was lost"
            );
            self.behind.push_back(skipped);
            return Ok(());
        }
        if !any {
            self.trainer.drop_oldest();
            self.skipped += 1;
            tracing::debug!(sweep_id = want, "no gradient for this frame: skipped");
            self.behind.push_back(skipped);
            return Ok(());
        }
        let trainer = &mut self.trainer;
        self.pool
            .install(|| trainer.submit_backward(&grad_occ, &grad_cost))
            .map_err(|e| StageError::runtime("backward", e))?;
        self.behind.push_back(Behind {
            awaiting,
            losses: Some((losses, raw_losses)),
        });
        Ok(())
    }

    fn log_line(
        &self,
        sample: &SampleLog,
        stepped: bool,
        backward_ms: f64,
    ) -> Result<(), StageError> {
        let Some(path) = &self.args.train_log else {
            return Ok(());
        };
        let fmt = |v: Option<f32>| v.map_or_else(|| "null".to_string(), |l| format!("{l}"));
        let line = format!(
            "{{\"epoch\":{},\"sample\":{},\"sweep_id\":{},\"loss\":{},\"losses\":[{}],\"raw_losses\":[{}],\"lr\":{},\"steps\":{},\"stepped\":{},\"forward_ms\":{:.2},\"wait_ms\":{:.2},\"backward_ms\":{:.2},\"backward_wait_ms\":{:.2},\"ahead\":{}}}\n",
            self.args.epoch,
            sample.sample,
            sample.sweep_id,
            if sample.loss.is_finite() {
                format!("{}", sample.loss)
            } else {
                "null".to_string()
            },
            sample
                .losses
                .iter()
                .map(|l| fmt(*l))
                .collect::<Vec<_>>()
                .join(","),
            sample
                .raw_losses
                .iter()
                .map(|l| fmt(*l))
                .collect::<Vec<_>>()
                .join(","),
            self.trainer.lr(),
            self.trainer.steps(),
            stepped,
            sample.forward_ms,
            sample.wait_ms,
            backward_ms,
            sample.backward_wait_ms,
            sample.ahead
        );
        let mut file = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(path)
            .map_err(|e| StageError::runtime(format!("--train-log {}", path.display()), e))?;
        file.write_all(line.as_bytes())
            .map_err(|e| StageError::runtime(format!("--train-log {}", path.display()), e))
    }

    /// Saves the checkpoint (once) and, with `export`, the ONNX model.
    pub fn finish(&mut self, export: bool) -> Result<(), StageError> {
        if self.saved {
            return Ok(());
        }
        self.saved = true;
        // the backwards handed on are trained (a stop drops the frames whose gradients
        // had not come)
        while !self.behind.is_empty() {
            if self.finish_oldest(FINISH_BACKWARD_WAIT)?.is_none() {
                return Err(StageError::runtime(
                    "backward",
                    format!(
                        "a backward did not end in {} s",
                        FINISH_BACKWARD_WAIT.as_secs()
                    ),
                ));
            }
        }
        let trainer = &mut self.trainer;
        self.pool
            .install(|| trainer.finish_batch())
            .map_err(|e| reduce_error("the last batch", e))?;
        if let Some(path) = &self.args.checkpoint_out {
            self.trainer.save(path).map_err(|e| {
                StageError::runtime(format!("--checkpoint-out {}", path.display()), e)
            })?;
            tracing::info!(path = %path.display(), steps = self.trainer.steps(), "checkpoint saved");
        }
        if export && let Some(path) = &self.args.export_onnx {
            let [c, l, w] = self.grid.input_shape();
            let spec = self
                .trainer
                .eval_net()
                .to_spec([1, c, l, w])
                .map_err(|e| StageError::runtime("export", e))?;
            occ_onnx::write_onnx(&spec, path)
                .map_err(|e| StageError::runtime(format!("--export-onnx {}", path.display()), e))?;
            tracing::info!(path = %path.display(), "ONNX model exported");
        }
        tracing::info!(
            trained = self.trained,
            skipped = self.skipped,
            not_forwarded = self.not_forwarded,
            lost = self.lost,
            "training run done"
        );
        Ok(())
    }
}

/// A trainer error as the stage reports it. A failed data-parallel all-reduce is a
/// configuration-class error: restarting this one rank cannot rejoin the job's step (its
/// batch is lost and the other ranks went on or stopped), so the supervisor must not.
fn reduce_error(what: &str, e: occ_model::ModelError) -> StageError {
    match e {
        occ_model::ModelError::Reduce(reason) => StageError::config("--grad-reduce", reason),
        other => StageError::runtime(what, other),
    }
}
