//! `taco-sim datagen`: a predictor dataset (g, o, τ̄, c) as .npy files plus manifest.json,
//! optionally one shard of it.

use std::path::PathBuf;

use anyhow::{Context, Result};
use taco_sim::airframes::AirframeSampling;
use taco_sim::datagen::DatagenConfig;
use taco_sim::dataset::{DatagenJob, Shard, read_config, run_datagen};
use taco_sim::params::VehicleParams;

use crate::args::parse_bounds;

#[derive(clap::Args)]
pub struct DatagenArgs {
    /// Samples in the whole dataset (all shards together).
    #[arg(long, default_value_t = 1_000_000)]
    samples: u64,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Output folder (created).
    #[arg(short, long)]
    out: PathBuf,
    /// This run's part of the dataset, i/n (e.g. a Kubernetes indexed Job or Slurm array index).
    #[arg(long, default_value = "0/1", value_parser = Shard::parse)]
    shard: Shard,
    /// A JSON file with a full datagen config (defaults otherwise; see the manifest's `config`).
    #[arg(long)]
    config: Option<PathBuf>,
    /// Gain bounds, 8 comma-separated lo:hi pairs (kp_x … kΩ).
    #[arg(long, value_delimiter = ',', num_args = 8, value_parser = parse_bounds)]
    gain_bounds: Option<Vec<[f64; 2]>>,
    /// Average speed range lo:hi, m/s.
    #[arg(long, value_parser = parse_bounds)]
    speed: Option<[f64; 2]>,
    /// Samples sharing one trajectory.
    #[arg(long)]
    samples_per_trajectory: Option<u64>,
    /// Consecutive samples sharing one initial state, differing only in gains (ranking sets).
    #[arg(long)]
    gains_per_state: Option<u64>,
    /// Fraction of sample states taken from closed-loop flights with randomly scheduled
    /// gains instead of perturbations of the reference (0–1; see taco_sim::datagen).
    #[arg(long)]
    closed_loop_fraction: Option<f64>,
    /// Of each closed-loop state's --gains-per-state samples, how many (the last) label
    /// perturbations of the gains its flight flies instead of uniform gains (issue 13).
    #[arg(long)]
    local_gains_per_state: Option<u64>,
    /// σ of those perturbations, a fraction of each gain's bound width (default 0.1).
    #[arg(long)]
    local_gain_std: Option<f64>,
    /// The one vehicle of the dataset, a preset: crazyflie, crazyflie-rotorpy3,
    /// crazyflie-brushless or hummingbird.
    #[arg(long, conflicts_with = "airframes")]
    preset: Option<String>,
    /// Draw an airframe per run of samples instead (issue #16): `default` for the documented
    /// mixture (taco_sim::airframes, models/README.md) or a JSON file with an airframe
    /// sampling ({samples_per_airframe, families: [...]}).
    #[arg(long)]
    airframes: Option<String>,
    /// Samples simulated at once.
    #[arg(long, default_value_t = 65_536)]
    block: u64,
}

impl DatagenArgs {
    /// The config file's (or the default) config with the flags applied.
    fn config(&self) -> Result<DatagenConfig> {
        let mut cfg = match &self.config {
            Some(path) => read_config(path).context("--config")?,
            None => DatagenConfig::default(),
        };
        cfg.seed = self.seed;
        if let Some(b) = &self.gain_bounds {
            cfg.gain_bounds = b.clone().try_into().expect("clap enforces 8 pairs");
        }
        if let Some(s) = self.speed {
            cfg.speed_m_s = s;
        }
        if let Some(k) = self.samples_per_trajectory {
            cfg.samples_per_trajectory = k;
        }
        if let Some(f) = self.closed_loop_fraction {
            cfg.closed_loop_fraction = f;
        }
        if let Some(k) = self.local_gains_per_state {
            cfg.local_gains_per_state = k;
        }
        if let Some(s) = self.local_gain_std {
            cfg.local_gain_std = s;
        }
        if let Some(name) = &self.preset {
            cfg.vehicle = VehicleParams::preset_named(name, "--preset")?;
        }
        match self.airframes.as_deref() {
            None => {}
            Some("default") => cfg.airframes = Some(AirframeSampling::default_mixture()),
            Some(path) => {
                let text = std::fs::read_to_string(path)
                    .with_context(|| format!("--airframes: reading {path}"))?;
                let sampling: AirframeSampling = serde_json::from_str(&text)
                    .with_context(|| format!("--airframes: {path} is not an airframe sampling"))?;
                cfg.airframes = Some(sampling);
            }
        }
        if let Some(k) = self.gains_per_state {
            cfg.gains_per_state = k;
            cfg.samples_per_trajectory = cfg.samples_per_trajectory.max(k).div_ceil(k) * k;
        }
        Ok(cfg)
    }
}

pub fn run(a: DatagenArgs) -> Result<()> {
    let job = DatagenJob {
        config: a.config()?,
        samples_total: a.samples,
        shard: a.shard,
        out_dir: a.out,
        block: a.block,
        progress: std::io::IsTerminal::is_terminal(&std::io::stderr()),
    };
    let m = run_datagen(&job)?;
    println!(
        "{} samples (shard {}/{}, rows {}..{}) in {:.1} s = {:.0} samples/s, {} crashed ({:.1}%) -> {}",
        m.samples,
        m.shard.index,
        m.shard.count,
        m.first_sample,
        m.first_sample + m.samples,
        m.elapsed_s,
        m.samples_per_s,
        m.crashed,
        100.0 * m.crashed as f64 / m.samples.max(1) as f64,
        job.out_dir.display()
    );
    println!("checksum {}", m.checksum);
    Ok(())
}
