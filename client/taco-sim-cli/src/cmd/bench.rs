//! `taco-sim bench`: closed-loop throughput of the batched simulator.

use anyhow::{Result, bail};
use taco_sim::bench::{BenchConfig, run_bench};

use crate::args::IntegratorArgs;

#[derive(clap::Args)]
pub struct BenchArgs {
    #[arg(long, default_value_t = 10_000)]
    batch: usize,
    #[arg(long, default_value_t = 500)]
    steps: u64,
    /// Worker threads (default: all cores).
    #[arg(long)]
    threads: Option<usize>,
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Timed repetitions; the best is reported with the median.
    #[arg(long, default_value_t = 3)]
    reps: usize,
    #[command(flatten)]
    integ: IntegratorArgs,
}

pub fn run(a: BenchArgs) -> Result<()> {
    let BenchArgs {
        batch,
        steps,
        threads,
        seed,
        reps,
        integ,
    } = a;
    if batch == 0 || steps == 0 || reps == 0 {
        bail!("--batch, --steps and --reps must be >= 1");
    }
    if let Some(n) = threads {
        rayon::ThreadPoolBuilder::new()
            .num_threads(n)
            .build_global()?;
    }
    let report = run_bench(&BenchConfig {
        batch,
        steps,
        seed,
        reps,
        integrator: integ.integrator.into(),
        substeps: integ.substeps,
    })?;
    println!("{report}");
    Ok(())
}
