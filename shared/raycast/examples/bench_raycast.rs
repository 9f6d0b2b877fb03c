//! Prints one JSON line per raycast kernel, as `occ bench raycast` will:
//! `cargo run --release -p occ-raycast --example bench_raycast -- [THREADS] [ITERS] [POINTS] [KERNEL...]`.
#![allow(clippy::print_stdout)] // this is command-line output

use occ_geom::{Grid, Profile};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let mut args = std::env::args().skip(1);
    let threads: usize = args.next().map(|a| a.parse()).transpose()?.unwrap_or(2);
    let iters: usize = args.next().map(|a| a.parse()).transpose()?.unwrap_or(10);
    let points: usize = args
        .next()
        .map(|a| a.parse())
        .transpose()?
        .unwrap_or(100_000);
    let only: Vec<String> = args.collect();
    let only: Vec<&str> = if only.is_empty() {
        occ_raycast::bench::KERNELS.to_vec()
    } else {
        only.iter().map(String::as_str).collect()
    };
    let grid = Grid::profile(Profile::Reference);
    for r in occ_raycast::bench::run_kernels(&grid, points, 7, threads, iters, &only)? {
        println!("{}", serde_json::to_string(&r)?);
    }
    Ok(())
}
