//! `taco-sim eval …`: the paper's experiments (Table II, trajectory adaptation, Tables I and
//! III), run by [`taco_eval`]; this module owns their flags, the servers they talk to and
//! what they print and write.

use std::collections::BTreeMap;
use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::{Arg, ArgAction, ArgMatches, Command, Subcommand};
use taco_eval::adapt::{AdaptEvalConfig, run_adapt};
use taco_eval::eval::{EvalConfig, Method, TestSet, progress_bar, run_table2};
use taco_eval::oracle::OracleConfig;
use taco_eval::server::{serve_full, serve_methods};
use taco_eval::speeds::{SpeedsConfig, run_speeds};

use super::write_json;
use crate::args::LoopArgs;

#[derive(Subcommand)]
pub enum EvalCmd {
    /// Table II: mean position error (crashes) of Nominal, Oracle (Static), Oracle (Adaptive),
    /// TACO (Full) and TACO (No-Traj) on the MinSnap, MinSnap-Hard, MinSnap-Varying, ZigZag and
    /// Lissajous test sets.
    Table2(Table2Args),
    /// Trajectory adaptation (paper §VI): MinSnap trajectories through 5 keypoints flown as
    /// planned or adapted every second through AdaptTrajectory, with nominal or TACO gains;
    /// mean keypoint error per variant.
    Adapt(AdaptArgs),
    /// Tables I and III: one path at four speeds (Slow, Med, Fast, X-Fast); gains tuned for
    /// each speed (Table I: Oracle (Static); Table III: TACO's schedule) flown on every speed.
    Speeds(SpeedsArgs),
}

#[derive(clap::Args)]
pub struct Table2Args {
    /// Trajectories per test set.
    #[arg(long, default_value_t = 50, value_parser = clap::value_parser!(u64).range(1..=100_000))]
    trajectories: u64,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Test sets, comma-separated.
    #[arg(long, value_delimiter = ',', default_value = "minsnap,minsnap-hard,minsnap-varying,zigzag,lissajous", value_parser = TestSet::parse)]
    sets: Vec<TestSet>,
    /// Methods, comma-separated.
    #[arg(long, value_delimiter = ',', default_value = Method::default_list(), value_parser = Method::parse)]
    methods: Vec<Method>,
    // `--server-full`, `--server-notraj`, …: one per server-backed method of the table.
    #[command(flatten)]
    servers: ServerUrls,
    #[command(flatten)]
    lockstep: LockstepArgs,
    /// Write results.json, results.csv and table.md here (created).
    #[arg(long)]
    out: Option<PathBuf>,
    /// Oracle (Static): closed-loop flights evaluated per trajectory (CMA-ES budget).
    #[arg(long, default_value_t = 600, value_parser = clap::value_parser!(u64).range(12..=1_000_000))]
    oracle_static_evals: u64,
    /// Oracle (Adaptive): 1 s rollouts evaluated per replan (CMA-ES budget).
    #[arg(long, default_value_t = 240, value_parser = clap::value_parser!(u64).range(12..=1_000_000))]
    oracle_adaptive_evals: u64,
    /// Oracle (Adaptive): apply each replan's gains this long after the state they were
    /// optimised from (ms, a multiple of 10 below 500). 0 is the paper's oracle; 50 puts it
    /// under the same delay as TACO's replies (`--latency-ms`).
    #[arg(long, default_value_t = 0, value_parser = clap::value_parser!(u32).range(0..500))]
    oracle_adaptive_latency_ms: u32,
    /// TACO methods: fly the nominal gains instead of asking when the position error
    /// exceeds this (m; together with --envelope-vel-m-s). Default: always ask.
    #[arg(long, requires = "envelope_vel_m_s")]
    envelope_pos_m: Option<f64>,
    /// … or the velocity error exceeds this (m/s).
    #[arg(long, requires = "envelope_pos_m")]
    envelope_vel_m_s: Option<f64>,
    /// The vehicles' airframe (issue 16): a preset (crazyflie, crazyflie-rotorpy3,
    /// crazyflie-brushless, hummingbird), optionally with a payload in kg carried like the
    /// vehicle's mass (`crazyflie+0.012`). The oracles search on it, TACO (Full) sends it to a
    /// server started on full_airframe.json (or the one given); on the Crazyflie, TACO (Full)
    /// runs on full.json and `--methods …,full-airframe` adds the multi-airframe model's row.
    #[arg(long)]
    airframe: Option<String>,
    /// TACO methods: write one SVG per flight (path, position error and gains over time) and
    /// its gain schedule (`<method>-<set>-<i>.gains.csv`) into this folder (created).
    #[arg(long)]
    plot_dir: Option<PathBuf>,
}

/// What every experiment flying TACO shares: the models of the servers it starts, when replies
/// land, the gain loop's settings and whether a server may be remote.
#[derive(clap::Args)]
pub struct LockstepArgs {
    /// Folder with the models (full.json, full_airframe.json, notraj.json) of the servers eval
    /// starts.
    #[arg(long, default_value = "models")]
    models_dir: PathBuf,
    /// Every reply is applied this long after its request (lockstep; multiple of 10 ms; the
    /// real round trip must stay below it minus 5 ms for the run to be reproducible).
    #[arg(long, default_value_t = 50)]
    latency_ms: u32,
    #[command(flatten)]
    gain_loop: LoopArgs,
    #[arg(long)]
    allow_remote: bool,
}

#[derive(clap::Args)]
pub struct AdaptArgs {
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
    /// Use this running Full-model server instead of starting one.
    #[arg(long)]
    server: Option<String>,
    #[command(flatten)]
    lockstep: LockstepArgs,
    /// Write results.json, results.csv and table.md here (created).
    #[arg(long)]
    out: Option<PathBuf>,
}

#[derive(clap::Args)]
pub struct SpeedsArgs {
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Oracle (Static): closed-loop flights evaluated per speed (CMA-ES budget).
    #[arg(long, default_value_t = 600, value_parser = clap::value_parser!(u64).range(12..=1_000_000))]
    oracle_static_evals: u64,
    /// Use this running Full-model server instead of starting one.
    #[arg(long)]
    server: Option<String>,
    #[command(flatten)]
    lockstep: LockstepArgs,
    /// Write results.json, table1.md and table3.md here (created).
    #[arg(long)]
    out: Option<PathBuf>,
}

/// The running servers given for the server-backed methods: one `--server-NAME URL` flag per
/// [`taco_eval::methods::Flies::Tuner`] entry of the method table, so a method added there gets
/// its flag too.
#[derive(Clone, Default)]
struct ServerUrls(BTreeMap<Method, String>);

impl clap::FromArgMatches for ServerUrls {
    fn from_arg_matches(m: &ArgMatches) -> Result<Self, clap::Error> {
        Self::from_arg_matches_mut(&mut m.clone())
    }

    fn from_arg_matches_mut(m: &mut ArgMatches) -> Result<Self, clap::Error> {
        let mut urls = Self::default();
        urls.update_from_arg_matches_mut(m)?;
        Ok(urls)
    }

    fn update_from_arg_matches(&mut self, m: &ArgMatches) -> Result<(), clap::Error> {
        self.update_from_arg_matches_mut(&mut m.clone())
    }

    fn update_from_arg_matches_mut(&mut self, m: &mut ArgMatches) -> Result<(), clap::Error> {
        for (method, _, flag) in Method::tuners() {
            if let Some(url) = m.remove_one::<String>(flag) {
                self.0.insert(method, url);
            }
        }
        Ok(())
    }
}

impl clap::Args for ServerUrls {
    fn augment_args(cmd: Command) -> Command {
        Method::tuners().fold(cmd, |cmd, (method, _, flag)| {
            cmd.arg(
                Arg::new(flag)
                    .long(flag)
                    .value_name(value_name(flag))
                    .value_parser(clap::value_parser!(String))
                    .action(ArgAction::Set)
                    .help(format!(
                        "Use this running server for {} instead of starting one",
                        method.title()
                    )),
            )
        })
    }

    fn augment_args_for_update(cmd: Command) -> Command {
        Self::augment_args(cmd)
    }
}

/// `SERVER_FULL` for `server-full` (what clap's derive would name the value). Leaked: clap
/// needs a `&'static str`, and the command is built once per run.
fn value_name(flag: &str) -> &'static str {
    Box::leak(flag.replace('-', "_").to_uppercase().into_boxed_str())
}

pub fn run(which: EvalCmd) -> Result<()> {
    match which {
        EvalCmd::Table2(a) => table2(a),
        EvalCmd::Adapt(a) => adapt(a),
        EvalCmd::Speeds(a) => speeds(a),
    }
}

fn table2(a: Table2Args) -> Result<()> {
    let Table2Args {
        trajectories,
        seed,
        sets,
        methods,
        servers: given,
        lockstep:
            LockstepArgs {
                models_dir,
                latency_ms,
                gain_loop,
                allow_remote,
            },
        out,
        oracle_static_evals,
        oracle_adaptive_evals,
        oracle_adaptive_latency_ms,
        envelope_pos_m,
        envelope_vel_m_s,
        airframe,
        plot_dir,
    } = a;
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
            latency_steps: latency_steps(oracle_adaptive_latency_ms)?,
            ..OracleConfig::adaptive_default(seed)
        },
        envelope: envelope_pos_m.zip(envelope_vel_m_s).map(|(p, v)| {
            taco_gain_loop::guard::Envelope {
                max_pos_err_m: p,
                max_vel_err_m_s: v,
            }
        }),
        airframe: airframe
            .map(|s| taco_core::Airframe::parse_spec(&s))
            .transpose()
            .map_err(|e| anyhow::anyhow!("--airframe: {}", e.msg))?
            .filter(|a| *a != taco_core::airframe::DEFAULT),
        plot_dir,
    };
    cfg.validate()?;
    let servers = serve_methods(
        &cfg.methods,
        &given.0,
        allow_remote,
        &models_dir,
        cfg.airframe.is_some(),
    )?;
    let table = run_table2(&cfg, &servers.urls, &progress_bar())?;
    drop(servers);
    println!(
        "Table II: {} trajectories per set, seed {}, replies applied {} ms after each request{}\n",
        cfg.trajectories,
        cfg.seed,
        cfg.latency_ms,
        cfg.airframe.map_or(String::new(), |a| format!(
            ", airframe {a:?} (thrust-to-weight {:.2})",
            a.thrust_to_weight()
        ))
    );
    print!("{}", table.markdown());
    println!("\nmean position error over the flight, m (crashes: error > 5 m, excluded)");
    println!("\nPaired: the same, over the trajectories no method crashed on\n");
    print!("{}", table.paired_markdown());
    print!("{}", table.timing_text());
    println!("total {:.1} s", table.wall_s);
    if let Some(dir) = out {
        std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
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
    Ok(())
}

fn adapt(a: AdaptArgs) -> Result<()> {
    let AdaptArgs {
        trajectories,
        seed,
        adapt_period_s,
        steps,
        server,
        lockstep:
            LockstepArgs {
                models_dir,
                latency_ms,
                gain_loop,
                allow_remote,
            },
        out,
    } = a;
    let cfg = AdaptEvalConfig {
        trajectories: trajectories as usize,
        seed,
        adapt_period_s,
        steps,
        latency_ms,
        scheduler: gain_loop.config()?,
    };
    cfg.validate()?;
    let full = serve_full(server.as_deref(), allow_remote, &models_dir)?;
    let report = run_adapt(&cfg, &full.url, &progress_bar())?;
    drop(full);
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
        report.write(&dir)?;
        println!("results -> {}", dir.display());
    }
    Ok(())
}

fn speeds(a: SpeedsArgs) -> Result<()> {
    let SpeedsArgs {
        seed,
        oracle_static_evals,
        server,
        lockstep:
            LockstepArgs {
                models_dir,
                latency_ms,
                gain_loop,
                allow_remote,
            },
        out,
    } = a;
    let cfg = SpeedsConfig {
        oracle: OracleConfig {
            max_evals: oracle_static_evals as usize,
            ..OracleConfig::static_default(seed)
        },
        latency_ms,
        scheduler: gain_loop.config()?,
    };
    cfg.validate()?;
    let full = serve_full(server.as_deref(), allow_remote, &models_dir)?;
    let pb = progress_bar();
    pb.set_message("Oracle (Static) per speed, then TACO flights");
    let r = run_speeds(&cfg, &full.url)?;
    pb.finish_and_clear();
    drop(full);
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
        std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
        write_json(&dir.join("results.json"), &r)?;
        std::fs::write(dir.join("table1.md"), r.table1_markdown())
            .with_context(|| format!("writing {}", dir.display()))?;
        std::fs::write(dir.join("table3.md"), r.table3_markdown())
            .with_context(|| format!("writing {}", dir.display()))?;
        println!("results -> {}", dir.display());
    }
    Ok(())
}

/// `--oracle-adaptive-latency-ms` in control steps: a whole number of them.
fn latency_steps(ms: u32) -> Result<u64> {
    let step_ms = (taco_core::layout::CONTROL_DT_S * 1e3).round() as u32;
    anyhow::ensure!(
        ms.is_multiple_of(step_ms),
        "--oracle-adaptive-latency-ms: must be a multiple of the {step_ms} ms control step, got {ms}"
    );
    Ok(u64::from(ms / step_ms))
}
