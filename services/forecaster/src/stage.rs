//! The forecaster as a stage process: the BEV input in, the forecast out, in place.
//!
//! [`ForecasterStage`] subscribes to `--bev-input` (u8 `[T_in * H, L, W]`), runs the backend
//! (`--backend persistence|onnx`, `--model M.onnx`, `--threads N`), and writes occupancy logits
//! and residual cost straight into a loaned `--forecast` sample (f32 `[2, T_out, L, W]`,
//! channel 0 logits, channel 1 residual cost). The output header keeps the input's lineage
//! (`sweep_id`, `sensor_time_ns`, `ingest_mono_ns`, flags) and its `grid_from_sensor`. After
//! an input flagged END_OF_LOG the stage is done.
//!
//! A model whose input or outputs do not match the graph's grid is refused in `init` with
//! both shapes in the message (exit code 78: never restarted).

use std::path::PathBuf;
use std::time::Duration;

use occ_geom::{Grid, Profile};
use occ_graph::MessageType;
use occ_msg::{DType, FrameFlags, FrameHeader, TensorHeader};
use occ_stage::edges::{DEFAULT_EDGE_SUBSCRIBERS, DEFAULT_QUEUE_DEPTH, grid_edge_spec};
use occ_stage::{InputId, Stage, StageContext, StageError, Step};
use occ_transport::{Publisher, Subscriber};

use crate::trainable::{TrainArgs, TrainableBackend};
use crate::{Backend, OnnxForecaster, Persistence};

/// How long a trainer with a frame in flight waits for the next input before it looks for
/// the gradients again.
const AHEAD_INPUT_WAIT: Duration = Duration::from_millis(2);

/// Which backend the stage runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum BackendKind {
    /// The last observed occupancy carried forward.
    Persistence,
    /// An ONNX model (`--model`) run by tract.
    Onnx,
    /// The trainable network (train mode): `--model` resumes a checkpoint.
    Trainable,
}

/// The forecaster stage's own arguments.
#[derive(Debug, Clone, clap::Args)]
pub struct ForecasterArgs {
    /// Grid profile: cpu, cpu_ahead or reference.
    #[arg(long, default_value = "cpu")]
    pub profile: String,
    /// The vehicle's footprint in the sensor frame, `x_min_m,x_max_m,y_min_m,y_max_m`, in
    /// place of the profile's ego box (the graph file's `[graph] ego_box`).
    #[arg(long, allow_hyphen_values = true)]
    pub ego_box: Option<occ_geom::EgoBox>,
    /// The forecasting backend.
    #[arg(long, value_enum, default_value_t = BackendKind::Persistence)]
    pub backend: BackendKind,
    /// The ONNX model (`--backend onnx`).
    #[arg(long)]
    pub model: Option<PathBuf>,
    /// Threads of the network: tract's (`--backend onnx`) or the trainer's pool
    /// (`--backend trainable`).
    #[arg(long, default_value_t = 1)]
    pub threads: usize,
    /// The BEV input service to read.
    #[arg(long, default_value = "bev_input")]
    pub bev_input: String,
    /// The forecast service to publish on.
    #[arg(long, default_value = "forecast")]
    pub forecast: String,
    /// Subscribers each service admits (must agree with the other endpoints).
    #[arg(long, default_value_t = DEFAULT_EDGE_SUBSCRIBERS)]
    pub subscribers: usize,
    /// Queue depth of each service (the supervisor passes `lead + 2` in train mode).
    #[arg(long, default_value_t = DEFAULT_QUEUE_DEPTH)]
    pub queue_depth: usize,
    /// Training settings (`--backend trainable`).
    #[command(flatten)]
    pub train: TrainArgs,
}

fn load_backend(args: &ForecasterArgs, grid: &Grid) -> Result<Box<dyn Backend>, StageError> {
    match args.backend {
        BackendKind::Trainable => Err(StageError::config(
            "--backend",
            "trainable is not an inference backend",
        )),
        BackendKind::Persistence => Ok(Box::new(Persistence::new(grid))),
        BackendKind::Onnx => {
            let Some(model) = &args.model else {
                return Err(StageError::config(
                    "--model",
                    "--backend onnx needs --model M.onnx",
                ));
            };
            let forecaster = OnnxForecaster::load(model, grid, args.threads)
                .map_err(|e| StageError::config(format!("--model {}", model.display()), e))?;
            Ok(Box::new(forecaster))
        }
    }
}

/// The forecaster stage.
pub struct ForecasterStage {
    backend: Option<Box<dyn Backend>>,
    trainable: Option<TrainableBackend>,
    input: Subscriber<TensorHeader>,
    input_id: InputId,
    output: Publisher<TensorHeader>,
    out_shape: [usize; 4],
    out_len: usize,
    sequence: u64,
}

impl std::fmt::Debug for ForecasterStage {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ForecasterStage")
            .field("out_shape", &self.out_shape)
            .field("sequence", &self.sequence)
            .finish_non_exhaustive()
    }
}

impl Stage for ForecasterStage {
    type Args = ForecasterArgs;

    fn init(ctx: &mut StageContext, args: ForecasterArgs) -> Result<Self, StageError> {
        let grid = occ_stage::edges::stage_grid(&args.profile, args.ego_box)?;
        let profile =
            Profile::from_name(&args.profile).map_err(|e| StageError::config("--profile", e))?;
        let hash = ctx.args().graph_hash.clone();
        let in_spec = grid_edge_spec(
            MessageType::BevInput,
            &args.bev_input,
            &grid,
            &hash,
            args.subscribers,
            args.queue_depth,
        )
        .with_history(ctx.args().grid_history());
        let out_spec = grid_edge_spec(
            MessageType::Forecast,
            &args.forecast,
            &grid,
            &hash,
            args.subscribers,
            args.queue_depth,
        )
        .with_history(ctx.args().grid_history());
        let output = ctx.transport().publisher::<TensorHeader>(&out_spec)?;
        let input = ctx.transport().subscriber::<TensorHeader>(&in_spec)?;
        let input_id = ctx.input();
        let (backend, trainable) = if args.backend == BackendKind::Trainable {
            let trainable = TrainableBackend::open(
                ctx,
                &grid,
                profile == Profile::Reference,
                args.model.as_ref(),
                &args.train,
                args.threads,
                (args.subscribers, args.queue_depth),
            )?;
            (None, Some(trainable))
        } else {
            (Some(load_backend(&args, &grid)?), None)
        };
        let [t, l, w] = grid.forecast_shape();
        tracing::info!(profile = %args.profile, backend = ?args.backend, model = ?args.model, threads = args.threads, "forecaster ready");
        Ok(Self {
            backend,
            trainable,
            input,
            input_id,
            output,
            out_shape: [2, t, l, w],
            out_len: 2 * t * l * w,
            sequence: 0,
        })
    }
    fn connect_outputs(&self) -> Result<(), StageError> {
        self.output.update_connections()?;
        Ok(())
    }

    fn process(&mut self, ctx: &mut StageContext) -> Result<Step, StageError> {
        let mut timeout = ctx.wait_budget().min(Duration::from_millis(100));
        if let Some(trainer) = &mut self.trainable
            && trainer.is_awaiting()
        {
            // Block for the gradients only when there is nothing else to do; else look,
            // and wait for the next input briefly, so that the gradients are seen soon.
            if let Some(frame) = trainer.poll_gradients(ctx)? {
                ctx.set_lineage(&frame);
                if frame.flags & FrameFlags::END_OF_LOG != 0 {
                    trainer.finish(true)?;
                    tracing::info!(sweep_id = frame.sweep_id, "end of log");
                    return Ok(Step::Done);
                }
                return Ok(Step::Continue);
            }
            if !trainer.can_take_input() {
                return Ok(Step::Idle);
            }
            timeout = timeout.min(AHEAD_INPUT_WAIT);
        }
        let Some(sample) = ctx.receive(&self.input, self.input_id, timeout)? else {
            return Ok(Step::Idle);
        };
        let header = *sample.header();
        let mut frame = FrameHeader {
            sequence: self.sequence,
            publish_mono_ns: 0,
            ..header.frame
        };
        let mut tensor =
            TensorHeader::new(frame, DType::F32, &self.out_shape, header.grid_from_sensor)
                .ok_or_else(|| StageError::runtime("tensor header", "rank above MAX_RANK"))?;
        let mut loan = self.output.loan(self.out_len * 4)?;
        // the header first: the payload is viewed as f32 through its dtype
        *loan.header_mut() = tensor;
        {
            let out = loan.payload_f32_mut()?;
            let (logits, residual) = out.split_at_mut(self.out_len / 2);
            match (&mut self.backend, &mut self.trainable) {
                (Some(backend), _) => {
                    if let Some(h) = header.frame.sensor_height_m() {
                        backend.set_sensor_height_m(f64::from(h));
                    }
                    backend
                        .forecast(sample.payload(), logits, residual)
                        .map_err(|e| StageError::runtime("forecast", e))?
                }
                (None, Some(trainer)) => {
                    if !trainer.forward(header.frame, sample.payload(), logits, residual)? {
                        frame.flags |= FrameFlags::NOT_FORECAST;
                    }
                }
                (None, None) => return Err(StageError::runtime("forecast", "no backend")),
            }
        }
        drop(sample);
        ctx.stamp_publish(&mut frame);
        tensor.frame = frame;
        *loan.header_mut() = tensor;
        loan.send()?;
        self.sequence += 1;
        if self.trainable.is_some() {
            // the frame is done when its gradients have been applied
            return Ok(Step::Idle);
        }
        if header.frame.flags & FrameFlags::END_OF_LOG != 0 {
            tracing::info!(sweep_id = header.frame.sweep_id, "end of log");
            return Ok(Step::Done);
        }
        Ok(Step::Continue)
    }

    fn stop(&mut self, _ctx: &mut StageContext) -> Result<(), StageError> {
        if let Some(trainer) = &mut self.trainable {
            trainer.finish(true)?;
        }
        Ok(())
    }
}
