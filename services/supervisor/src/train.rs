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
}

impl TrainFiles {
    fn in_dir(dir: &Path) -> Self {
        Self {
            checkpoint: dir.join("checkpoint.safetensors"),
            onnx: dir.join("model.onnx"),
            log: dir.join("train.jsonl"),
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
    let base = crate::graph_run::resolve_graph(&args.graph, Mode::Train)?;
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
        let reader = occ_log::LogReader::open(log, &occ_log::LogTopics::default())
            .with_context(|| format!("--log {}", log.display()))?;
        sweeps.push(reader.cloud_count() as u64);
    }
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("creating {}", args.out.display()))?;
    let out = std::path::absolute(&args.out)
        .with_context(|| format!("resolving {}", args.out.display()))?;
    let files = TrainFiles::in_dir(&out);
    if files.checkpoint.exists() && !args.resume {
        anyhow::bail!(
            "{} exists: pass --resume to continue that training, or another --out",
            files.checkpoint.display()
        );
    }
    if !args.resume {
        let _ = std::fs::remove_file(&files.log);
    }
    let total: u64 = sweeps.iter().sum::<u64>() * u64::from(args.epochs);
    let progress = output::progress_bar(total, "samples");
    let clock: Arc<dyn Clock> = Arc::new(SystemMonotonicClock::new());
    occ_stage::install_stop_handlers().context("installing the SIGINT/SIGTERM handlers")?;
    let watch = Stopwatch::start();
    let mut done_before = 0u64;
    // a resumed run counts only the samples it appends
    let mut log_offset = std::fs::metadata(&files.log).map_or(0, |m| m.len());
    let mut trained = 0u64;
    let mut last_loss = None;
    let runs = args.logs.len() * args.epochs as usize;
    let mut run = 0usize;
    for epoch in 0..args.epochs {
        for (log, &log_sweeps) in args.logs.iter().zip(&sweeps) {
            run += 1;
            progress.set_prefix(format!(
                "epoch {}/{} log {}",
                epoch + 1,
                args.epochs,
                log.display()
            ));
            let mut graph = base.clone();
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
            if run == runs {
                extra.push("--export-onnx".to_string());
                extra.push(files.onnx.display().to_string());
            }
            graph.push_node_args(&forecaster, extra);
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
            let stopped = crate::graph_run::run_to_end(
                &graph,
                crate::graph_run::binaries(args.bin_dir.as_ref()),
                Arc::clone(&clock),
                "train",
                tick,
            )
            .with_context(|| format!("training on {}", log.display()))?;
            done_before += log_sweeps;
            if stopped {
                progress.abandon_with_message("stopped; the checkpoint holds the last saved state");
                return Ok(());
            }
        }
    }
    progress.finish();
    let wall_s = watch.elapsed_s();
    let _ = last_record(&files.log, &mut log_offset, &mut trained);
    output::line(&format!(
        "trained {} epoch(s) over {} log(s): {total} sweeps, {trained} trained samples (the rest had no 3 s future) in {:.1} s ({:.2} samples/s), last loss {}",
        args.epochs,
        args.logs.len(),
        wall_s,
        trained as f64 / wall_s.max(1e-9),
        last_loss.map_or_else(|| "-".to_string(), |l| format!("{l:.4}"))
    ));
    output::line(&format!(
        "checkpoint {}, model {}, log {}",
        files.checkpoint.display(),
        files.onnx.display(),
        files.log.display()
    ));
    Ok(())
}
