//! `taco-sim fly`: simulated Crazyflies on a trajectory CSV (or the dataset's random
//! trajectories), with fixed gains or gains from a taco-server every replanning period.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use anyhow::{Context, Result, bail};
use taco_core::Gains;
use taco_eval::fly::{FlyOutcome, FlySpec, fly};
use taco_gain_loop::gain_loop::{GainLoop, Pacing};
use taco_gain_loop::grpc::{check_target, normalize_url};
use taco_gain_loop::replicas::{ReplicaOptions, ReplicaSet, ReplicaStats};
use taco_sim::datagen::{DatagenConfig, group_trajectory};
use taco_sim::dynamics::{Model, VehicleState};
use taco_sim::params::VehicleParams;
use taco_sim::scenario::{rollout_trace, trace_to_csv};
use taco_sim::traj::{AnyTrajectory, PiecewisePolynomial, Trajectory};

use super::{runtime, write_json};
use crate::args::{BudgetArgs, LoopArgs, SecurityArgs};

#[derive(clap::Args)]
pub struct FlyArgs {
    /// Piecewise-polynomial CSV (duration, x^0..x^7, y^0..y^7, z^0..z^7, yaw^0..yaw^7), as
    /// uav_trajectories / Crazyswarm write it.
    #[arg(long, default_value = "sim/data/figure8.csv")]
    trajectory: PathBuf,
    /// Added to every position of --trajectory, m: X,Y,Z (those files start at the origin;
    /// e.g. 0,0,1 flies it 1 m up).
    #[arg(long, value_parser = parse_offset, default_value = "0,0,0", allow_hyphen_values = true,
          conflicts_with = "random_trajectories")]
    offset_m: [f64; 3],
    /// Stretches --trajectory in time (Crazyswarm's timescale: 2 flies it half as fast),
    /// 0.5 ..= 10.
    #[arg(long, default_value_t = 1.0, conflicts_with = "random_trajectories")]
    time_scale: f64,
    /// Instead of --trajectory: vehicle i flies trajectory i of the dataset distribution
    /// (`datagen`'s mix of MinSnap, random polynomials and ZigZag) with this seed.
    #[arg(long, conflicts_with = "trajectory")]
    random_trajectories: Option<u64>,
    /// Gains as 8 comma-separated numbers kp_x,kp_y,kp_z,kv_x,kv_y,kv_z,k_r,k_omega
    /// (default: nominal); with --server, the gains flown until the first reply.
    #[arg(long)]
    gains: Option<Gains>,
    /// Vehicle preset: crazyflie (tau_m 5 ms) or crazyflie-rotorpy3 (72 ms).
    #[arg(long, default_value = "crazyflie")]
    preset: String,
    /// Write the trace CSV here (several vehicles: one file each, NAME_i.csv).
    #[arg(short, long)]
    output: Option<PathBuf>,
    /// Vehicles flown at once (in one batch, in lockstep).
    #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u64).range(1..=100_000))]
    vehicles: u64,
    /// Gain server (taco-server), e.g. http://127.0.0.1:50051. Several replicas: a
    /// comma-separated list or the flag repeated; requests are balanced over the replicas that
    /// are up and fail over within the deadline (see taco_gain_loop::replicas).
    #[arg(long, value_delimiter = ',')]
    server: Vec<String>,
    #[command(flatten)]
    gain_loop: LoopArgs,
    /// Pace the simulation at the wall clock (default: lockstep, the simulated clock stops
    /// while requests are out and replies land after their measured round trip).
    #[arg(long, requires = "server")]
    realtime: bool,
    /// Simulated seconds per wall-clock second with --realtime.
    #[arg(long, default_value_t = 1.0, requires = "realtime")]
    speed: f64,
    /// Write the per-vehicle results as JSON here.
    #[arg(long)]
    json: Option<PathBuf>,
    /// Write every gain change (t, vehicle, 8 gains, source) as CSV here.
    #[arg(long, requires = "server")]
    gains_log: Option<PathBuf>,
    /// Write an SVG of the flight here: reference vs flown path (top and side view),
    /// position error and gains over time (several vehicles: one file each, NAME_i.svg).
    #[arg(long)]
    plot: Option<PathBuf>,
    #[command(flatten)]
    budget: BudgetArgs,
    /// Allow a --server that is not on this machine.
    #[arg(long)]
    allow_remote: bool,
    #[command(flatten)]
    security: SecurityArgs,
}

fn parse_offset(s: &str) -> Result<[f64; 3], String> {
    taco_core::error::parse_xyz("--offset-m", s).map_err(|e| e.msg)
}

/// The --trajectory CSV, moved by --offset-m and stretched by --time-scale.
fn read_csv(path: &Path, offset_m: [f64; 3], time_scale: f64) -> Result<PiecewisePolynomial> {
    PiecewisePolynomial::from_csv_path(path)
        .with_context(|| format!("reading trajectory {}", path.display()))?
        .shifted_scaled(offset_m, time_scale)
        .context("--offset-m / --time-scale")
}

pub fn run(a: FlyArgs) -> Result<()> {
    if !a.server.is_empty()
        || a.vehicles > 1
        || a.random_trajectories.is_some()
        || a.json.is_some()
        || a.plot.is_some()
    {
        fly_many(a)
    } else {
        fly_one(a)
    }
}

/// One vehicle, fixed gains, a trajectory CSV: exactly the `fly` of before the gain loop.
fn fly_one(a: FlyArgs) -> Result<()> {
    let FlyArgs {
        trajectory,
        offset_m,
        time_scale,
        gains,
        preset,
        output,
        ..
    } = a;
    let gains = gains.unwrap_or(Gains::NOMINAL);
    let params = VehicleParams::preset_named(&preset, "--preset")?;
    let poly = read_csv(&trajectory, offset_m, time_scale)?;
    let pieces = poly.num_segments();
    let traj = Arc::new(AnyTrajectory::Piecewise(poly));
    let duration = traj
        .duration_s()
        .expect("piecewise trajectories are finite");
    let start = traj.eval(0.0).pos_world_m;
    let model =
        Model::new(params.clone(), 0.01, Model::DEFAULT_SUBSTEPS).map_err(anyhow::Error::msg)?;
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
    Ok(())
}

/// `path` with `_i` before its extension.
fn indexed(path: &Path, i: usize) -> PathBuf {
    let stem = path
        .file_stem()
        .map_or("trace".into(), |s| s.to_string_lossy());
    let name = match path.extension() {
        Some(e) => format!("{stem}_{i}.{}", e.to_string_lossy()),
        None => format!("{stem}_{i}"),
    };
    path.with_file_name(name)
}

/// `fly` with several vehicles, random trajectories or a gain server.
fn fly_many(a: FlyArgs) -> Result<()> {
    let vehicles = a.vehicles as usize;
    let realtime = a.realtime.then_some(a.speed);
    for url in &a.server {
        check_target(url, a.allow_remote)?;
    }
    let gains = a.gains.unwrap_or(Gains::NOMINAL);
    let params = VehicleParams::preset_named(&a.preset, "--preset")?;
    let (trajectories, what) = match a.random_trajectories {
        Some(seed) => {
            let cfg = DatagenConfig {
                seed,
                ..Default::default()
            };
            let t = (0..vehicles as u64)
                .map(|g| group_trajectory(&cfg, g).map(|(_, t)| Arc::new(t)))
                .collect::<Result<Vec<_>, _>>()
                .map_err(anyhow::Error::msg)?;
            (
                t,
                format!("dataset trajectories 0..{} of seed {seed}", vehicles),
            )
        }
        None => {
            let poly = read_csv(&a.trajectory, a.offset_m, a.time_scale)?;
            let what = format!(
                "trajectory {} ({:.2} s, {} pieces)",
                a.trajectory.display(),
                poly.total_duration_s(),
                poly.num_segments()
            );
            (
                {
                    // One trajectory shared by every vehicle.
                    let shared = Arc::new(AnyTrajectory::Piecewise(poly));
                    vec![shared; vehicles]
                },
                what,
            )
        }
    };
    let spec = FlySpec {
        trajectories,
        params,
        gains,
        record_traces: a.output.is_some() || a.plot.is_some(),
        realtime_speed: realtime,
    };
    if let Some(s) = realtime
        && !(s.is_finite() && s > 0.0)
    {
        bail!("--speed must be > 0");
    }
    let mut replica_stats = None;
    let outcome: FlyOutcome = match &a.server[..] {
        [] => {
            println!(
                "{what}, {} vehicles, gains {:?}",
                vehicles,
                gains.to_array()
            );
            fly::<ReplicaSet>(&spec, None)
        }
        urls => {
            let urls: Vec<String> = urls.iter().map(|u| normalize_url(u)).collect();
            let cfg = a.gain_loop.config()?;
            let rt = runtime()?;
            let tuner = Arc::new({
                let _guard = rt.enter();
                ReplicaSet::connect_lazy(
                    &urls,
                    a.budget.budget(),
                    ReplicaOptions {
                        security: a.security.security()?,
                        ..Default::default()
                    },
                )?
            });
            let pacing = if realtime.is_some() {
                Pacing::Realtime
            } else {
                Pacing::Lockstep
            };
            let mut gl = GainLoop::new(
                tuner.clone(),
                rt.handle().clone(),
                pacing,
                &cfg,
                (0..vehicles).map(|i| format!("sim{i}")).collect(),
                &vec![gains; vehicles],
                0.0,
            )
            .map_err(anyhow::Error::msg)?;
            println!(
                "{what}, {} vehicles, start gains {:?}, tuned by {} every {} s (deadline {} ms, nominal after {} consecutive misses, {})",
                vehicles,
                gains.to_array(),
                urls.join(", "),
                cfg.replan_period_s,
                cfg.deadline_s * 1e3,
                cfg.max_misses,
                match realtime {
                    Some(s) => format!("real time ×{s}"),
                    None => "lockstep".into(),
                }
            );
            let outcome = fly(&spec, Some(&mut gl));
            replica_stats = Some(tuner.stats());
            outcome
        }
    };
    let n = outcome.vehicles.len();
    for v in &outcome.vehicles {
        println!(
            "vehicle {}: {:.2} s, {}",
            v.vehicle,
            v.duration_s,
            v.error_text()
        );
        let l = v.loop_text();
        if !l.is_empty() {
            println!("  gain loop: {l}");
        }
    }
    let crashed = outcome.vehicles.iter().filter(|v| v.crashed).count();
    let mean = outcome.vehicles.iter().map(|v| v.mean_err_m).sum::<f64>() / n as f64;
    let worst = outcome
        .vehicles
        .iter()
        .map(|v| v.max_err_m)
        .fold(0.0, f64::max);
    let mut total = taco_gain_loop::scheduler::SchedulerStats::default();
    for v in &outcome.vehicles {
        if let Some(s) = &v.loop_stats {
            total.add(s);
        }
    }
    print!(
        "all {n} vehicles: mean tracking error {mean:.4} m, worst max {worst:.4} m, {crashed} crashed"
    );
    if !a.server.is_empty() {
        print!(
            "; requests {}, applied {}, misses {}, fallbacks to nominal {} ({:.2} s wall)",
            total.requests,
            total.replies,
            total.misses(),
            total.fallbacks,
            outcome.wall_s
        );
    }
    println!();
    if !a.server.is_empty() {
        // The same vehicles on the start gains without the server, for comparison.
        let fixed = fly::<ReplicaSet>(
            &FlySpec {
                record_traces: false,
                realtime_speed: None,
                ..spec.clone()
            },
            None,
        );
        let fixed_mean =
            fixed.vehicles.iter().map(|v| v.mean_err_m).sum::<f64>() / fixed.vehicles.len() as f64;
        let fixed_crashed = fixed.vehicles.iter().filter(|v| v.crashed).count();
        println!(
            "fixed gains {:?} (no server): mean tracking error {fixed_mean:.4} m, {fixed_crashed} crashed → TACO {mean:.4} m ({:+.1} %)",
            gains.to_array(),
            100.0 * (mean / fixed_mean - 1.0)
        );
    }
    if let Some(rs) = replica_stats.as_ref().filter(|r| r.len() > 1) {
        for r in rs {
            println!(
                "  replica {}: answered {}, failed {}, went down {}×, came back {}×",
                r.url, r.answered, r.failed, r.went_down, r.came_back
            );
        }
    }
    if let Some(out) = &a.output {
        for v in &outcome.vehicles {
            let path = if n == 1 {
                out.clone()
            } else {
                indexed(out, v.vehicle)
            };
            std::fs::write(&path, trace_to_csv(&v.trace))
                .with_context(|| format!("writing {}", path.display()))?;
        }
        println!(
            "trace{} -> {}",
            if n == 1 { "" } else { "s" },
            if n == 1 {
                out.display().to_string()
            } else {
                indexed(out, 0).display().to_string() + " …"
            }
        );
    }
    if let Some(out) = &a.plot {
        for v in &outcome.vehicles {
            let path = if n == 1 {
                out.clone()
            } else {
                indexed(out, v.vehicle)
            };
            let title = format!(
                "vehicle {} — {} gains",
                v.vehicle,
                if a.server.is_empty() { "fixed" } else { "TACO" }
            );
            taco_eval::plot::flight_svg(&path, &title, v, &gains, &outcome.gain_changes)
                .map_err(anyhow::Error::msg)?;
        }
        println!(
            "plot{} -> {}",
            if n == 1 { "" } else { "s" },
            if n == 1 {
                out.display().to_string()
            } else {
                indexed(out, 0).display().to_string() + " …"
            }
        );
    }
    if let Some(p) = &a.gains_log {
        let mut text =
            String::from("t_s,vehicle,kp_x,kp_y,kp_z,kv_x,kv_y,kv_z,k_r,k_omega,source\n");
        for c in &outcome.gain_changes {
            let g: Vec<String> = c.gains.iter().map(|v| v.to_string()).collect();
            text += &format!(
                "{},{},{},{}\n",
                c.t_s,
                c.vehicle,
                g.join(","),
                serde_json::to_value(c.source)?.as_str().unwrap_or("?")
            );
        }
        std::fs::write(p, text).with_context(|| format!("writing {}", p.display()))?;
    }
    if let Some(p) = &a.json {
        #[derive(serde::Serialize)]
        struct Report<'a> {
            #[serde(flatten)]
            outcome: &'a FlyOutcome,
            /// Per server replica (with --server).
            #[serde(skip_serializing_if = "Option::is_none")]
            replicas: Option<&'a [ReplicaStats]>,
        }
        write_json(
            p,
            &Report {
                outcome: &outcome,
                replicas: replica_stats.as_deref(),
            },
        )?;
    }
    if crashed > 0 {
        std::process::exit(2);
    }
    Ok(())
}
