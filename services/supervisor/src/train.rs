//! `occ train GRAPH.toml --log FILE... --out DIR`: self-supervised training through the graph.
//!
//! Each (epoch, log) is one lock-step replay of the train graph under the supervisor: ingest
//! replays the log `lead` sweeps ahead of the trainer, the forecaster runs the trainable
//! network and steps Adam on the gradients that the critic (raymax BCE w.r.t. the occupancy
//! logits) and the scorer (max-margin loss w.r.t. the residual cost) send back as messages.
//! The forecaster resumes from `DIR/checkpoint.safetensors` at the start of every run and
//! saves it at the end; after the last run it also exports `DIR/model.onnx`. Its per-sample
//! losses go to `DIR/train.jsonl`, which the progress bar reads.

use std::io::{BufRead as _, Seek as _};
use std::path::{Path, PathBuf};
use std::sync::Arc;

use anyhow::Context as _;
use occ_clock::{Clock, Stopwatch, SystemMonotonicClock};
use occ_graph::{Backend, Mode};
use occ_supervise::Supervisor;

use crate::cli::TrainArgs;
use crate::output;

/// Files a training run writes into its `--out` folder.
#[derive(Debug, Clone)]
pub struct TrainFiles {
    /// The safetensors checkpoint (resumed from, saved after every run).
    pub checkpoint: PathBuf,
    /// The exported ONNX model (after the last run).
    pub onnx: PathBuf,
    /// One JSON object per trained sample.
    pub log: PathBuf,
    /// The graph's recording of the latest run (each run replaces it).
    pub recording: PathBuf,
}

impl TrainFiles {
    fn in_dir(dir: &Path) -> Self {
        Self {
            checkpoint: dir.join("checkpoint.safetensors"),
            onnx: dir.join("model.onnx"),
            log: dir.join("train.jsonl"),
            recording: dir.join("recording.mcap"),
        }
    }
}

/// The last complete line of the training log, parsed, and where reading stopped; `lines`
/// counts the complete lines read (one per trained sample).
fn last_record(path: &Path, offset: &mut u64, lines: &mut u64) -> Option<serde_json::Value> {
    let mut file = std::fs::File::open(path).ok()?;
    file.seek(std::io::SeekFrom::Start(*offset)).ok()?;
    let mut reader = std::io::BufReader::new(file);
    let mut last = None;
    let mut line = String::new();
    while reader.read_line(&mut line).ok()? > 0 {
        if !line.ends_with('\n') {
            break;
        }
        *offset += line.len() as u64;
        *lines += 1;
        if let Ok(v) = serde_json::from_str::<serde_json::Value>(&line) {
            last = Some(v);
        }
        line.clear();
    }
    last
}

/// `occ train`.
pub fn run_train(args: &TrainArgs) -> anyhow::Result<()> {
    if let Some(workers) = args.workers.filter(|w| *w > 1) {
        // check the graph and the logs once here, before starting the workers
        crate::graph_run::resolve_graph(&args.graph, Mode::Train)?;
        return crate::dp::run_local_workers(args, workers);
    }
    let mut base = crate::graph_run::resolve_graph(&args.graph, Mode::Train)?;
    let topics = args.topics.apply(&mut base);
    let forecaster = base
        .nodes()
        .iter()
        .find(|n| {
            n.forecaster
                .as_ref()
                .is_some_and(|f| f.backend == Backend::Trainable)
        })
        .map(|n| n.name.clone())
        .ok_or_else(|| {
            anyhow::anyhow!(
                "{}: no forecaster node with backend = \"trainable\" in train mode",
                args.graph.display()
            )
        })?;
    anyhow::ensure!(args.epochs > 0, "--epochs must be at least 1");
    let mut sweeps = Vec::new();
    for log in &args.logs {
        let reader = occ_log::LogReader::open(log, &topics)
            .with_context(|| format!("--log {}", log.display()))?;
        sweeps.push(reader.cloud_count() as u64);
        crate::graph_run::fit_max_points(&mut base, [&reader]);
    }
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("creating {}", args.out.display()))?;
    let out = std::path::absolute(&args.out)
        .with_context(|| format!("resolving {}", args.out.display()))?;
    let files = TrainFiles::in_dir(&out);
    // the recording of the latest run, in this worker's --out (not where occ runs, where
    // the ranks of one machine would write one file)
    let recorders: Vec<String> = base
        .nodes()
        .iter()
        .filter(|n| n.kind == occ_graph::NodeKind::Recorder)
        .map(|n| n.name.clone())
        .collect();
    for name in &recorders {
        base.set_node_flag(name, "--out", &files.recording.display().to_string());
        base.set_node_flag(name, "--existing", "replace");
    }
    // A failed stage stops its run (no restart inside it, which would lose what the stage
    // held), and one worker runs it again from its start: training is deterministic, so
    // that ends as a run that never failed. A rank of a data-parallel job stops the job
    // instead (`--resume` continues it exactly).
    base.set_restart_never();
    let dp = crate::dp::RankArgs::from_train(args)?;
    if files.checkpoint.exists() && !args.resume {
        anyhow::bail!(
            "{} exists: pass --resume to continue that training, or another --out",
            files.checkpoint.display()
        );
    }
    let rounds_files = crate::dp::RoundFiles::new(&out);
    // A data-parallel job resumes where its last round ended (the checkpoint copy of that
    // round, the training log cut to it); a job of one continues with new epochs.
    let rounds_done = match (&dp, args.resume) {
        (Some(_), true) => rounds_files.restore(&files.log)?,
        _ => 0,
    };
    if !args.resume {
        // a new training: the log and round count of an old one in this folder go
        let _ = std::fs::remove_file(&files.log);
        let _ = std::fs::remove_file(out.join("rounds.json"));
    }
    if dp.is_some() {
        rounds_files.start()?;
    }
    // A resumed training goes on with the epoch after the last one in its log, so that the
    // learning-rate schedule continues (an epoch stopped part-way counts as done).
    let first_epoch = if args.resume && dp.is_none() {
        last_record(&files.log, &mut 0, &mut 0)
            .and_then(|r| r.get("epoch").and_then(serde_json::Value::as_u64))
            .map_or(0, |e| e + 1)
    } else {
        0
    };
    if first_epoch > 0 {
        tracing::info!(
            first_epoch,
            "resuming: epoch numbers continue from the training log"
        );
    }
    // (epoch, log index) per round; `None`: a round of a data-parallel job without a run
    // of this rank
    let (rank, world) = dp.as_ref().map_or((0, 1), |d| (d.spec.rank, d.spec.world));
    let plan: Vec<(u64, Option<usize>)> =
        crate::dp::rank_rounds(args.logs.len(), u64::from(args.epochs), rank, world)
            .into_iter()
            .map(|(e, l)| (first_epoch + e, l))
            .collect();
    if dp.is_some() && rounds_done > 0 {
        tracing::info!(
            rounds_done,
            rounds = plan.len(),
            "resuming the data-parallel job"
        );
    }
    let total: u64 = plan
        .iter()
        .skip(usize::try_from(rounds_done).unwrap_or(usize::MAX))
        .filter_map(|(_, l)| l.map(|l| sweeps[l]))
        .sum();
    let progress = output::progress_bar(total, "samples");
    let clock: Arc<dyn Clock> = Arc::new(SystemMonotonicClock::new());
    occ_stage::install_stop_handlers().context("installing the SIGINT/SIGTERM handlers")?;
    // the job's all-reduce, for the whole job, and the socket its trainers reach it at
    let bridge = match &dp {
        Some(d) => {
            let collective = crate::dp::join(&d.spec, rounds_done)?;
            // in the temporary folder, not in --out: a socket's path is limited to 107 bytes
            let socket = std::env::temp_dir().join(format!(
                "occ-grad-reduce-{}-r{}.sock",
                std::process::id(),
                d.spec.rank
            ));
            Some(crate::dp::Bridge::start(collective, &socket)?)
        }
        None => None,
    };
    let watch = Stopwatch::start();
    let mut done_before = 0u64;
    // a resumed run counts only the samples it appends
    let mut log_offset = std::fs::metadata(&files.log).map_or(0, |m| m.len());
    let run_offset = log_offset;
    let mut trained = 0u64;
    let mut last_loss = None;
    let last_run = plan.iter().rposition(|(_, l)| l.is_some());
    for (round, &(epoch, log_index)) in plan.iter().enumerate() {
        if (round as u64) < rounds_done {
            continue;
        }
        let Some(log_index) = log_index else {
            // this rank's share of the job ended; the others' last runs still step
            progress.set_prefix(format!(
                "round {}/{}: no run of this rank",
                round + 1,
                plan.len()
            ));
            if let Some(bridge) = &bridge {
                bridge
                    .idle_round()
                    .with_context(|| format!("rank {rank}, round {}", round + 1))?;
            }
            rounds_files.complete(round as u64, &files.log)?;
            continue;
        };
        let (log, log_sweeps) = (&args.logs[log_index], sweeps[log_index]);
        {
            let prefix = if dp.is_some() {
                format!("rank {rank} round {}/{}", round + 1, plan.len())
            } else {
                format!(
                    "epoch {} ({}/{})",
                    epoch + 1,
                    epoch - first_epoch + 1,
                    args.epochs
                )
            };
            progress.set_prefix(format!("{prefix} log {}", log.display()));
            let mut graph = base.clone();
            if dp.is_some() {
                // the ranks of one machine must not share iceoryx2 services
                let prefix = graph.transport_prefix();
                graph.set_transport_prefix(format!("{prefix}r{rank}_"));
            }
            graph.set_ingest_pace(occ_graph::Pace::Lockstep);
            graph.set_ingest_log(std::path::absolute(log).unwrap_or_else(|_| log.clone()));
            let mut extra = vec![
                "--checkpoint-out".to_string(),
                files.checkpoint.display().to_string(),
                "--train-log".to_string(),
                files.log.display().to_string(),
                "--epoch".to_string(),
                epoch.to_string(),
            ];
            if files.checkpoint.exists() {
                extra.push("--model".to_string());
                extra.push(files.checkpoint.display().to_string());
            }
            if Some(round) == last_run && rank == 0 {
                extra.push("--export-onnx".to_string());
                extra.push(files.onnx.display().to_string());
            }
            if let Some(bridge) = &bridge {
                bridge.begin_run();
                extra.push("--grad-reduce".to_string());
                extra.push(bridge.path().display().to_string());
            }
            graph.push_node_args(&forecaster, extra);
            let (start_bytes, start_trained) = (log_offset, trained);
            if dp.is_none() {
                rounds_files.save_run_start()?;
            }
            let mut attempts = 0;
            let end = loop {
                let tick = |sup: &Supervisor| {
                    let processed = sup
                        .stage(&forecaster)
                        .and_then(|s| s.last_status)
                        .map_or(0, |s| s.processed);
                    progress.set_position((done_before + processed.min(log_sweeps)).min(total));
                    if let Some(rec) = last_record(&files.log, &mut log_offset, &mut trained) {
                        last_loss = rec.get("loss").and_then(serde_json::Value::as_f64);
                        progress.set_message(format!(
                            "loss {:.4} lr {:.1e}",
                            last_loss.unwrap_or(f64::NAN),
                            rec.get("lr")
                                .and_then(serde_json::Value::as_f64)
                                .unwrap_or(f64::NAN)
                        ));
                    }
                };
                let end = crate::graph_run::run_to_end(
                    &graph,
                    crate::graph_run::binaries(args.bin_dir.as_ref()),
                    Arc::clone(&clock),
                    "train",
                    tick,
                );
                if let Some(error) = bridge.as_ref().and_then(crate::dp::Bridge::error) {
                    progress.abandon_with_message("the data-parallel job failed");
                    anyhow::bail!(
                        "rank {rank}: the data-parallel job failed in round {} ({}): {error}",
                        round + 1,
                        log.display()
                    );
                }
                match end {
                    Err(e)
                        if dp.is_none()
                            && attempts < RUN_RETRIES
                            && crate::is_stage_failure(&e) =>
                    {
                        attempts += 1;
                        tracing::warn!(
                            log = %log.display(),
                            error = %e,
                            attempt = attempts,
                            "a stage failed during the run: it starts again from its start (the checkpoint and train.jsonl as they were), so the training is the one without the failure"
                        );
                        rounds_files.restore_run_start(&files.log, start_bytes)?;
                        (log_offset, trained) = (start_bytes, start_trained);
                        progress.set_position(done_before);
                    }
                    other => break other,
                }
            };
            let end = end.with_context(|| format!("training on {}", log.display()))?;
            if attempts > 0 {
                tracing::warn!(log = %log.display(), attempts, "the run was run again after a stage failed, and completed");
            }
            done_before += log_sweeps;
            if !end.troubles.is_empty() {
                tracing::warn!(log = %log.display(), troubles = %end.describe(), "stages restarted while training");
            }
            if end.stopped {
                progress.abandon_with_message("stopped; the checkpoint holds the last saved state");
                return Ok(());
            }
        }
        if dp.is_some() {
            rounds_files.complete(round as u64, &files.log)?;
        }
    }
    progress.finish();
    if dp.is_none() {
        rounds_files.discard_run_start()?;
    }
    let wall_s = watch.elapsed_s();
    let _ = last_record(&files.log, &mut log_offset, &mut trained);
    let what = if dp.is_some() {
        format!(
            "rank {rank} of {world}: trained {} of the job's {} run(s)",
            plan.iter().filter(|(_, l)| l.is_some()).count(),
            args.logs.len() * args.epochs as usize
        )
    } else {
        format!(
            "trained {} epoch(s) over {} log(s)",
            args.epochs,
            args.logs.len()
        )
    };
    output::line(&format!(
        "{what}: {total} sweeps, {trained} trained samples (the rest had no 3 s future) in {:.1} s ({:.2} samples/s), last loss {}",
        wall_s,
        trained as f64 / wall_s.max(1e-9),
        last_loss.map_or_else(|| "-".to_string(), |l| format!("{l:.4}"))
    ));
    if let Some(t) = timing_breakdown(&files.log, run_offset) {
        let per_sample_ms = 1e3 * wall_s / (trained.max(1) as f64);
        output::line(&format!(
            "per trained sample (p50 ms): forward {:.1}, waiting for the critic and scorer {:.1}, backward and step {:.1}, waiting for the backward {:.1}; mean wall per sample {per_sample_ms:.1} ms (the rest: input, publishing, frames without a gradient, start-up)",
            t[0], t[1], t[2], t[3]
        ));
    }
    let curve = out.join("train_curve.png");
    match write_curve(&files.log, &curve) {
        Ok(()) => output::line(&format!("training curve {}", curve.display())),
        Err(e) => tracing::warn!(error = %e, "no training curve"),
    }
    output::line(&format!(
        "checkpoint {}, model {}, log {}",
        files.checkpoint.display(),
        files.onnx.display(),
        files.log.display()
    ));
    Ok(())
}

/// Medians of the forecaster's `forward_ms`, `wait_ms`, `backward_ms` and
/// `backward_wait_ms` (0 in lines written before it was logged) over the lines of `log`
/// from byte `offset` (this run's samples); `None` without any.
fn timing_breakdown(log: &Path, offset: u64) -> Option<[f64; 4]> {
    let text = std::fs::read(log).ok()?;
    let text = String::from_utf8_lossy(text.get(usize::try_from(offset).ok()?..)?);
    let mut columns: [Vec<f64>; 4] = Default::default();
    for line in text.lines() {
        let Ok(v) = serde_json::from_str::<serde_json::Value>(line) else {
            continue;
        };
        for (column, key) in
            columns
                .iter_mut()
                .zip(["forward_ms", "wait_ms", "backward_ms", "backward_wait_ms"])
        {
            match v.get(key).and_then(serde_json::Value::as_f64) {
                Some(x) => column.push(x),
                None if key == "backward_wait_ms" && v.get("backward_ms").is_some() => {
                    column.push(0.0);
                }
                None => {}
            }
        }
    }
    let mut out = [0.0; 4];
    for (o, c) in out.iter_mut().zip(columns.iter_mut()) {
        if c.is_empty() {
            return None;
        }
        c.sort_by(f64::total_cmp);
        *o = c[c.len() / 2];
    }
    Some(out)
}

/// Samples in the running mean of the training curve.
const CURVE_WINDOW: usize = 50;

/// Times one worker runs a run again after a stage failed in it, before `occ train` fails.
const RUN_RETRIES: u32 = 2;

/// The training curve of a `train.jsonl`: each loss term (the critic's, then the
/// planner's, as the forecaster logged them, weighted) against the trained sample, as a
/// running mean over [`CURVE_WINDOW`] samples, one panel per term; resumed runs continue
/// the same file, so the curve covers the whole training.
pub fn write_curve(log: &Path, png: &Path) -> anyhow::Result<()> {
    let text =
        std::fs::read_to_string(log).with_context(|| format!("reading {}", log.display()))?;
    let mut terms: Vec<Vec<(f64, f64)>> = Vec::new();
    for (sample, line) in text.lines().enumerate() {
        let Ok(v) = serde_json::from_str::<serde_json::Value>(line) else {
            continue;
        };
        let Some(losses) = v.get("losses").and_then(serde_json::Value::as_array) else {
            continue;
        };
        terms.resize_with(terms.len().max(losses.len()), Vec::new);
        for (term, l) in terms.iter_mut().zip(losses) {
            if let Some(l) = l.as_f64() {
                term.push((sample as f64, l));
            }
        }
    }
    anyhow::ensure!(
        terms.iter().any(|t| !t.is_empty()),
        "{}: no losses",
        log.display()
    );
    let names = if terms.len() == 2 {
        [
            "critic loss (raymax / freespace BCE)",
            "planner loss (max-margin, weighted)",
        ]
    } else {
        ["loss", "loss"]
    };
    let panels: Vec<occ_telemetry::chart::Panel> = terms
        .iter()
        .zip(names)
        .filter(|(t, _)| !t.is_empty())
        .map(|(t, name)| {
            let mut sum = 0.0;
            let smooth = t
                .iter()
                .enumerate()
                .map(|(i, &(x, y))| {
                    sum += y;
                    if i >= CURVE_WINDOW {
                        sum -= t[i - CURVE_WINDOW].1;
                    }
                    (x, sum / (i + 1).min(CURVE_WINDOW) as f64)
                })
                .collect();
            occ_telemetry::chart::Panel {
                title: name.to_string(),
                x_label: "trained sample".to_string(),
                y_label: "loss".to_string(),
                y_range: None,
                series: vec![occ_telemetry::chart::Series {
                    name: format!("mean of {CURVE_WINDOW}"),
                    points: smooth,
                }],
            }
        })
        .collect();
    occ_telemetry::chart::write_chart(&panels, png, 520 * panels.len() as u32, 360)
        .with_context(|| format!("writing {}", png.display()))
}
