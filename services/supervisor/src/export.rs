//! `occ export`: a checkpoint (or the seeded initial weights) written as an ONNX model.

use anyhow::Context as _;
use occ_geom::{Grid, Profile};
use occ_model::ForecastNet;
use occ_model::burn::module::Module as _;

use crate::cli::ExportArgs;
use crate::output;

/// `occ export --profile P [--checkpoint C] --out M.onnx`.
pub fn run(args: &ExportArgs) -> anyhow::Result<()> {
    let profile = Profile::from_name(&args.profile)?;
    let grid = Grid::profile(profile);
    let config = occ_forecaster::trainable::model_config(&grid, profile == Profile::Reference);
    let device = occ_model::cpu_device();
    let net = match &args.checkpoint {
        Some(path) => ForecastNet::load(path, &config, &device)
            .with_context(|| format!("--checkpoint {}", path.display()))?,
        None => ForecastNet::new_seeded(&config, &device, args.seed)
            .context("building the network")?
            .valid(),
    };
    let [c, l, w] = grid.input_shape();
    let spec = net
        .to_spec([1, c, l, w])
        .context("describing the network")?;
    occ_onnx::write_onnx(&spec, &args.out)
        .with_context(|| format!("writing {}", args.out.display()))?;
    output::line(&format!(
        "{}: {} network ({} parameters, {:.2} GMAC per frame), input [1, {c}, {l}, {w}], outputs {:?}{}",
        args.out.display(),
        profile.name(),
        config.param_count(),
        config.macs(l, w) as f64 / 1e9,
        spec.outputs,
        if args.checkpoint.is_none() {
            format!(" (initial weights, seed {})", args.seed)
        } else {
            String::new()
        }
    ));
    Ok(())
}
