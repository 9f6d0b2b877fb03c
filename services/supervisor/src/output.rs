//! The one place where the CLI writes to stdout and stderr.
#![allow(clippy::print_stderr)]

use std::io::Write as _;

/// Writes a line to stdout. A closed stdout (`occ bench ... | head`) ends the process
/// quietly with status 0, as Unix tools do, instead of panicking.
fn stdout_line(text: &str) {
    let mut out = std::io::stdout().lock();
    if let Err(e) = writeln!(out, "{text}").and_then(|()| out.flush()) {
        if e.kind() == std::io::ErrorKind::BrokenPipe {
            std::process::exit(0);
        }
        eprintln!("error: writing to stdout: {e}");
    }
}

/// Prints a line of command output on stdout.
pub fn line(text: &str) {
    stdout_line(text);
}

/// Prints a JSON value as one line on stdout.
pub fn json_line(value: &serde_json::Value) {
    stdout_line(&value.to_string());
}

/// Prints an error with its chain of causes on stderr.
pub fn error(e: &anyhow::Error) {
    eprintln!("error: {e}");
    for cause in e.chain().skip(1) {
        eprintln!("  caused by: {cause}");
    }
}

/// A progress bar on stderr over `total` items called `unit` (rate and ETA; hidden when
/// stderr is not a terminal).
pub fn progress_bar(total: u64, unit: &str) -> indicatif::ProgressBar {
    let bar = indicatif::ProgressBar::new(total);
    bar.set_style(
        indicatif::ProgressStyle::with_template(&format!(
            "{{prefix}} [{{elapsed_precise}}] {{wide_bar}} {{pos}}/{{len}} {unit} ({{per_sec}}, eta {{eta}}) {{msg}}"
        ))
        .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
    );
    bar
}
