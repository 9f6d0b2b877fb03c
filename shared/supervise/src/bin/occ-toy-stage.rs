//! A deliberately misbehaving stage for occ-supervise's process tests.
//!
//! `--mode` picks the behaviour: `ok` (idle steps until stopped), `crash` (a runtime error
//! after `--steps` steps: exit code 1), `hang` (after `--steps` steps, never return from
//! `process`, so no heartbeat), `ignore-term` (ignores SIGTERM, otherwise `ok`),
//! `config-error` (`init` fails with a configuration error: exit code 78), `exit-config`
//! (exits with code 78 after `--steps` steps), `done` (finishes after `--steps` steps: exit
//! code 0). With `--once FILE` the misbehaviour happens only while FILE does not exist (the
//! first run creates it); later runs behave as `ok`.

use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Duration;

use occ_stage::{Stage, StageContext, StageError, Step, run_stage};

#[derive(Debug, clap::Args)]
struct ToyArgs {
    /// ok | crash | hang | ignore-term | config-error | exit-config | done
    #[arg(long, default_value = "ok")]
    mode: String,
    /// Steps before the misbehaviour.
    #[arg(long, default_value_t = 3)]
    steps: u64,
    /// Misbehave only while this file does not exist (the first run creates it).
    #[arg(long)]
    once: Option<PathBuf>,
}

#[derive(Debug)]
struct Toy {
    mode: String,
    steps: u64,
    done: u64,
}

impl Stage for Toy {
    type Args = ToyArgs;

    fn init(_ctx: &mut StageContext, args: ToyArgs) -> Result<Self, StageError> {
        let mut mode = args.mode;
        if let Some(once) = &args.once {
            if once.exists() {
                mode = "ok".to_string();
            } else {
                std::fs::write(once, b"ran").map_err(|e| StageError::runtime("--once", e))?;
            }
        }
        match mode.as_str() {
            "config-error" => return Err(StageError::config("--mode", "asked to fail")),
            "ignore-term" => {
                // SAFETY: setting a standard signal's disposition to SIG_IGN has no
                // preconditions.
                unsafe { libc::signal(libc::SIGTERM, libc::SIG_IGN) };
            }
            "ok" | "crash" | "hang" | "exit-config" | "done" => {}
            other => return Err(StageError::config("--mode", format!("unknown {other:?}"))),
        }
        Ok(Self {
            mode,
            steps: args.steps,
            done: 0,
        })
    }

    fn process(&mut self, ctx: &mut StageContext) -> Result<Step, StageError> {
        std::thread::sleep(ctx.wait_budget().min(Duration::from_millis(20)));
        self.done += 1;
        if self.done < self.steps {
            return Ok(Step::Continue);
        }
        match self.mode.as_str() {
            "crash" => Err(StageError::runtime("toy", "asked to crash")),
            "hang" => loop {
                std::thread::sleep(Duration::from_secs(1));
            },
            "exit-config" => std::process::exit(78),
            "done" => Ok(Step::Done),
            _ => Ok(Step::Continue),
        }
    }
}

fn main() -> ExitCode {
    run_stage::<Toy>(std::env::args_os())
}
