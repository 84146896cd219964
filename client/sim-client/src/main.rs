//! `taco-sim`: the simulator's command line, and the simulator client (`fly --server`,
//! `loadtest`, `latency`).

use std::io::IsTerminal;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Duration;

use anyhow::{Context, Result, bail};
use clap::{Parser, Subcommand};
use tracing_subscriber::EnvFilter;

use taco_client::fly::{FlyOutcome, FlySpec, fly};
use taco_client::gain_loop::{GainLoop, Pacing};
use taco_client::grpc::{GrpcTuner, check_target, normalize_url};
use taco_client::loadtest::{LoadtestConfig, default_connections, latency, loadtest};
use taco_client::queries::QueryPool;
use taco_client::scheduler::SchedulerConfig;
use taco_proto::pb;

use taco_sim::bench::{BenchConfig, run_bench};
use taco_sim::control::Gains;
use taco_sim::datagen::{DatagenConfig, group_trajectory};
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
        /// Fraction of sample states taken from closed-loop flights with randomly scheduled
        /// gains instead of perturbations of the reference (0–1; see taco_sim::datagen).
        #[arg(long)]
        closed_loop_fraction: Option<f64>,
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
    /// Fly simulated Crazyflies on a uav_trajectories / Crazyswarm CSV and print their tracking
    /// error; with --server each one asks the gain server for gains every replanning period.
    Fly {
        /// Piecewise-polynomial CSV (duration, x^0..x^7, y^0..y^7, z^0..z^7, yaw^0..yaw^7).
        #[arg(long, default_value = "sim/data/figure8.csv")]
        trajectory: PathBuf,
        /// Instead of --trajectory: vehicle i flies trajectory i of the dataset distribution
        /// (`datagen`'s mix of MinSnap, random polynomials and ZigZag) with this seed.
        #[arg(long, conflicts_with = "trajectory")]
        random_trajectories: Option<u64>,
        /// Gains as 8 comma-separated numbers kp_x,kp_y,kp_z,kv_x,kv_y,kv_z,kR,kOmega (default:
        /// nominal); with --server, the gains flown until the first reply.
        #[arg(long, value_delimiter = ',', num_args = 8)]
        gains: Option<Vec<f64>>,
        /// Vehicle preset: crazyflie (tau_m 5 ms) or crazyflie-rotorpy3 (72 ms).
        #[arg(long, default_value = "crazyflie")]
        preset: String,
        /// Write the trace CSV here (several vehicles: one file each, NAME_i.csv).
        #[arg(short, long)]
        output: Option<PathBuf>,
        /// Vehicles flown at once (in one batch, in lockstep).
        #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u64).range(1..=100_000))]
        vehicles: u64,
        /// Gain server (taco-server), e.g. http://127.0.0.1:50051.
        #[arg(long)]
        server: Option<String>,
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
    },
    /// Load test: many virtual vehicles, each sending OptimizeGains at a fixed rate with a
    /// random phase, for a bounded time; prints rate, latency percentiles, misses and errors.
    Loadtest {
        /// Gain server, e.g. http://127.0.0.1:50051 (loopback unless --allow-remote).
        #[arg(long)]
        server: String,
        #[arg(long, default_value_t = 100)]
        vehicles: usize,
        /// Requests per second and vehicle.
        #[arg(long, default_value_t = 2.0)]
        rate_hz: f64,
        #[arg(long, default_value_t = 10.0)]
        duration_s: f64,
        /// Per-request deadline (default: the replanning period, 1 / rate).
        #[arg(long)]
        deadline_ms: Option<f64>,
        /// HTTP/2 connections shared by the vehicles (default: one per 100 vehicles, ≤ 64).
        #[arg(long)]
        connections: Option<usize>,
        /// Seed of the phases and of the simulated flights the requests replay.
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// The server's pid, to report its CPU time.
        #[arg(long)]
        server_pid: Option<u32>,
        #[command(flatten)]
        budget: BudgetArgs,
        /// Write the numbers as JSON here.
        #[arg(long)]
        json: Option<PathBuf>,
        #[arg(long)]
        allow_remote: bool,
    },
    /// Sequential single-vehicle OptimizeGains round trips: p50 / p99 / mean latency.
    Latency {
        #[arg(long)]
        server: String,
        #[arg(long, default_value_t = 1000, value_parser = clap::value_parser!(u64).range(1..))]
        requests: u64,
        #[arg(long, default_value_t = 50)]
        warmup: u64,
        #[arg(long, default_value_t = 5000.0)]
        timeout_ms: f64,
        #[arg(long, default_value_t = 0)]
        seed: u64,
        #[command(flatten)]
        budget: BudgetArgs,
        #[arg(long)]
        json: Option<PathBuf>,
        #[arg(long)]
        allow_remote: bool,
    },
    /// Experiments reproducing the paper (seeded; see client/sim-client/README.md).
    Eval {
        #[command(subcommand)]
        which: EvalCmd,
    },
}

#[derive(Subcommand)]
enum EvalCmd {
    /// Table II: mean position error (crashes) of Nominal, Oracle (Static), Oracle (Adaptive),
    /// TACO (Full) and TACO (No-Traj) on the MinSnap, MinSnap-Hard, MinSnap-Varying, ZigZag and
    /// Lissajous test sets.
    Table2 {
        /// Trajectories per test set.
        #[arg(long, default_value_t = 50, value_parser = clap::value_parser!(u64).range(1..=100_000))]
        trajectories: u64,
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Test sets, comma-separated.
        #[arg(long, value_delimiter = ',', default_value = "minsnap,minsnap-hard,minsnap-varying,zigzag,lissajous", value_parser = taco_client::eval::TestSet::parse)]
        sets: Vec<taco_client::eval::TestSet>,
        /// Methods, comma-separated.
        #[arg(long, value_delimiter = ',', default_value = "nominal,oracle-static,oracle-adaptive,full,notraj,mpc", value_parser = taco_client::eval::Method::parse)]
        methods: Vec<taco_client::eval::Method>,
        /// Folder with full.json and notraj.json (servers started by eval).
        #[arg(long, default_value = "models")]
        models_dir: PathBuf,
        /// Use this running server for TACO (Full) instead of starting one.
        #[arg(long)]
        server_full: Option<String>,
        /// Use this running server for TACO (No-Traj) instead of starting one.
        #[arg(long)]
        server_notraj: Option<String>,
        /// Every reply is applied this long after its request (lockstep; multiple of 10 ms; the
        /// real round trip must stay below it minus 5 ms for the run to be reproducible).
        #[arg(long, default_value_t = 50)]
        latency_ms: u32,
        /// Write results.json, results.csv and table.md here (created).
        #[arg(long)]
        out: Option<PathBuf>,
        /// Oracle (Static): closed-loop flights evaluated per trajectory (CMA-ES budget).
        #[arg(long, default_value_t = 600, value_parser = clap::value_parser!(u64).range(12..=1_000_000))]
        oracle_static_evals: u64,
        /// Oracle (Adaptive): 1 s rollouts evaluated per replan (CMA-ES budget).
        #[arg(long, default_value_t = 240, value_parser = clap::value_parser!(u64).range(12..=1_000_000))]
        oracle_adaptive_evals: u64,
        /// TACO methods: fly the nominal gains instead of asking when the position error
        /// exceeds this (m; together with --envelope-vel-m-s). Default: always ask.
        #[arg(long, requires = "envelope_vel_m_s")]
        envelope_pos_m: Option<f64>,
        /// … or the velocity error exceeds this (m/s).
        #[arg(long, requires = "envelope_pos_m")]
        envelope_vel_m_s: Option<f64>,
        #[command(flatten)]
        gain_loop: LoopArgs,
        #[arg(long)]
        allow_remote: bool,
    },
    /// Trajectory adaptation (paper §VI): MinSnap trajectories through 5 keypoints flown as
    /// planned or adapted every second through AdaptTrajectory, with nominal or TACO gains;
    /// mean keypoint error per variant.
    Adapt {
        #[arg(long, default_value_t = 30, value_parser = clap::value_parser!(u64).range(1..=100_000))]
        trajectories: u64,
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Seconds between adaptations.
        #[arg(long, default_value_t = 1.0)]
        adapt_period_s: f64,
        /// Gradient steps per AdaptTrajectory call (0: the server's default, 20).
        #[arg(long, default_value_t = 100)]
        steps: u32,
        /// Folder with full.json (the server started by eval).
        #[arg(long, default_value = "models")]
        models_dir: PathBuf,
        /// Use this running Full-model server instead of starting one.
        #[arg(long)]
        server: Option<String>,
        /// TACO gain replies are applied this long after each request (lockstep).
        #[arg(long, default_value_t = 50)]
        latency_ms: u32,
        /// Write results.json, results.csv and table.md here (created).
        #[arg(long)]
        out: Option<PathBuf>,
        #[command(flatten)]
        gain_loop: LoopArgs,
        #[arg(long)]
        allow_remote: bool,
    },
    /// Tables I and III: one path at four speeds (Slow, Med, Fast, X-Fast); gains tuned for
    /// each speed (Table I: Oracle (Static); Table III: TACO's schedule) flown on every speed.
    Speeds {
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Oracle (Static): closed-loop flights evaluated per speed (CMA-ES budget).
        #[arg(long, default_value_t = 600, value_parser = clap::value_parser!(u64).range(12..=1_000_000))]
        oracle_static_evals: u64,
        #[arg(long, default_value = "models")]
        models_dir: PathBuf,
        /// Use this running Full-model server instead of starting one.
        #[arg(long)]
        server: Option<String>,
        #[arg(long, default_value_t = 50)]
        latency_ms: u32,
        /// Write results.json, table1.md and table3.md here (created).
        #[arg(long)]
        out: Option<PathBuf>,
        #[command(flatten)]
        gain_loop: LoopArgs,
        #[arg(long)]
        allow_remote: bool,
    },
}

/// The gain-scheduling loop's settings.
#[derive(clap::Args, Clone, Copy)]
struct LoopArgs {
    /// Seconds between gain requests.
    #[arg(long, default_value_t = 0.5)]
    replan_period_s: f64,
    /// Deadline of a request, ms (default: the replanning period).
    #[arg(long)]
    deadline_ms: Option<f64>,
    /// Consecutive misses after which a vehicle flies the nominal gains.
    #[arg(long, default_value_t = 2)]
    max_misses: u32,
    /// Longest backoff after an unreachable or overloaded server, s.
    #[arg(long, default_value_t = 4.0)]
    backoff_max_s: f64,
}

impl LoopArgs {
    fn config(&self) -> Result<SchedulerConfig> {
        let d = SchedulerConfig::default();
        let c = SchedulerConfig {
            replan_period_s: self.replan_period_s,
            deadline_s: self.deadline_ms.map_or(self.replan_period_s, |ms| ms / 1e3),
            max_misses: self.max_misses,
            backoff_initial_s: d.backoff_initial_s.min(self.backoff_max_s),
            backoff_max_s: self.backoff_max_s,
            nominal: Gains::NOMINAL,
        };
        c.validate().map_err(anyhow::Error::msg)?;
        Ok(c)
    }
}

/// Search budget sent with each request (unset: the server's defaults).
#[derive(clap::Args, Clone, Copy)]
struct BudgetArgs {
    /// N: uniform samples per round.
    #[arg(long)]
    uniform_samples: Option<u32>,
    /// N_r: perturbations of the best per iteration.
    #[arg(long)]
    perturbations: Option<u32>,
    #[arg(long)]
    iterations: Option<u32>,
}

impl BudgetArgs {
    fn budget(&self) -> Option<pb::SearchBudget> {
        let b = *self;
        (b.uniform_samples.is_some() || b.perturbations.is_some() || b.iterations.is_some()).then(
            || pb::SearchBudget {
                uniform_samples: b.uniform_samples.unwrap_or(0),
                perturbations: b.perturbations.unwrap_or(0),
                iterations: b.iterations.unwrap_or(0),
                perturbation_std: 0.0,
            },
        )
    }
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

fn runtime() -> Result<tokio::runtime::Runtime> {
    tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()
        .context("starting the tokio runtime")
}

fn write_json(path: &Path, value: &impl serde::Serialize) -> Result<()> {
    let text = serde_json::to_string_pretty(value)?;
    std::fs::write(path, text + "\n").with_context(|| format!("writing {}", path.display()))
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
            closed_loop_fraction,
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
            if let Some(f) = closed_loop_fraction {
                cfg.closed_loop_fraction = f;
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
            random_trajectories,
            gains,
            preset,
            output,
            vehicles,
            server,
            gain_loop,
            realtime,
            speed,
            json,
            gains_log,
            plot,
            budget,
            allow_remote,
        } if server.is_some()
            || vehicles > 1
            || random_trajectories.is_some()
            || json.is_some()
            || plot.is_some() =>
        {
            fly_many(FlyArgs {
                trajectory,
                random_trajectories,
                gains,
                preset,
                output,
                vehicles: vehicles as usize,
                server,
                gain_loop,
                realtime: realtime.then_some(speed),
                json,
                gains_log,
                plot,
                budget,
                allow_remote,
            })?;
        }
        Cmd::Fly {
            trajectory,
            gains,
            preset,
            output,
            ..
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
        Cmd::Loadtest {
            server,
            vehicles,
            rate_hz,
            duration_s,
            deadline_ms,
            connections,
            seed,
            server_pid,
            budget,
            json,
            allow_remote,
        } => {
            check_target(&server, allow_remote).map_err(anyhow::Error::msg)?;
            let cfg = LoadtestConfig {
                url: normalize_url(&server),
                vehicles,
                rate_hz,
                duration_s,
                deadline: Duration::try_from_secs_f64(
                    deadline_ms.map_or(1.0 / rate_hz, |ms| ms / 1e3),
                )
                .context("--deadline-ms")?,
                connections: connections.unwrap_or_else(|| default_connections(vehicles)),
                seed,
                server_pid,
                budget: budget.budget(),
            };
            cfg.validate().map_err(anyhow::Error::msg)?;
            let pool = Arc::new(
                QueryPool::build(seed, vehicles.min(256), 1.0 / rate_hz)
                    .map_err(anyhow::Error::msg)?,
            );
            let report = runtime()?
                .block_on(loadtest(&cfg, pool))
                .map_err(anyhow::Error::msg)?;
            println!("{report}");
            if let Some(p) = json {
                write_json(&p, &report)?;
            }
        }
        Cmd::Latency {
            server,
            requests,
            warmup,
            timeout_ms,
            seed,
            budget,
            json,
            allow_remote,
        } => {
            check_target(&server, allow_remote).map_err(anyhow::Error::msg)?;
            let url = normalize_url(&server);
            let timeout = Duration::try_from_secs_f64(timeout_ms / 1e3).context("--timeout-ms")?;
            let pool = QueryPool::build(seed, 64, 0.5).map_err(anyhow::Error::msg)?;
            let rt = runtime()?;
            let report = rt.block_on(async {
                let ch = taco_client::grpc::endpoint(&url, Duration::from_secs(5))
                    .map_err(anyhow::Error::msg)?
                    .connect()
                    .await
                    .with_context(|| format!("connecting to {url}"))?;
                let tuner = GrpcTuner::from_channel(ch).with_budget(budget.budget());
                anyhow::Ok(
                    latency(
                        &url,
                        &tuner,
                        &pool,
                        requests as usize,
                        warmup as usize,
                        timeout,
                    )
                    .await,
                )
            })?;
            println!("{report}");
            if let Some(p) = json {
                write_json(&p, &report)?;
            }
            if report.errors > 0 {
                bail!("{} of {requests} requests failed", report.errors);
            }
        }
        Cmd::Eval {
            which:
                EvalCmd::Table2 {
                    trajectories,
                    seed,
                    sets,
                    methods,
                    models_dir,
                    server_full,
                    server_notraj,
                    latency_ms,
                    out,
                    oracle_static_evals,
                    oracle_adaptive_evals,
                    envelope_pos_m,
                    envelope_vel_m_s,
                    gain_loop,
                    allow_remote,
                },
        } => {
            use taco_client::eval::{EvalConfig, Method, ServerProcess, progress_bar, run_table2};
            use taco_client::oracle::OracleConfig;
            let cfg = EvalConfig {
                sets,
                methods,
                trajectories: trajectories as usize,
                seed,
                latency_ms,
                scheduler: gain_loop.config()?,
                oracle_static: OracleConfig {
                    max_evals: oracle_static_evals as usize,
                    ..OracleConfig::static_default(seed)
                },
                oracle_adaptive: OracleConfig {
                    max_evals: oracle_adaptive_evals as usize,
                    ..OracleConfig::adaptive_default(seed)
                },
                envelope: envelope_pos_m.zip(envelope_vel_m_s).map(|(p, v)| {
                    taco_client::guard::Envelope {
                        max_pos_err_m: p,
                        max_vel_err_m_s: v,
                    }
                }),
            };
            cfg.validate().map_err(anyhow::Error::msg)?;
            let mut servers = std::collections::BTreeMap::new();
            let mut children = Vec::new();
            for (m, given) in [(Method::Full, server_full), (Method::NoTraj, server_notraj)] {
                if !cfg.methods.contains(&m) {
                    continue;
                }
                let url = match given {
                    Some(u) => {
                        check_target(&u, allow_remote).map_err(anyhow::Error::msg)?;
                        normalize_url(&u)
                    }
                    None => {
                        let bin = ServerProcess::default_bin().map_err(anyhow::Error::msg)?;
                        let model = models_dir.join(m.model_file().expect("server method"));
                        let p = ServerProcess::start(&bin, &model).map_err(anyhow::Error::msg)?;
                        eprintln!(
                            "{}: {} ({}, pid {})",
                            m.title(),
                            p.url,
                            model.display(),
                            p.pid()
                        );
                        let u = p.url.clone();
                        children.push(p);
                        u
                    }
                };
                servers.insert(m, url);
            }
            let table = run_table2(&cfg, &servers, &progress_bar()).map_err(anyhow::Error::msg)?;
            drop(children);
            println!(
                "Table II: {} trajectories per set, seed {}, replies applied {} ms after each request\n",
                cfg.trajectories, cfg.seed, cfg.latency_ms
            );
            print!("{}", table.markdown());
            println!("\nmean position error over the flight, m (crashes: error > 5 m, excluded)");
            println!("\nPaired: the same, over the trajectories no method crashed on\n");
            print!("{}", table.paired_markdown());
            print!("{}", table.timing_text());
            println!("total {:.1} s", table.wall_s);
            if let Some(dir) = out {
                std::fs::create_dir_all(&dir)
                    .with_context(|| format!("creating {}", dir.display()))?;
                write_json(&dir.join("results.json"), &table)?;
                std::fs::write(dir.join("results.csv"), table.csv())
                    .with_context(|| format!("writing {}", dir.display()))?;
                std::fs::write(
                    dir.join("table.md"),
                    format!(
                        "{}\nPaired (trajectories no method crashed on):\n\n{}",
                        table.markdown(),
                        table.paired_markdown()
                    ),
                )
                .with_context(|| format!("writing {}", dir.display()))?;
                println!("results -> {}", dir.display());
            }
        }
        Cmd::Eval {
            which:
                EvalCmd::Adapt {
                    trajectories,
                    seed,
                    adapt_period_s,
                    steps,
                    models_dir,
                    server,
                    latency_ms,
                    out,
                    gain_loop,
                    allow_remote,
                },
        } => {
            use taco_client::adapt_eval::{AdaptEvalConfig, run_adapt};
            use taco_client::eval::progress_bar;
            let cfg = AdaptEvalConfig {
                trajectories: trajectories as usize,
                seed,
                adapt_period_s,
                steps,
                latency_ms,
                scheduler: gain_loop.config()?,
            };
            cfg.validate().map_err(anyhow::Error::msg)?;
            let (url, child) = full_server(server, allow_remote, &models_dir)?;
            let report = run_adapt(&cfg, &url, &progress_bar()).map_err(anyhow::Error::msg)?;
            drop(child);
            println!(
                "Trajectory adaptation: {} MinSnap trajectories through 5 keypoints, seed {}, adapted every {} s\n",
                cfg.trajectories, cfg.seed, cfg.adapt_period_s
            );
            print!("{}", report.markdown());
            let adapted: Vec<_> = report
                .flights
                .iter()
                .filter(|f| f.adaptations > 0)
                .collect();
            let calls: u32 = adapted.iter().map(|f| f.adaptations).sum();
            let failures: u32 = report.flights.iter().map(|f| f.adapt_failures).sum();
            let before: f64 = adapted.iter().map(|f| f.predicted_cost_before).sum();
            let after: f64 = adapted.iter().map(|f| f.predicted_cost_after).sum();
            let residual = adapted
                .iter()
                .map(|f| f.max_constraint_residual)
                .fold(0.0, f64::max);
            println!(
                "\nkeypoint error: distance to keypoints 2–5 at their knot times, m (crashes excluded)\n{calls} AdaptTrajectory calls ({failures} failed): predicted cost {before:.2} → {after:.2} in sum, max constraint residual {residual:.1e}"
            );
            println!("total {:.1} s", report.wall_s);
            if let Some(dir) = out {
                report.write(&dir).map_err(anyhow::Error::msg)?;
                println!("results -> {}", dir.display());
            }
        }
        Cmd::Eval {
            which:
                EvalCmd::Speeds {
                    seed,
                    oracle_static_evals,
                    models_dir,
                    server,
                    latency_ms,
                    out,
                    gain_loop,
                    allow_remote,
                },
        } => {
            use taco_client::eval::progress_bar;
            use taco_client::oracle::OracleConfig;
            use taco_client::speeds_eval::{SpeedsConfig, run_speeds};
            if latency_ms < 10 || !latency_ms.is_multiple_of(10) {
                bail!("--latency-ms must be a multiple of 10, at least 10");
            }
            let cfg = SpeedsConfig {
                oracle: OracleConfig {
                    max_evals: oracle_static_evals as usize,
                    ..OracleConfig::static_default(seed)
                },
                latency_ms,
                scheduler: gain_loop.config()?,
            };
            let (url, child) = full_server(server, allow_remote, &models_dir)?;
            let pb = progress_bar();
            pb.set_message("Oracle (Static) per speed, then TACO flights");
            let r = run_speeds(&cfg, &url).map_err(anyhow::Error::msg)?;
            pb.finish_and_clear();
            drop(child);
            println!(
                "Table I: mean position error, m — static gains tuned by Oracle (Static) for one speed, flown at every speed (bold: best in the column)\n"
            );
            print!("{}", r.table1_markdown());
            println!(
                "\nTable III: mean position error, m — TACO's gain schedule recorded at one speed, replayed by phase at every speed (diagonal: TACO's own flight)\n"
            );
            print!("{}", r.table3_markdown());
            println!(
                "\nOracle (Static): {:.1} s for 4 speeds; TACO flights: {:.1} s",
                r.oracle_s, r.taco_s
            );
            if let Some(dir) = out {
                std::fs::create_dir_all(&dir)
                    .with_context(|| format!("creating {}", dir.display()))?;
                write_json(&dir.join("results.json"), &r)?;
                std::fs::write(dir.join("table1.md"), r.table1_markdown())
                    .with_context(|| format!("writing {}", dir.display()))?;
                std::fs::write(dir.join("table3.md"), r.table3_markdown())
                    .with_context(|| format!("writing {}", dir.display()))?;
                println!("results -> {}", dir.display());
            }
        }
    }
    Ok(())
}

/// The Full-model server of an experiment: `server` if given (loopback unless
/// `allow_remote`), else a `taco-server` started on `models_dir/full.json` (killed when the
/// returned process is dropped).
fn full_server(
    server: Option<String>,
    allow_remote: bool,
    models_dir: &Path,
) -> Result<(String, Option<taco_client::eval::ServerProcess>)> {
    use taco_client::eval::ServerProcess;
    if let Some(u) = server {
        check_target(&u, allow_remote).map_err(anyhow::Error::msg)?;
        return Ok((normalize_url(&u), None));
    }
    let bin = ServerProcess::default_bin().map_err(anyhow::Error::msg)?;
    let model = models_dir.join("full.json");
    let p = ServerProcess::start(&bin, &model).map_err(anyhow::Error::msg)?;
    eprintln!(
        "TACO (Full): {} ({}, pid {})",
        p.url,
        model.display(),
        p.pid()
    );
    Ok((p.url.clone(), Some(p)))
}

struct FlyArgs {
    trajectory: PathBuf,
    random_trajectories: Option<u64>,
    gains: Option<Vec<f64>>,
    preset: String,
    output: Option<PathBuf>,
    vehicles: usize,
    server: Option<String>,
    gain_loop: LoopArgs,
    realtime: Option<f64>,
    json: Option<PathBuf>,
    gains_log: Option<PathBuf>,
    plot: Option<PathBuf>,
    budget: BudgetArgs,
    allow_remote: bool,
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
    if let Some(url) = &a.server {
        check_target(url, a.allow_remote).map_err(anyhow::Error::msg)?;
    }
    let gains = match a.gains {
        Some(g) => Gains::from_array(g.try_into().expect("clap enforces 8 values")),
        None => Gains::NOMINAL,
    };
    gains
        .validate()
        .map_err(anyhow::Error::msg)
        .context("--gains")?;
    let params = VehicleParams::preset(&a.preset)
        .with_context(|| format!("unknown --preset `{}`", a.preset))?;
    let (trajectories, what) = match a.random_trajectories {
        Some(seed) => {
            let cfg = DatagenConfig {
                seed,
                ..Default::default()
            };
            let t = (0..a.vehicles as u64)
                .map(|g| group_trajectory(&cfg, g).map(|(_, t)| Arc::new(t)))
                .collect::<Result<Vec<_>, _>>()
                .map_err(anyhow::Error::msg)?;
            (
                t,
                format!("dataset trajectories 0..{} of seed {seed}", a.vehicles),
            )
        }
        None => {
            let poly = PiecewisePolynomial::from_csv_path(&a.trajectory)
                .with_context(|| format!("reading trajectory {}", a.trajectory.display()))?;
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
                    vec![shared; a.vehicles]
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
        realtime_speed: a.realtime,
    };
    if let Some(s) = a.realtime
        && !(s.is_finite() && s > 0.0)
    {
        bail!("--speed must be > 0");
    }
    let outcome: FlyOutcome = match &a.server {
        None => {
            println!(
                "{what}, {} vehicles, gains {:?}",
                a.vehicles,
                gains.to_array()
            );
            fly::<GrpcTuner>(&spec, None)
        }
        Some(url) => {
            let url = normalize_url(url);
            let cfg = a.gain_loop.config()?;
            let rt = runtime()?;
            let tuner = {
                let _guard = rt.enter();
                GrpcTuner::connect_lazy(&url, Duration::from_secs(1))
                    .map_err(anyhow::Error::msg)?
                    .with_budget(a.budget.budget())
            };
            let pacing = if a.realtime.is_some() {
                Pacing::Realtime
            } else {
                Pacing::Lockstep
            };
            let mut gl = GainLoop::new(
                Arc::new(tuner),
                rt.handle().clone(),
                pacing,
                &cfg,
                (0..a.vehicles).map(|i| format!("sim{i}")).collect(),
                &vec![gains; a.vehicles],
                0.0,
            )
            .map_err(anyhow::Error::msg)?;
            println!(
                "{what}, {} vehicles, start gains {:?}, tuned by {url} every {} s (deadline {} ms, nominal after {} consecutive misses, {})",
                a.vehicles,
                gains.to_array(),
                cfg.replan_period_s,
                cfg.deadline_s * 1e3,
                cfg.max_misses,
                match a.realtime {
                    Some(s) => format!("real time ×{s}"),
                    None => "lockstep".into(),
                }
            );
            fly(&spec, Some(&mut gl))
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
    let mut total = taco_client::scheduler::SchedulerStats::default();
    for v in &outcome.vehicles {
        if let Some(s) = &v.loop_stats {
            total.add(s);
        }
    }
    print!(
        "all {n} vehicles: mean tracking error {mean:.4} m, worst max {worst:.4} m, {crashed} crashed"
    );
    if a.server.is_some() {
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
                if a.server.is_some() { "TACO" } else { "fixed" }
            );
            taco_client::plot::flight_svg(&path, &title, v, &gains, &outcome.gain_changes)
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
        write_json(p, &outcome)?;
    }
    if crashed > 0 {
        std::process::exit(2);
    }
    Ok(())
}
