//! The voxelizer as a stage process: sweeps in, the BEV input tensor out, in place.
//!
//! [`VoxelizerStage`] subscribes to the sweep service (`--sweep sweep`, [`SweepHeader`] +
//! `[max_points, 4]` f32), pushes each sweep into a [`Voxelizer`] with the pose from its
//! header, loans a `bev_input` sample (`--bev-input bev_input`, u8 `[T_in * H, L, W]` of the grid
//! profile `--profile`), voxelizes straight into the loaned payload (no copy), and sends it
//! with a [`TensorHeader`]: dtype, shape, the grid's `grid_from_sensor`, and the lineage
//! (`sweep_id`, `sensor_time_ns`, `ingest_mono_ns`, flags) of the sweep. The flag
//! [`FrameFlags::PARTIAL_HISTORY`] is added while the history is not yet full. After the sweep
//! flagged [`FrameFlags::END_OF_LOG`] the stage is done. A sweep already voxelized
//! ([`Incoming::Replay`]: the newest one again from a restarted ingest, or after this node's
//! own restart the sweeps its predecessor stacked, from the sweep edge's history) is not
//! published again and counted as discarded; after a restart it rebuilds the history.

use std::time::Duration;

use occ_geom::Grid;
use occ_graph::{DEFAULT_MAX_POINTS, MessageType};
use occ_msg::{DType, FrameFlags, FrameHeader, SWEEP_POINT_VALUES, SweepHeader, TensorHeader};
use occ_stage::edges::{
    DEFAULT_EDGE_SUBSCRIBERS, DEFAULT_QUEUE_DEPTH, grid_edge_spec, sweep_spec_depth,
};
use occ_stage::{Incoming, InputId, Stage, StageContext, StageError, Step};
use occ_transport::{Publisher, ServiceSpec, Subscriber};

use crate::Voxelizer;

/// The voxelizer stage's own arguments.
#[derive(Debug, Clone, clap::Args)]
pub struct VoxelizerArgs {
    /// Grid profile: cpu, cpu_ahead or reference.
    #[arg(long, default_value = "cpu")]
    pub profile: String,
    /// The vehicle's footprint in the sensor frame, `x_min_m,x_max_m,y_min_m,y_max_m`, in
    /// place of the profile's ego box (the graph file's `[graph] ego_box`).
    #[arg(long, allow_hyphen_values = true)]
    pub ego_box: Option<occ_geom::EgoBox>,
    /// Rows of the sweep payload (as the graph's `max_points`).
    #[arg(long, default_value_t = DEFAULT_MAX_POINTS as usize)]
    pub max_points: usize,
    /// The sweep service to read.
    #[arg(long, default_value = "sweep")]
    pub sweep: String,
    /// The BEV input service to publish on.
    #[arg(long, default_value = "bev_input")]
    pub bev_input: String,
    /// Subscribers each service admits (must agree with the other endpoints).
    #[arg(long, default_value_t = DEFAULT_EDGE_SUBSCRIBERS)]
    pub subscribers: usize,
    /// Queue depth of each service (the supervisor passes `lead + 2` in train mode).
    #[arg(long, default_value_t = DEFAULT_QUEUE_DEPTH)]
    pub queue_depth: usize,
}

/// The `bev_input` service of `grid`: u8 `[T_in * H, L, W]`, two-deep queues.
pub fn bev_input_spec(
    service: &str,
    grid: &Grid,
    graph_hash: &str,
    subscribers: usize,
) -> ServiceSpec {
    grid_edge_spec(
        MessageType::BevInput,
        service,
        grid,
        graph_hash,
        subscribers,
        DEFAULT_QUEUE_DEPTH,
    )
}

/// The sensor pose a sweep header carries (`world_from_sensor`).
pub use occ_stage::edges::sweep_pose as pose_of;

/// The voxelizer stage.
#[derive(Debug)]
pub struct VoxelizerStage {
    voxelizer: Voxelizer,
    input: Subscriber<SweepHeader>,
    input_id: InputId,
    output: Publisher<TensorHeader>,
    shape: [usize; 3],
    grid_from_sensor: [f32; 12],
    sequence: u64,
    points: Vec<[f32; 3]>,
}

impl Stage for VoxelizerStage {
    type Args = VoxelizerArgs;

    fn init(ctx: &mut StageContext, args: VoxelizerArgs) -> Result<Self, StageError> {
        let grid = occ_stage::edges::stage_grid(&args.profile, args.ego_box)?;
        let hash = ctx.args().graph_hash.clone();
        let input_spec = sweep_spec_depth(
            &args.sweep,
            args.max_points,
            &hash,
            args.subscribers,
            args.queue_depth,
        )
        .with_history(ctx.args().sweep_history());
        let output_spec = grid_edge_spec(
            MessageType::BevInput,
            &args.bev_input,
            &grid,
            &hash,
            args.subscribers,
            args.queue_depth,
        )
        .with_history(ctx.args().grid_history());
        let output = ctx.transport().publisher::<TensorHeader>(&output_spec)?;
        let input = ctx.transport().subscriber::<SweepHeader>(&input_spec)?;
        let input_id = ctx.input();
        let voxelizer = Voxelizer::new(grid);
        let shape = voxelizer.input_shape();
        let grid_from_sensor = voxelizer.grid().grid_from_sensor();
        tracing::info!(profile = %args.profile, ?shape, input = %args.sweep, output = %args.bev_input, "voxelizer ready");
        Ok(Self {
            voxelizer,
            input,
            input_id,
            output,
            shape,
            grid_from_sensor,
            sequence: 0,
            points: Vec::new(),
        })
    }
    fn connect_outputs(&self) -> Result<(), StageError> {
        self.output.update_connections()?;
        Ok(())
    }

    fn process(&mut self, ctx: &mut StageContext) -> Result<Step, StageError> {
        let timeout = ctx.wait_budget().min(Duration::from_millis(100));
        let (sample, replay) = match ctx.receive_or_replay(&self.input, self.input_id, timeout)? {
            Some(Incoming::New(sample)) => (sample, false),
            Some(Incoming::Replay(sample)) => (sample, true),
            None => return Ok(Step::Idle),
        };
        let header = *sample.header();
        let rows = sample.payload_f32()?;
        let valid = (header.points as usize).min(rows.len() / SWEEP_POINT_VALUES);
        self.points.clear();
        self.points.extend(
            rows.chunks_exact(SWEEP_POINT_VALUES)
                .take(valid)
                .map(|r| [r[0], r[1], r[2]]),
        );
        // the sweep's memory goes back to ingest before the output is produced
        drop(sample);
        let sweep_id = header.frame.sweep_id;
        // A sweep this node already voxelized (a replay): after a restart the sweep edge's
        // history brings back the sweeps the predecessor stacked, which rebuild the same
        // history (nothing is published); a repeat of the newest sweep (a restarted ingest
        // that sent it again) is voxelized once.
        let newer = self.voxelizer.present().is_none_or(|(id, _)| sweep_id > id);
        let pushed = (!replay || newer).then(|| {
            self.voxelizer.push(
                sweep_id,
                header.frame.sensor_time_ns,
                pose_of(&header),
                &self.points,
            )
        });
        if replay {
            if matches!(pushed, Some(Ok(_))) {
                tracing::info!(sweep_id, "history restored from a sweep already voxelized");
            } else {
                tracing::info!(sweep_id, "a sweep already voxelized came again; ignored");
                ctx.record_discarded(1);
            }
            return Ok(Step::Idle);
        }
        if let Some(Err(e)) = pushed {
            tracing::warn!(sweep_id, error = %e, "sweep skipped");
            return Ok(Step::Continue);
        }
        let mut loan = self.output.loan(self.voxelizer.input_len())?;
        let stats = self
            .voxelizer
            .voxelize_into(loan.payload_mut())
            .map_err(|e| StageError::runtime("voxelize", e))?;
        let mut flags = header.frame.flags;
        if stats.missing_slots > 0 {
            flags |= FrameFlags::PARTIAL_HISTORY;
        }
        let mut frame = FrameHeader {
            sequence: self.sequence,
            sweep_id,
            sensor_time_ns: header.frame.sensor_time_ns,
            ingest_mono_ns: header.frame.ingest_mono_ns,
            publish_mono_ns: 0,
            flags,
            reserved: 0,
        };
        frame.set_sensor_height_m(header.sensor_height_m);
        ctx.stamp_publish(&mut frame);
        let tensor = TensorHeader::new(frame, DType::U8, &self.shape, self.grid_from_sensor)
            .ok_or_else(|| StageError::runtime("tensor header", "rank above MAX_RANK"))?;
        *loan.header_mut() = tensor;
        loan.send()?;
        self.sequence += 1;
        tracing::trace!(sweep_id, points_in_grid = stats.points_in_grid, "bev_input");
        if header.frame.flags & FrameFlags::END_OF_LOG != 0 {
            tracing::info!(sweep_id, "end of log");
            return Ok(Step::Done);
        }
        Ok(Step::Continue)
    }
}
