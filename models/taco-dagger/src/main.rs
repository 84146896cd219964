//! `taco-dagger`: a predictor dataset whose states come from flights the learned tuner flies
//! itself (DAgger; see the crate docs). The files are `taco-sim datagen`'s, the manifest
//! records the model (by checksum) under `policy`.

use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::Parser;
use taco_core::{SearchBudget, SearchMode};
use taco_dagger::{TunerPolicy, TunerPolicyConfig, served_budget};
use taco_sim::datagen::DatagenConfig;
use taco_sim::dataset::{DatagenJob, Shard, read_config, run_datagen_with};

#[derive(Parser)]
#[command(version, about)]
struct Cli {
    /// The model whose tuner flies the closed-loop flights (metadata JSON, ONNX beside it).
    #[arg(long, default_value = "models/full.json")]
    model: PathBuf,
    /// Samples in the whole dataset (all shards together).
    #[arg(long)]
    samples: u64,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Output folder (created).
    #[arg(short, long)]
    out: PathBuf,
    /// This run's part of the dataset, i/n.
    #[arg(long, default_value = "0/1", value_parser = Shard::parse)]
    shard: Shard,
    /// A JSON datagen config (a manifest's `config`); defaults otherwise. A config with
    /// `airframes` flies sampled airframes, each run of samples with its own vehicle (for a
    /// `full_airframe` model; `taco-sim datagen --airframes` writes such a manifest).
    #[arg(long)]
    config: Option<PathBuf>,
    /// Fraction of sample states from the tuner's flights (the rest: perturbed states).
    #[arg(long, default_value_t = 1.0)]
    closed_loop_fraction: f64,
    /// Of each state's `gains_per_state` samples, how many (the last) label perturbations of
    /// the gains the tuner flies there instead of uniform gains (taco_sim::datagen).
    #[arg(long)]
    local_gains_per_state: Option<u64>,
    /// σ of those perturbations, a fraction of each gain's bound width.
    #[arg(long)]
    local_gain_std: Option<f64>,
    /// Probability of uniform gains instead of the tuner's at a replan.
    #[arg(long, default_value_t = 0.2)]
    explore: f64,
    /// The search per replan: full, or proposal (the model's gain proposal refined on F̂;
    /// what taco-server answers by default when the model ships one).
    #[arg(long, default_value = "full", value_parser = parse_mode)]
    mode: SearchMode,
    /// λ of the model's horizon guard (default: its metadata's; 0 flies unguarded).
    #[arg(long)]
    guard_weight: Option<f64>,
    /// Search budget per replan (default: the server's for the mode on this model, a
    /// proposal's own `search_budget` included): N uniform samples …
    #[arg(long)]
    uniform_samples: Option<usize>,
    /// … N_r perturbations per iteration …
    #[arg(long)]
    perturbations: Option<usize>,
    /// … refinement iterations.
    #[arg(long)]
    iterations: Option<usize>,
    /// Seed of the search's random streams.
    #[arg(long, default_value_t = 0)]
    search_seed: u64,
    /// Samples simulated at once.
    #[arg(long, default_value_t = 4096)]
    block: u64,
}

fn parse_mode(s: &str) -> Result<SearchMode, String> {
    SearchMode::from_name(s)
        .ok_or_else(|| format!("unknown mode `{s}` (one of {})", SearchMode::names()))
}

fn main() -> Result<()> {
    let cli = Cli::parse();
    let mut config = match &cli.config {
        Some(path) => read_config(path).context("--config")?,
        None => DatagenConfig::default(),
    };
    config.seed = cli.seed;
    config.closed_loop_fraction = cli.closed_loop_fraction;
    if let Some(k) = cli.local_gains_per_state {
        config.local_gains_per_state = k;
    }
    if let Some(s) = cli.local_gain_std {
        config.local_gain_std = s;
    }
    let default = served_budget(&cli.model, cli.mode)?;
    let policy_cfg = TunerPolicyConfig {
        explore: cli.explore,
        budget: SearchBudget {
            uniform_samples: cli.uniform_samples.unwrap_or(default.uniform_samples),
            perturbations: cli.perturbations.unwrap_or(default.perturbations),
            iterations: cli.iterations.unwrap_or(default.iterations),
            ..default
        },
        seed: cli.search_seed,
        guard_weight: cli.guard_weight,
    };
    let mut policy = TunerPolicy::load(&cli.model, policy_cfg)
        .with_context(|| format!("loading the policy model {}", cli.model.display()))?;
    let job = DatagenJob {
        config,
        samples_total: cli.samples,
        shard: cli.shard,
        out_dir: cli.out,
        block: cli.block,
        progress: std::io::IsTerminal::is_terminal(&std::io::stderr()),
    };
    let m = run_datagen_with(&job, &mut policy)?;
    println!(
        "{} on-policy samples (shard {}/{}, rows {}..{}) in {:.1} s = {:.1} samples/s, {} crashed -> {}",
        m.samples,
        m.shard.index,
        m.shard.count,
        m.first_sample,
        m.first_sample + m.samples,
        m.elapsed_s,
        m.samples_per_s,
        m.crashed,
        job.out_dir.display()
    );
    println!("checksum {}", m.checksum);
    Ok(())
}
