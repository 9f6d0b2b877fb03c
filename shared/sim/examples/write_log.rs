//! Writes a synthetic log: `cargo run --release -p occ-sim --example write_log -- \
//! [SCENARIO] [SEED] [DURATION_S] [OUT.mcap] [dense]`. Time it with `time`.

use std::path::PathBuf;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let arg = |i: usize| args.get(i).map(String::as_str);
    let scenario = occ_sim::Scenario::from_name(arg(0).unwrap_or("urban"))?;
    let seed: u64 = arg(1).unwrap_or("0").parse()?;
    let duration_s: f64 = arg(2).unwrap_or("60").parse()?;
    let out = PathBuf::from(arg(3).unwrap_or("sim.mcap"));
    let mut config = occ_sim::SimConfig::new(scenario, seed, duration_s);
    if arg(4) == Some("dense") {
        config.lidar = occ_sim::LidarConfig::dense();
    }
    let summary = occ_sim::write_log(&config, &out, &mut |_, _| {})?;
    eprintln!("{summary:?}");
    Ok(())
}
