//! `taco-sim`: the simulator's command line, and the simulator client (`fly --server`,
//! `loadtest`, `latency`) and the paper's experiments (`eval`).
//!
//! ```text
//! main.rs          Cli / Cmd (the subcommands), tracing setup, dispatch
//! args.rs          argument groups shared by subcommands (IntegratorArgs, LoopArgs,
//!                  BudgetArgs) and value parsers
//! cmd/rollout.rs   rollout     cmd/bench.rs     bench       cmd/datagen.rs  datagen
//! cmd/minsnap.rs   minsnap     cmd/fly.rs       fly         cmd/loadtest.rs loadtest, latency
//! cmd/eval.rs      eval table2 | adapt | speeds (flags, servers, printing, result files)
//! loadtest.rs      the load and latency tests themselves
//! queries.rs       realistic requests from simulated flights
//! ```

use std::io::IsTerminal;

use anyhow::Result;
use clap::{Parser, Subcommand};
use tracing_subscriber::EnvFilter;

mod args;
mod cmd;
mod loadtest;
mod queries;

#[derive(Parser)]
#[command(
    name = "taco-sim",
    version,
    about = "RotorPy-faithful batched quadrotor simulator (TACO)"
)]
struct Cli {
    #[command(subcommand)]
    cmd: Cmd,
}

// Parsed once per process: the size difference between the variants does not matter.
#[allow(clippy::large_enum_variant)]
#[derive(Subcommand)]
enum Cmd {
    /// Roll a scenario JSON out and write its trace CSV (RotorPy's columns).
    Rollout(cmd::rollout::RolloutArgs),
    /// Closed-loop throughput: B vehicles on random MinSnap trajectories with random gains.
    Bench(cmd::bench::BenchArgs),
    /// Generate a predictor dataset (g, o, τ̄, c): .npy files plus manifest.json.
    Datagen(cmd::datagen::DatagenArgs),
    /// Solve a MinSnap trajectory through waypoints and write it as a uav_trajectories CSV.
    Minsnap(cmd::minsnap::MinsnapArgs),
    /// Fly simulated Crazyflies on a uav_trajectories / Crazyswarm CSV and print their tracking
    /// error; with --server each one asks the gain server for gains every replanning period.
    Fly(cmd::fly::FlyArgs),
    /// Load test: many virtual vehicles, each sending OptimizeGains at a fixed rate with a
    /// random phase, for a bounded time; prints rate, latency percentiles, misses and errors.
    Loadtest(cmd::loadtest::LoadtestArgs),
    /// Sequential single-vehicle OptimizeGains round trips: p50 / p99 / mean latency.
    Latency(cmd::loadtest::LatencyArgs),
    /// Experiments reproducing the paper (seeded; see client/taco-sim-cli/README.md).
    Eval {
        #[command(subcommand)]
        which: cmd::eval::EvalCmd,
    },
}

fn main() -> Result<()> {
    let cli = Cli::parse();
    tracing_subscriber::fmt()
        .with_env_filter(
            EnvFilter::try_from_default_env().unwrap_or_else(|_| EnvFilter::new("info")),
        )
        .with_writer(std::io::stderr)
        .with_ansi(std::io::stderr().is_terminal())
        .init();
    match cli.cmd {
        Cmd::Rollout(a) => cmd::rollout::run(a),
        Cmd::Bench(a) => cmd::bench::run(a),
        Cmd::Datagen(a) => cmd::datagen::run(a),
        Cmd::Minsnap(a) => cmd::minsnap::run(a),
        Cmd::Fly(a) => cmd::fly::run(a),
        Cmd::Loadtest(a) => cmd::loadtest::run(a),
        Cmd::Latency(a) => cmd::loadtest::run_latency(a),
        Cmd::Eval { which } => cmd::eval::run(which),
    }
}
