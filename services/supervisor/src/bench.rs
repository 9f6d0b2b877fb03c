//! `occ bench ...`: one JSON object per line, keys as in DESIGN.md's contract.

use anyhow::{Context, bail};
use occ_geom::{Grid, Profile};
use serde_json::json;

use crate::cli::{
    AllreduceBenchArgs, BenchArgs, BenchWhich, ForecastBenchArgs, PlanBenchArgs, RaycastBenchArgs,
    TrainBenchArgs, TransportBenchArgs, VoxelizeBenchArgs,
};
use crate::output;

/// Runs a benchmark.
pub fn run(args: &BenchArgs) -> anyhow::Result<()> {
    match &args.which {
        BenchWhich::Voxelize(a) => voxelize(a),
        BenchWhich::Sim(a) => crate::sim::bench_sim(a),
        BenchWhich::Raycast(a) => raycast(a),
        BenchWhich::Plan(a) => plan(a),
        BenchWhich::Transport(a) => transport(a),
        BenchWhich::Forecast(a) => forecast(a),
        BenchWhich::Train(a) => train(a),
        BenchWhich::Allreduce(a) => allreduce(a),
    }
}

/// Every rank is a child process of `occ bench allreduce` (the engine prints its
/// connection progress to stdout, which the parent leaves out); rank 0 times each
/// all-reduce (every rank waits for all, so one rank's time is the job's).
fn allreduce(args: &AllreduceBenchArgs) -> anyhow::Result<()> {
    let values = usize::try_from(args.values).context("--values")?;
    if let (Some(rank), Some(port)) = (args.child_rank, args.port) {
        let mut ms = allreduce_rank(rank, port, args, values)?;
        if rank == 0 {
            ms.sort_by(f64::total_cmp);
            let q = |p: f64| occ_telemetry::quantile_nearest_rank(&ms, p).unwrap_or(f64::NAN);
            let bytes = 4 * values;
            // each rank sends its buffer to every other rank and receives theirs
            let sent = bytes * (args.world as usize - 1);
            output::json_line(&json!({
                "bench": "allreduce",
                "engine": "timely_communication 0.32 (loopback TCP), sum in rank order",
                "world": args.world,
                "values": values,
                "bytes": bytes,
                "iters": ms.len(),
                "ms_p50": q(0.5),
                "ms_p99": q(0.99),
                "sent_per_rank_bytes": sent,
                "gbit_per_s_p50": 8.0 * sent as f64 / (q(0.5) * 1e-3) / 1e9,
            }));
        }
        return Ok(());
    }
    let port = crate::dp::free_port()?;
    let exe = std::env::current_exe().context("finding occ")?;
    let mut children = Vec::new();
    for rank in 0..args.world {
        children.push(
            std::process::Command::new(&exe)
                .args(["bench", "allreduce"])
                .args(["--values", &args.values.to_string()])
                .args(["--iters", &args.iters.to_string()])
                .args(["--world", &args.world.to_string()])
                .args([
                    "--child-rank",
                    &rank.to_string(),
                    "--port",
                    &port.to_string(),
                ])
                .stdout(if rank == 0 {
                    std::process::Stdio::piped()
                } else {
                    std::process::Stdio::null()
                })
                .spawn()
                .context("starting a rank")?,
        );
    }
    let mut report = None;
    for (rank, child) in children.into_iter().enumerate() {
        let out = child.wait_with_output().context("waiting for a rank")?;
        anyhow::ensure!(
            out.status.success(),
            "rank {rank} of the benchmark failed: {}",
            out.status
        );
        if rank == 0 {
            report = String::from_utf8_lossy(&out.stdout)
                .lines()
                .find(|l| l.starts_with('{'))
                .map(str::to_string);
        }
    }
    output::line(&report.context("rank 0 reported nothing")?);
    Ok(())
}

fn allreduce_rank(
    rank: u32,
    port: u16,
    args: &AllreduceBenchArgs,
    values: usize,
) -> anyhow::Result<Vec<f64>> {
    let spec = occ_collective::JoinSpec::local(rank, args.world, port);
    let collective = occ_collective::Collective::join(&spec)?;
    let buf: Vec<f32> = (0..values).map(|i| (i % 1000) as f32 * 1e-3).collect();
    let mut ms = Vec::new();
    for i in 0..args.iters + 3 {
        let watch = occ_clock::Stopwatch::start();
        let sum = collective.all_reduce_sum(buf.clone())?;
        anyhow::ensure!(sum.len() == values, "{} values came back", sum.len());
        if i >= 3 {
            ms.push(watch.elapsed_s() * 1e3);
        }
    }
    Ok(ms)
}

fn voxelize(args: &VoxelizeBenchArgs) -> anyhow::Result<()> {
    if args.threads != 1 {
        bail!(
            "--threads {}: the voxelizer runs on one thread per graph",
            args.threads
        );
    }
    if args.iters == 0 || args.points == 0 {
        bail!("--iters and --points must be at least 1");
    }
    let profile = Profile::from_name(&args.profile)?;
    let grid = Grid::profile(profile);
    let run =
        occ_voxelizer::bench::run(&grid, args.points, args.iters).context("voxelizer benchmark")?;
    let p50 = run.quantile_s(0.5);
    output::json_line(&json!({
        "bench": "voxelize",
        "threads": 1,
        "profile": profile.name(),
        "points_per_sweep": run.points_per_sweep,
        "history": run.history,
        "input_shape": grid.input_shape(),
        "iters": run.times_s.len(),
        "ms_p50": p50 * 1e3,
        "ms_p99": run.quantile_s(0.99) * 1e3,
        "sweeps_per_s": 1.0 / p50,
        "points_per_s": (run.points_per_sweep * run.history) as f64 / p50,
    }));
    Ok(())
}

fn raycast(args: &RaycastBenchArgs) -> anyhow::Result<()> {
    if args.iters == 0 || args.points == 0 {
        bail!("--iters and --points must be at least 1");
    }
    let profile = Profile::from_name(&args.profile)?;
    let grid = Grid::profile(profile);
    let threads: Vec<usize> = match args.threads {
        Some(0) => bail!("--threads must be at least 1"),
        Some(n) => vec![n],
        None => vec![1, 2],
    };
    let only: Vec<&str> = occ_raycast::bench::KERNELS
        .iter()
        .copied()
        .filter(|k| args.only.as_deref().is_none_or(|o| k.contains(o)))
        .collect();
    if only.is_empty() {
        bail!(
            "--only {:?} matches no kernel (kernels: {})",
            args.only.as_deref().unwrap_or(""),
            occ_raycast::bench::KERNELS.join(", ")
        );
    }
    for &t in &threads {
        let results = occ_raycast::bench::run_kernels(
            &grid,
            args.points,
            grid.horizons(),
            t,
            args.iters,
            &only,
        )
        .with_context(|| format!("raycast benchmark with {t} threads"))?;
        for r in results {
            let mut v = serde_json::to_value(&r).context("serializing a benchmark result")?;
            if let Some(obj) = v.as_object_mut() {
                obj.insert("profile".into(), json!(profile.name()));
            }
            output::json_line(&v);
        }
    }
    Ok(())
}

fn plan(args: &PlanBenchArgs) -> anyhow::Result<()> {
    if args.threads != 1 {
        bail!("--threads {}: the planner runs on one thread", args.threads);
    }
    if args.iters == 0 || args.candidates == 0 {
        bail!("--iters and --candidates must be at least 1");
    }
    let profile = Profile::from_name(&args.profile)?;
    let grid = Grid::profile(profile);
    let result = occ_plan::bench::run(
        &grid,
        args.candidates,
        args.iters,
        args.occupancy_read == "footprint",
    )
    .context("planner benchmark")?;
    let mut v = serde_json::to_value(&result).context("serializing the benchmark result")?;
    if let Some(obj) = v.as_object_mut() {
        obj.insert("profile".into(), json!(profile.name()));
    }
    output::json_line(&v);
    Ok(())
}

fn transport(args: &TransportBenchArgs) -> anyhow::Result<()> {
    if args.threads != 2 {
        bail!(
            "--threads {}: the hand-off runs a publisher and a subscriber thread",
            args.threads
        );
    }
    if args.iters == 0 || args.bytes == 0 {
        bail!("--iters and --bytes must be at least 1");
    }
    // A prefix of this process alone, so a benchmark never meets a running graph.
    let prefix = format!("occbench{}_", std::process::id());
    let result = occ_transport::bench_handoff(args.bytes, args.iters, &prefix)
        .context("transport hand-off benchmark")?;
    output::json_line(&json!({
        "bench": "transport",
        "threads": 2,
        "bytes": result.bytes,
        "iters": result.iters,
        "handoff_us_p50": result.handoff_us_p50,
        "handoff_us_p99": result.handoff_us_p99,
        "uds_copy_us_p50": result.uds_copy_us_p50,
        "uds_copy_us_p99": result.uds_copy_us_p99,
        "copy_over_handoff_p50": result.uds_copy_us_p50 / result.handoff_us_p50,
        "breakdown_us_p50": {
            "deliver": result.breakdown_us_p50.deliver_us,
            "wake": result.breakdown_us_p50.wake_us,
            "receive": result.breakdown_us_p50.receive_us,
            "notify_call": result.breakdown_us_p50.notify_call_us,
        },
    }));
    Ok(())
}

fn train(args: &TrainBenchArgs) -> anyhow::Result<()> {
    if args.iters == 0 || args.threads == 0 || args.copies == 0 {
        bail!("--iters, --threads and --copies must be at least 1");
    }
    let Some(conv) = occ_model::gemm::ConvPath::from_name(&args.conv) else {
        bail!("--conv {:?}: expected fused, gemm or burn", args.conv);
    };
    match args.malloc.as_str() {
        "kept" => {
            if !occ_model::alloc::keep_freed_memory() {
                bail!("--malloc kept: glibc did not take the thresholds");
            }
        }
        "default" => {}
        other => bail!("--malloc {other:?}: expected kept or default"),
    }
    let profile = Profile::from_name(&args.profile)?;
    let grid = Grid::profile(profile);
    let config = occ_forecaster::trainable::model_config(&grid, profile == Profile::Reference);
    occ_model::gemm::set_path(conv);
    let input: Vec<f32> = occ_forecaster::bench_input(&grid)
        .iter()
        .map(|&v| f32::from(v))
        .collect();
    let n = grid.horizons() * grid.cells();
    let grad: Vec<f32> = (0..n).map(|i| ((i % 97) as f32 - 48.0) * 1e-6).collect();
    // One trainer a thread, each in a pool of its own whose worker 0 is that thread (as in
    // the forecaster stage); with --copies 2 the two run at once, to see whether two
    // networks in one process slow each other.
    let run_copy = || -> anyhow::Result<(Vec<f64>, Vec<f64>, f64)> {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(args.threads)
            .use_current_thread()
            .build()
            .context("building the thread pool")?;
        let mut trainer = occ_model::Trainer::new(&config, occ_model::TrainConfig::default())?;
        if args.backward_threads > 0 {
            trainer.spawn_backward_worker(args.backward_threads)?;
        }
        let (mut forward_ms, mut backward_ms) = (Vec::new(), Vec::new());
        let mut wall_s = 0.0;
        pool.install(|| -> anyhow::Result<()> {
            if args.backward_threads == 0 {
                for i in 0..=args.iters {
                    let watch = occ_clock::Stopwatch::start();
                    trainer.forward(&input, grid.length, grid.width)?;
                    let f = watch.elapsed_s() * 1e3;
                    let watch = occ_clock::Stopwatch::start();
                    trainer.backward(&grad, &grad)?;
                    let b = watch.elapsed_s() * 1e3;
                    if i > 0 {
                        forward_ms.push(f);
                        backward_ms.push(b);
                        wall_s += (f + b) / 1e3;
                    }
                }
                return Ok(());
            }
            // the backward of sample i on the worker while sample i + 1 is forwarded
            trainer.forward(&input, grid.length, grid.width)?;
            let mut wall = occ_clock::Stopwatch::start();
            for i in 0..=args.iters {
                if i == 1 {
                    wall = occ_clock::Stopwatch::start();
                }
                trainer.submit_backward(&grad, &grad)?;
                let watch = occ_clock::Stopwatch::start();
                trainer.forward(&input, grid.length, grid.width)?;
                let f = watch.elapsed_s() * 1e3;
                let (_, b) = trainer
                    .collect_backward(std::time::Duration::from_secs(600))?
                    .context("a backward did not end in 600 s")?;
                if i > 0 {
                    forward_ms.push(f);
                    backward_ms.push(b * 1e3);
                }
            }
            wall_s = wall.elapsed_s();
            Ok(())
        })?;
        Ok((forward_ms, backward_ms, wall_s))
    };
    let copies = std::thread::scope(|scope| {
        let handles: Vec<_> = (0..args.copies).map(|_| scope.spawn(run_copy)).collect();
        handles
            .into_iter()
            .map(|h| {
                h.join()
                    .map_err(|_| anyhow::anyhow!("a training copy panicked"))?
            })
            .collect::<anyhow::Result<Vec<_>>>()
    })?;
    let (mut forward_ms, mut backward_ms) = (Vec::new(), Vec::new());
    let mut samples_per_s = 0.0;
    for (f, b, wall_s) in copies {
        samples_per_s += f.len() as f64 / wall_s;
        forward_ms.extend(f);
        backward_ms.extend(b);
    }
    let p50 = |v: &mut Vec<f64>| {
        v.sort_by(f64::total_cmp);
        v[v.len() / 2]
    };
    let (f, b) = (p50(&mut forward_ms), p50(&mut backward_ms));
    let macs = config.macs(grid.length, grid.width) as f64;
    output::json_line(&json!({
        "bench": "train.sample",
        "profile": profile.name(),
        "conv": args.conv,
        "malloc": args.malloc,
        "threads": args.threads,
        "iters": args.iters,
        "forward_ms_p50": f,
        "backward_ms_p50": b,
        "copies": args.copies,
        "backward_threads": args.backward_threads,
        "samples_per_s": samples_per_s,
        "gmac_per_s": 3.0 * macs / 1e9 * samples_per_s,
    }));
    Ok(())
}

fn forecast(args: &ForecastBenchArgs) -> anyhow::Result<()> {
    if args.iters == 0 || args.threads == 0 {
        bail!("--iters and --threads must be at least 1");
    }
    let profile = Profile::from_name(&args.profile)?;
    let grid = Grid::profile(profile);
    let (backend_name, ms_p50) = match &args.model {
        Some(model) => {
            let mut backend = occ_forecaster::OnnxForecaster::load(model, &grid, args.threads)
                .with_context(|| format!("loading {}", model.display()))?;
            let ms_p50 = occ_forecaster::bench(&mut backend, &grid, args.iters)?;
            if args.ops {
                let input = occ_forecaster::bench_input(&grid);
                for op in backend.profile_ops(&input)? {
                    output::json_line(&json!({
                        "bench": "forecast.onnx.op",
                        "threads": args.threads,
                        "op": op.op,
                        "ms": op.ms,
                        "nodes": op.nodes,
                    }));
                }
            }
            ("onnx", ms_p50)
        }
        None => {
            let mut backend = occ_forecaster::Persistence::new(&grid);
            (
                "persistence",
                occ_forecaster::bench(&mut backend, &grid, args.iters)?,
            )
        }
    };
    let mut line = json!({
        "bench": format!("forecast.{backend_name}"),
        "threads": if args.model.is_some() { args.threads } else { 1 },
        "profile": profile.name(),
        "input_shape": grid.input_shape(),
        "iters": args.iters,
        "ms_p50": ms_p50,
    });
    if let Some(model) = &args.model {
        match ort_ms_p50(model, args.threads, args.iters) {
            Ok(ort) => {
                if let (Some(obj), Some(ort_obj)) = (line.as_object_mut(), ort.as_object()) {
                    for (k, v) in ort_obj {
                        obj.insert(k.clone(), v.clone());
                    }
                    if let Some(o) = ort_obj
                        .get("ort_ms_p50")
                        .and_then(serde_json::Value::as_f64)
                    {
                        obj.insert("tract_over_ort".into(), json!(ms_p50 / o));
                    }
                }
            }
            Err(e) => tracing::info!(error = %e, "onnxruntime not timed"),
        }
    }
    output::json_line(&line);
    Ok(())
}

/// Times `model` with onnxruntime through `scripts/ort_bench.py`, with the Python of
/// `OCC_PYTHON` (or `python3`); an error when that Python has no onnxruntime.
fn ort_ms_p50(
    model: &std::path::Path,
    threads: usize,
    iters: usize,
) -> anyhow::Result<serde_json::Value> {
    let python = std::env::var("OCC_PYTHON").unwrap_or_else(|_| "python3".to_string());
    let script =
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../scripts/ort_bench.py");
    let out = std::process::Command::new(&python)
        .arg(&script)
        .arg(model)
        .args([
            "--threads",
            &threads.to_string(),
            "--iters",
            &iters.to_string(),
        ])
        .output()
        .with_context(|| format!("running {python} {}", script.display()))?;
    if !out.status.success() {
        bail!(
            "{python} {}: {}",
            script.display(),
            String::from_utf8_lossy(&out.stderr)
                .lines()
                .last()
                .unwrap_or("failed")
        );
    }
    serde_json::from_slice(&out.stdout).context("reading ort_bench.py's JSON")
}
