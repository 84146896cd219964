//! `taco-sim`: the simulator's command line.

use std::path::PathBuf;
use std::sync::Arc;

use anyhow::{Context, Result, bail};
use clap::{Parser, Subcommand};

use taco_sim::bench::{BenchConfig, run_bench};
use taco_sim::control::Gains;
use taco_sim::datagen::DatagenConfig;
use taco_sim::dataset::{DatagenJob, Shard, run_datagen};
use taco_sim::dynamics::{Integrator, Model, VehicleState};
use taco_sim::params::VehicleParams;
use taco_sim::scenario::{Scenario, rollout_trace, trace_to_csv};
use taco_sim::traj::{AnyTrajectory, MinSnap, PiecewisePolynomial, Trajectory};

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

/// Rigid-body integrator (the rotor lag is always integrated exactly).
#[derive(clap::Args, Clone, Copy)]
struct IntegratorArgs {
    #[arg(long, value_enum, default_value_t = IntegratorArg::Rk3)]
    integrator: IntegratorArg,
    /// Integrator substeps per 10 ms control period.
    #[arg(long, default_value_t = Model::DEFAULT_SUBSTEPS, value_parser = clap::value_parser!(u32).range(1..=64))]
    substeps: u32,
}

#[derive(clap::ValueEnum, Clone, Copy)]
enum IntegratorArg {
    Rk4,
    Rk3,
    Midpoint,
}

impl From<IntegratorArg> for Integrator {
    fn from(a: IntegratorArg) -> Self {
        match a {
            IntegratorArg::Rk4 => Integrator::Rk4,
            IntegratorArg::Rk3 => Integrator::Rk3,
            IntegratorArg::Midpoint => Integrator::Midpoint,
        }
    }
}

#[derive(Subcommand)]
enum Cmd {
    /// Roll a scenario JSON out and write its trace CSV (RotorPy's columns).
    Rollout {
        scenario: PathBuf,
        #[arg(short, long)]
        output: PathBuf,
        #[command(flatten)]
        integ: IntegratorArgs,
    },
    /// Closed-loop throughput: B vehicles on random MinSnap trajectories with random gains.
    Bench {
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
    },
    /// Generate a predictor dataset (g, o, τ̄, c): .npy files plus manifest.json.
    Datagen {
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
        /// Samples simulated at once.
        #[arg(long, default_value_t = 65_536)]
        block: u64,
    },
    /// Solve a MinSnap trajectory through waypoints and write it as a uav_trajectories CSV.
    Minsnap {
        /// A waypoint x,y,z in metres (world frame); repeat the flag, at least twice.
        #[arg(long = "waypoint", value_parser = parse_point, required = true, allow_hyphen_values = true)]
        waypoints: Vec<[f64; 3]>,
        /// Average speed used for time allocation, m/s (one value) or one speed per segment.
        #[arg(long, num_args = 1.., value_delimiter = ',', default_value = "1.0")]
        v_avg: Vec<f64>,
        #[arg(short, long)]
        output: PathBuf,
    },
    /// Fly one simulated Crazyflie on a uav_trajectories / Crazyswarm CSV and print its tracking error.
    Fly {
        /// Piecewise-polynomial CSV (duration, x^0..x^7, y^0..y^7, z^0..z^7, yaw^0..yaw^7).
        #[arg(long, default_value = "sim/data/figure8.csv")]
        trajectory: PathBuf,
        /// Gains as 8 comma-separated numbers kp_x,kp_y,kp_z,kv_x,kv_y,kv_z,kR,kOmega (default: nominal).
        #[arg(long, value_delimiter = ',', num_args = 8)]
        gains: Option<Vec<f64>>,
        /// Vehicle preset: crazyflie (tau_m 5 ms) or crazyflie-rotorpy3 (72 ms).
        #[arg(long, default_value = "crazyflie")]
        preset: String,
        /// Write the trace CSV here.
        #[arg(short, long)]
        output: Option<PathBuf>,
    },
}

fn parse_bounds(s: &str) -> Result<[f64; 2], String> {
    let (a, b) = s
        .split_once(':')
        .ok_or_else(|| format!("`{s}`: expected lo:hi"))?;
    let lo: f64 = a.trim().parse().map_err(|e| format!("`{a}`: {e}"))?;
    let hi: f64 = b.trim().parse().map_err(|e| format!("`{b}`: {e}"))?;
    if !(lo.is_finite() && hi.is_finite() && lo <= hi) {
        return Err(format!("`{s}`: need finite lo <= hi"));
    }
    Ok([lo, hi])
}

fn parse_point(s: &str) -> Result<[f64; 3], String> {
    let v: Vec<f64> = s
        .split(',')
        .map(|c| c.trim().parse::<f64>().map_err(|e| format!("`{c}`: {e}")))
        .collect::<Result<_, _>>()?;
    match <[f64; 3]>::try_from(v) {
        Ok(p) if p.iter().all(|c| c.is_finite()) => Ok(p),
        Ok(_) => Err(format!("`{s}`: coordinates must be finite")),
        Err(v) => Err(format!("`{s}`: expected x,y,z, got {} numbers", v.len())),
    }
}

fn main() -> Result<()> {
    let cli = Cli::parse();
    match cli.cmd {
        Cmd::Rollout {
            scenario,
            output,
            integ,
        } => {
            let text = std::fs::read_to_string(&scenario)
                .with_context(|| format!("reading {}", scenario.display()))?;
            let sc =
                Scenario::from_json(&text).with_context(|| format!("in {}", scenario.display()))?;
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
        }
        Cmd::Bench {
            batch,
            steps,
            threads,
            seed,
            reps,
            integ,
        } => {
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
        }
        Cmd::Datagen {
            samples,
            seed,
            out,
            shard,
            config,
            gain_bounds,
            speed,
            samples_per_trajectory,
            gains_per_state,
            block,
        } => {
            let mut cfg = match config {
                Some(path) => {
                    let text = std::fs::read_to_string(&path)
                        .with_context(|| format!("reading {}", path.display()))?;
                    serde_json::from_str(&text)
                        .with_context(|| format!("datagen config {}", path.display()))?
                }
                None => DatagenConfig::default(),
            };
            cfg.seed = seed;
            if let Some(b) = gain_bounds {
                cfg.gain_bounds = b.try_into().expect("clap enforces 8 pairs");
            }
            if let Some(s) = speed {
                cfg.speed_m_s = s;
            }
            if let Some(k) = samples_per_trajectory {
                cfg.samples_per_trajectory = k;
            }
            if let Some(k) = gains_per_state {
                cfg.gains_per_state = k;
                cfg.samples_per_trajectory = cfg.samples_per_trajectory.max(k).div_ceil(k) * k;
            }
            let job = DatagenJob {
                config: cfg,
                samples_total: samples,
                shard,
                out_dir: out,
                block,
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
        }
        Cmd::Minsnap {
            waypoints,
            v_avg,
            output,
        } => {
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
        }
        Cmd::Fly {
            trajectory,
            gains,
            preset,
            output,
        } => {
            let gains = match gains {
                Some(g) => Gains::from_array(g.try_into().expect("clap enforces 8 values")),
                None => Gains::NOMINAL,
            };
            gains
                .validate()
                .map_err(anyhow::Error::msg)
                .context("--gains")?;
            let params = VehicleParams::preset(&preset)
                .with_context(|| format!("unknown --preset `{preset}`"))?;
            let poly = PiecewisePolynomial::from_csv_path(&trajectory)
                .with_context(|| format!("reading trajectory {}", trajectory.display()))?;
            let pieces = poly.num_segments();
            let traj = Arc::new(AnyTrajectory::Piecewise(poly));
            let duration = traj
                .duration_s()
                .expect("piecewise trajectories are finite");
            let start = traj.eval(0.0).pos_world_m;
            let model = Model::new(params.clone(), 0.01, Model::DEFAULT_SUBSTEPS)
                .map_err(anyhow::Error::msg)?;
            let steps = (duration / model.dt_s).round() as u64;
            let rows = rollout_trace(
                model,
                VehicleState::hover_at(&params, start),
                gains,
                traj,
                steps,
            );
            let errs: Vec<f64> = rows
                .iter()
                .map(|r| {
                    (0..3)
                        .map(|k| (r.state.pos_world_m[k] - r.ref_pos_world_m[k]).powi(2))
                        .sum::<f64>()
                        .sqrt()
                })
                .collect();
            let mean = errs.iter().sum::<f64>() / errs.len() as f64;
            let rms = (errs.iter().map(|e| e * e).sum::<f64>() / errs.len() as f64).sqrt();
            let max = errs.iter().cloned().fold(0.0, f64::max);
            println!(
                "trajectory {} ({duration:.2} s, {pieces} pieces), gains {:?}",
                trajectory.display(),
                gains.to_array()
            );
            let crashed = (rows.len() as u64) < steps + 1;
            println!(
                "tracking error: mean {mean:.4} m, rms {rms:.4} m, max {max:.4} m{}",
                if crashed {
                    " — CRASHED (position error > 5 m or non-finite state)"
                } else {
                    ""
                }
            );
            if let Some(out) = output {
                std::fs::write(&out, trace_to_csv(&rows))
                    .with_context(|| format!("writing {}", out.display()))?;
                println!("trace -> {}", out.display());
            }
            if crashed {
                std::process::exit(2);
            }
        }
    }
    Ok(())
}
