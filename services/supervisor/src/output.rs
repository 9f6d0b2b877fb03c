//! The one place where the CLI writes to stdout and stderr.
#![allow(clippy::print_stdout, clippy::print_stderr)]

/// Prints a line of command output on stdout.
pub fn line(text: &str) {
    println!("{text}");
}

/// Prints a JSON value as one line on stdout.
pub fn json_line(value: &serde_json::Value) {
    println!("{value}");
}

/// Prints an error with its chain of causes on stderr.
pub fn error(e: &anyhow::Error) {
    eprintln!("error: {e}");
    for cause in e.chain().skip(1) {
        eprintln!("  caused by: {cause}");
    }
}
