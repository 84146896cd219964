//! `taco-sim minsnap`: a MinSnap trajectory through waypoints, written as a uav_trajectories
//! CSV.

use std::path::PathBuf;

use anyhow::{Context, Result};
use taco_sim::traj::MinSnap;

use crate::args::parse_point;

#[derive(clap::Args)]
pub struct MinsnapArgs {
    /// A waypoint x,y,z in metres (world frame); repeat the flag, at least twice.
    #[arg(long = "waypoint", value_parser = parse_point, required = true, allow_hyphen_values = true)]
    waypoints: Vec<[f64; 3]>,
    /// Average speed used for time allocation, m/s (one value) or one speed per segment.
    #[arg(long, num_args = 1.., value_delimiter = ',', default_value = "1.0")]
    v_avg: Vec<f64>,
    #[arg(short, long)]
    output: PathBuf,
}

pub fn run(a: MinsnapArgs) -> Result<()> {
    let MinsnapArgs {
        waypoints,
        v_avg,
        output,
    } = a;
    let ms = if let [v] = v_avg[..] {
        MinSnap::with_avg_speed(&waypoints, v)
    } else {
        MinSnap::with_segment_speeds(&waypoints, &v_avg)
    }
    .context("MinSnap")?;
    let poly = ms.into_polynomial();
    poly.write_csv(&output)
        .with_context(|| format!("writing {}", output.display()))?;
    println!(
        "{} pieces, {:.3} s -> {}",
        poly.num_segments(),
        poly.total_duration_s(),
        output.display()
    );
    Ok(())
}
