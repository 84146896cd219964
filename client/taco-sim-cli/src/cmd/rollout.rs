//! `taco-sim rollout`: one scenario JSON rolled out to a trace CSV.

use std::path::PathBuf;
use std::sync::Arc;

use anyhow::{Context, Result};
use taco_sim::dynamics::Model;
use taco_sim::scenario::{Scenario, rollout_trace, trace_to_csv};

use crate::args::IntegratorArgs;

#[derive(clap::Args)]
pub struct RolloutArgs {
    scenario: PathBuf,
    #[arg(short, long)]
    output: PathBuf,
    #[command(flatten)]
    integ: IntegratorArgs,
}

pub fn run(a: RolloutArgs) -> Result<()> {
    let RolloutArgs {
        scenario,
        output,
        integ,
    } = a;
    let text = std::fs::read_to_string(&scenario)
        .with_context(|| format!("reading {}", scenario.display()))?;
    let sc = Scenario::from_json(&text).with_context(|| format!("in {}", scenario.display()))?;
    let model = Model::new(sc.params()?, sc.dt, integ.substeps)
        .map_err(anyhow::Error::msg)?
        .with_integrator(integ.integrator.into());
    let rows = rollout_trace(
        model,
        sc.initial_vehicle_state(),
        sc.gains,
        Arc::new(sc.build_trajectory()?),
        sc.steps(),
    );
    std::fs::write(&output, trace_to_csv(&rows))
        .with_context(|| format!("writing {}", output.display()))?;
    if rows.len() as u64 != sc.steps() + 1 {
        eprintln!(
            "warning: vehicle crashed after {} of {} steps",
            rows.len() - 1,
            sc.steps()
        );
    }
    println!("{}: {} rows -> {}", sc.name, rows.len(), output.display());
    Ok(())
}
