//! `taco-crazyflie`: flies a Crazyflie (by radio URI, or simulated with `--sim`) along a
//! trajectory with the geometric position loop and TACO gains from a taco-server.

use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use anyhow::{Context, Result, bail};
use clap::{Parser, ValueEnum};
use taco_core::BudgetRequest;
use taco_core::Gains;
use taco_gain_loop::grpc::check_target;
use taco_gain_loop::scheduler::SchedulerConfig;
use taco_gain_loop::stats::Summary;
use taco_sim::traj::{AnyTrajectory, Trajectory};

use taco_crazyflie::BridgeError;
use taco_crazyflie::bridge::{ServerSpec, fly_on_control_thread, gain_loop};
use taco_crazyflie::clock::{Clock, VirtualClock, WallClock};
use taco_crazyflie::crazyflie::{CrazyflieConfig, CrazyflieVehicle, validate_uri};
use taco_crazyflie::mission::{
    AttitudeGains, Mission, MissionConfig, MissionReport, Outcome, PoseSlot,
};
use taco_crazyflie::safety::TrajectoryError;
use taco_crazyflie::sim_vehicle::{LinkFault, SimLinkConfig, SimVehicle, SimVehicleConfig};
use taco_crazyflie::sitl::{SitlConfig, SitlTelemetry, build, start_connected};
use taco_crazyflie::trajectory::{ShapeSpec, from_csv};
use taco_crazyflie::vehicle::Vehicle;

#[derive(Parser, Debug)]
#[command(
    name = "taco-crazyflie",
    about = "Fly a Crazyflie with the geometric position loop and TACO gains",
    long_about = "Fly a Crazyflie 2.x (radio URI, or --sim) along a uav_trajectories CSV or a generated \
                  figure-8/circle: arm, take off to the start, track, land. The position loop runs here \
                  at 100 Hz and sends roll/pitch/yaw-rate/thrust setpoints; the onboard PID controller \
                  flies the attitude. With --server, the gains are re-tuned every 0.5 s by TACO.\n\n\
                  Ctrl-C is an EMERGENCY STOP (motors off at once).",
    group(clap::ArgGroup::new("vehicle").required(true).args(["uri", "sim", "sitl"])),
    group(clap::ArgGroup::new("reference").required(true).args(["trajectory", "figure8", "circle"]))
)]
struct Cli {
    /// Crazyflie URI, e.g. radio://0/80/2M/E7E7E7E7E7.
    #[arg(long)]
    uri: Option<String>,
    /// Fly the simulated Crazyflie instead of a radio.
    #[arg(long)]
    sim: bool,
    /// Software in the loop: the real Crazyflie firmware on the simulator's physics, over
    /// crazyflie-lib. PATH is its `cf2` binary, or the firmware's SITL source tree (copied to
    /// a temporary folder, patched and built there first; needs cmake, make, gcc, python).
    #[arg(long, value_name = "PATH")]
    sitl: Option<PathBuf>,
    /// --sitl: where the firmware's own output goes (default: a file in the temp folder).
    #[arg(long, value_name = "FILE")]
    sitl_log: Option<PathBuf>,
    /// taco-server URL (http://HOST:50051); without it the gains stay at --gains. Several
    /// replicas: comma-separated or the flag repeated (balanced, failed over).
    #[arg(long, value_delimiter = ',')]
    server: Vec<String>,
    /// Allow a non-loopback server.
    #[arg(long)]
    allow_remote: bool,
    /// PEM root certificate(s) of the server's TLS certificate (--server URLs then https://).
    #[arg(long, env = "TACO_TLS_CA")]
    tls_ca: Option<PathBuf>,
    /// File whose first line is the server's bearer token (its --auth-token-file).
    #[arg(long, env = "TACO_TOKEN_FILE")]
    token_file: Option<PathBuf>,
    /// uav_trajectories / Crazyswarm CSV (8 pieces of degree-7 polynomials per row).
    #[arg(long)]
    trajectory: Option<PathBuf>,
    /// Added to every position of --trajectory, m: X,Y,Z.
    #[arg(long, value_parser = parse_vec3, default_value = "0,0,0", allow_hyphen_values = true)]
    offset_m: [f64; 3],
    /// Stretches --trajectory in time (Crazyswarm's timescale: 2 flies it half as fast).
    #[arg(long, default_value_t = 1.0)]
    time_scale: f64,
    /// Generated figure-8 (minimum snap, rest to rest).
    #[arg(long)]
    figure8: bool,
    /// Generated circle (minimum snap, rest to rest).
    #[arg(long)]
    circle: bool,
    /// Centre of a generated shape, m: X,Y,Z.
    #[arg(long, value_parser = parse_vec3, default_value = "0,0,1", allow_hyphen_values = true)]
    center_m: [f64; 3],
    /// Half-width (figure-8) or radius (circle), m.
    #[arg(long, default_value_t = 0.5)]
    size_m: f64,
    /// Average speed of a generated shape, m/s.
    #[arg(long, default_value_t = 0.5)]
    speed_m_s: f64,
    #[arg(long, default_value_t = 1)]
    loops: u32,
    /// Vehicle mass, kg (real vehicle; the simulated one is RotorPy's 0.030 kg).
    #[arg(long, default_value_t = 0.03)]
    mass_kg: f64,
    /// The airframe the server tunes for (issue 16): a preset, optionally with a payload in kg
    /// (`crazyflie+0.012`, `crazyflie-brushless`). Needs a server hosting a model that serves
    /// it (GetModelInfo airframes); default: the Crazyflie 2.0.
    #[arg(long)]
    airframe: Option<String>,
    /// Initial (and fallback) gains: kp_x,kp_y,kp_z,kv_x,kv_y,kv_z,k_r,k_omega.
    #[arg(long)]
    gains: Option<Gains>,
    /// What the tuned kR, kOmega do on the vehicle.
    #[arg(long, value_enum, default_value_t = AttitudeMode::Off)]
    attitude_gains: AttitudeMode,
    /// Geofence corners, m: X,Y,Z.
    #[arg(long, value_parser = parse_vec3, default_value = "-2,-2,-0.1", allow_hyphen_values = true)]
    fence_min_m: [f64; 3],
    #[arg(long, value_parser = parse_vec3, default_value = "2,2,2", allow_hyphen_values = true)]
    fence_max_m: [f64; 3],
    /// Actual tilt above which the motors are cut, degrees.
    #[arg(long, default_value_t = 60.0)]
    max_tilt_deg: f64,
    /// A state estimate older than this starts a blind descent, ms.
    #[arg(long, default_value_t = 200.0)]
    stale_ms: f64,
    /// Forward external poses from UDP datagrams on this address (see README).
    #[arg(long)]
    extpose_udp: Option<SocketAddr>,
    /// Write the flight report as JSON.
    #[arg(long)]
    json: Option<PathBuf>,
    /// Gain request deadline, ms (default: the 500 ms replanning period).
    #[arg(long)]
    deadline_ms: Option<f64>,
    /// Consecutive misses before the nominal gains.
    #[arg(long, default_value_t = 2)]
    max_misses: u32,
    #[arg(long, default_value_t = 4.0)]
    backoff_max_s: f64,
    /// Search budget per request (unset: the server's defaults).
    #[arg(long)]
    uniform_samples: Option<usize>,
    #[arg(long)]
    perturbations: Option<usize>,
    #[arg(long)]
    iterations: Option<usize>,
    /// --sim: one-way link latency, ms.
    #[arg(long, default_value_t = 5.0)]
    sim_latency_ms: f64,
    /// --sim: packet loss probability per packet, both directions.
    #[arg(long, default_value_t = 0.01)]
    sim_loss: f64,
    /// --sim, --sitl: cut the link at this time after start, s.
    #[arg(long)]
    sim_cut_at_s: Option<f64>,
    /// --sim, --sitl: what --sim-cut-at-s cuts.
    #[arg(long, value_enum, default_value_t = CutKind::Total)]
    sim_cut: CutKind,
    /// --sim: run faster than real time (virtual clock; the gain loop in lockstep).
    #[arg(long)]
    sim_fast: bool,
}

#[derive(Debug, Clone, Copy, ValueEnum)]
enum AttitudeMode {
    /// kR, kOmega are not applied (the firmware keeps its PID gains).
    Off,
    /// Map them onto the firmware's roll/pitch PID gains (parameter writes).
    MapToPid,
}

#[derive(Debug, Clone, Copy, ValueEnum)]
enum CutKind {
    Telemetry,
    Total,
}

fn parse_vec3(s: &str) -> Result<[f64; 3], String> {
    taco_core::error::parse_xyz("X,Y,Z", s).map_err(|e| e.msg)
}

fn main() {
    let cli = Cli::parse();
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| "taco_crazyflie=info,taco_gain_loop=warn".into()),
        )
        .with_writer(std::io::stderr)
        .init();
    match real_main(cli) {
        Ok(code) => std::process::exit(code),
        Err(e) => {
            eprintln!("error: {e:#}");
            std::process::exit(1);
        }
    }
}

fn trajectory(cli: &Cli) -> Result<AnyTrajectory> {
    if let Some(p) = &cli.trajectory {
        return from_csv(p, cli.offset_m, cli.time_scale)
            .with_context(|| format!("trajectory {}", p.display()));
    }
    let spec = ShapeSpec {
        center_world_m: cli.center_m,
        size_m: cli.size_m,
        speed_m_s: cli.speed_m_s,
        loops: cli.loops,
    };
    Ok(if cli.figure8 {
        spec.figure8()
    } else {
        spec.circle()
    }?)
}

fn scheduler_config(cli: &Cli) -> Result<SchedulerConfig> {
    let d = SchedulerConfig::default();
    let c = SchedulerConfig {
        deadline_s: cli.deadline_ms.map_or(d.replan_period_s, |ms| ms / 1e3),
        max_misses: cli.max_misses,
        backoff_initial_s: d.backoff_initial_s.min(cli.backoff_max_s),
        backoff_max_s: cli.backoff_max_s,
        ..d
    };
    c.validate()?;
    Ok(c)
}

fn budget(cli: &Cli) -> Option<BudgetRequest> {
    BudgetRequest {
        uniform_samples: cli.uniform_samples,
        perturbations: cli.perturbations,
        iterations: cli.iterations,
        perturbation_std: None,
        ..BudgetRequest::default()
    }
    .overrides()
}

fn mission_config(cli: &Cli, mass_kg: f64) -> Result<MissionConfig> {
    let mut m = MissionConfig::new(mass_kg);
    m.airframe = cli
        .airframe
        .as_deref()
        .map(taco_core::Airframe::parse_spec)
        .transpose()
        .map_err(|e| anyhow::anyhow!("--airframe: {}", e.msg))?;
    m.safety.fence_min_m = cli.fence_min_m;
    m.safety.fence_max_m = cli.fence_max_m;
    if !(cli.max_tilt_deg > 10.0 && cli.max_tilt_deg <= 90.0) {
        bail!(
            "--max-tilt-deg must be in (10, 90], got {}",
            cli.max_tilt_deg
        );
    }
    m.safety.max_tilt_rad = cli.max_tilt_deg.to_radians();
    if !(cli.stale_ms >= 20.0 && cli.stale_ms <= 1000.0) {
        bail!("--stale-ms must be in 20 ..= 1000 ms, got {}", cli.stale_ms);
    }
    m.safety.stale_state_s = cli.stale_ms / 1e3;
    if let Some(g) = cli.gains {
        m.initial_gains = g;
    }
    m.attitude_gains = match cli.attitude_gains {
        AttitudeMode::Off => AttitudeGains::Off,
        AttitudeMode::MapToPid => AttitudeGains::MapToPid,
    };
    Ok(m)
}

fn real_main(cli: Cli) -> Result<i32> {
    // Validate everything before touching a radio or a server.
    if let Some(uri) = &cli.uri {
        validate_uri(uri)?;
    }
    for url in &cli.server {
        check_target(url, cli.allow_remote)?;
    }
    let security = taco_gain_loop::grpc::ClientSecurity::from_files(
        cli.tls_ca.as_deref(),
        cli.token_file.as_deref(),
    )?;
    let sched = scheduler_config(&cli)?;
    let traj = Arc::new(trajectory(&cli)?);
    let mass = if cli.sim || cli.sitl.is_some() {
        0.03
    } else {
        cli.mass_kg
    };
    let mcfg = mission_config(&cli, mass)?;
    let mission = Mission::new(mcfg, traj.clone()).map_err(|e| {
        let too_fast = matches!(
            e,
            BridgeError::TrajectoryRefused(
                TrajectoryError::TooSteep { .. } | TrajectoryError::TooMuchThrust { .. }
            )
        );
        if cli.trajectory.is_some() && too_fast {
            anyhow::anyhow!("{e} (fly it slower with --time-scale, e.g. 1.5)")
        } else {
            e.into()
        }
    })?;
    if cli.sitl.is_some() && cli.sim_fast {
        bail!("--sim-fast cannot be used with --sitl: the firmware runs on the wall clock");
    }
    if let Some(t) = cli.sim_cut_at_s
        && !(t.is_finite() && t >= 0.0)
    {
        bail!("--sim-cut-at-s must be >= 0, got {t}");
    }
    if cli.sim {
        if !(cli.sim_latency_ms >= 0.0 && cli.sim_latency_ms <= 200.0) {
            bail!(
                "--sim-latency-ms must be in 0 ..= 200, got {}",
                cli.sim_latency_ms
            );
        }
        if !(0.0..=0.5).contains(&cli.sim_loss) {
            bail!("--sim-loss must be in 0 ..= 0.5, got {}", cli.sim_loss);
        }
    }
    let sitl_bin = match &cli.sitl {
        Some(p) => Some(sitl_binary(p)?),
        None => None,
    };
    println!(
        "trajectory: {:.2} s; vehicle: {}; gains: {}",
        traj.duration_s().unwrap_or(0.0),
        match (&cli.uri, &sitl_bin) {
            (Some(u), _) => u.clone(),
            (None, Some(b)) => format!("the Crazyflie firmware in the loop ({})", b.display()),
            (None, None) => "simulated Crazyflie".into(),
        },
        if cli.server.is_empty() {
            "fixed (no --server)".to_string()
        } else {
            format!("TACO from {} every 0.5 s", cli.server.join(", "))
        }
    );

    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .context("starting the tokio runtime")?;
    let interrupt = Arc::new(AtomicBool::new(false));
    {
        let i = interrupt.clone();
        rt.spawn(async move {
            if tokio::signal::ctrl_c().await.is_ok() {
                eprintln!("Ctrl-C: EMERGENCY STOP");
                i.store(true, Ordering::Release);
            }
        });
    }
    let poses = match cli.extpose_udp {
        Some(addr) => {
            let slot = PoseSlot::default();
            rt.block_on(taco_crazyflie::extpose::listen(addr, slot.clone()))
                .with_context(|| format!("binding --extpose-udp {addr}"))?;
            Some(slot)
        }
        None => None,
    };
    let initial = mission.config().initial_gains;
    let make_loop = |clock: &dyn Clock| -> Result<_> {
        (!cli.server.is_empty())
            .then(|| {
                gain_loop(
                    &ServerSpec {
                        urls: cli.server.clone(),
                        security: security.clone(),
                        budget: budget(&cli),
                    },
                    &sched,
                    rt.handle(),
                    clock,
                    "cf",
                    initial,
                )
            })
            .transpose()
            .context("starting the gain loop")
    };

    let report = if let Some(uri) = &cli.uri {
        let cfg = CrazyflieConfig {
            uri: uri.clone(),
            mass_kg: cli.mass_kg,
            log_period_ms: 10,
            connect_timeout: Duration::from_secs(10),
        };
        let vehicle = rt.block_on(CrazyflieVehicle::connect(&cfg))?;
        // The real vehicle always flies on the wall clock (gain loop in real time).
        let clock = WallClock::new();
        let gl = make_loop(&clock)?;
        let (report, vehicle) =
            fly_on_control_thread(vehicle, clock, mission, gl, interrupt, poses);
        rt.block_on(vehicle.shutdown(Duration::from_secs(1)));
        report
    } else if let Some(bin) = &sitl_bin {
        let log = cli.sitl_log.clone().unwrap_or_else(|| {
            std::env::temp_dir().join(format!("taco-cf2-sitl-{}.log", std::process::id()))
        });
        let cfg = CrazyflieConfig {
            uri: "sitl".into(),
            mass_kg: mass,
            log_period_ms: 10,
            connect_timeout: Duration::from_secs(5),
        };
        let (sitl, vehicle) = start_connected(
            &SitlConfig::new(bin.clone(), log.clone()),
            &cfg,
            rt.handle(),
        )?;
        println!(
            "SITL: firmware pid {}, simulator port {}, firmware output {} (started in {} attempt(s))",
            sitl.firmware_pid(),
            sitl.port(),
            log.display(),
            sitl.start_attempts()
        );
        let clock = WallClock::new();
        let gl = make_loop(&clock)?;
        if let Some(at) = cli.sim_cut_at_s {
            let fault = match cli.sim_cut {
                CutKind::Telemetry => LinkFault::Telemetry,
                CutKind::Total => LinkFault::Total,
            };
            let sw = sitl.link_switch();
            std::thread::spawn(move || {
                std::thread::sleep(Duration::from_secs_f64(at));
                eprintln!("SITL link: {fault:?} cut");
                sw.set(fault);
            });
        }
        let (report, vehicle) =
            fly_on_control_thread(vehicle, clock, mission, gl, interrupt, poses);
        rt.block_on(vehicle.shutdown(Duration::from_secs(1)));
        // Let the physics run on until the vehicle is at rest (or the watchdog has acted).
        std::thread::sleep(Duration::from_millis(2500));
        print_sitl(&sitl.telemetry());
        report
    } else {
        let link = SimLinkConfig {
            uplink_latency_s: cli.sim_latency_ms / 1e3,
            downlink_latency_s: cli.sim_latency_ms / 1e3,
            uplink_loss: cli.sim_loss,
            downlink_loss: cli.sim_loss,
            ..Default::default()
        };
        let cfg = SimVehicleConfig {
            link,
            ..Default::default()
        };
        if cli.sim_fast {
            let clock = VirtualClock::new();
            let v = SimVehicle::new(cfg, clock.clone())?;
            sim_flight(v, clock, mission, make_loop, interrupt, poses, &cli)?
        } else {
            let clock = Arc::new(WallClock::new());
            let v = SimVehicle::new(cfg, clock.clone())?;
            sim_flight(v, clock, mission, make_loop, interrupt, poses, &cli)?
        }
    };
    print_report(&report);
    if let Some(p) = &cli.json {
        std::fs::write(p, serde_json::to_string_pretty(&report.to_json())?)
            .with_context(|| format!("writing {}", p.display()))?;
    }
    Ok(match report.outcome {
        Outcome::Completed => 0,
        _ => 3,
    })
}

#[allow(clippy::too_many_arguments)]
fn sim_flight<C: Clock + Clone + 'static>(
    v: SimVehicle<C>,
    clock: C,
    mission: Mission,
    make_loop: impl Fn(
        &dyn Clock,
    ) -> Result<
        Option<taco_gain_loop::gain_loop::GainLoop<taco_gain_loop::replicas::ReplicaSet>>,
    >,
    interrupt: Arc<AtomicBool>,
    poses: Option<PoseSlot>,
    cli: &Cli,
) -> Result<MissionReport> {
    let gl = make_loop(&clock)?;
    let tel = v.telemetry();
    if let Some(at) = cli.sim_cut_at_s {
        let (sw, c) = (v.link_switch(), clock.clone());
        let fault = match cli.sim_cut {
            CutKind::Telemetry => LinkFault::Telemetry,
            CutKind::Total => LinkFault::Total,
        };
        let t0 = c.now_s();
        std::thread::spawn(move || {
            while c.now_s() < t0 + at {
                std::thread::sleep(Duration::from_millis(1));
            }
            eprintln!("simulated link: {fault:?} cut");
            sw.set(fault);
        });
    }
    let (report, mut v) = fly_on_control_thread(v, clock.clone(), mission, gl, interrupt, poses);
    // Let the simulation run on until the vehicle is at rest.
    clock.sleep_until(clock.now_s() + 2.5);
    let _ = v.latest_state();
    let t = tel.lock().expect("telemetry").clone();
    println!(
        "simulated vehicle: max altitude {:.2} m, max tilt {:.1}°, touchdown {:.2} m/s, {}",
        t.max_altitude_m,
        t.max_tilt_rad.to_degrees(),
        t.max_touchdown_speed_m_s,
        if t.crashed { "CRASHED" } else { "no crash" }
    );
    Ok(report)
}

/// The `cf2` binary for `--sitl PATH`: PATH itself, or built from the source tree PATH.
fn sitl_binary(path: &Path) -> Result<PathBuf> {
    if path.is_file() {
        return Ok(path.to_path_buf());
    }
    if !path.is_dir() {
        bail!(
            "--sitl {}: neither the cf2 binary nor the firmware's source tree",
            path.display()
        );
    }
    let work = std::env::temp_dir().join(format!("taco-cf2-build-{}", std::process::id()));
    eprintln!(
        "building the firmware (SITL) from {} in {} ...",
        path.display(),
        work.display()
    );
    let bin =
        build::build_cf2(path, &work, 2).with_context(|| format!("--sitl {}", path.display()))?;
    eprintln!("built {} (pass it to --sitl next time)", bin.display());
    Ok(bin)
}

fn print_sitl(t: &SitlTelemetry) {
    let at = |v: Option<f64>| v.map_or("-".to_string(), |s| format!("{s:.2} s"));
    println!(
        "SITL: max altitude {:.2} m, max tilt {:.1}°, touchdown {:.2} m/s, {}, motors {}, last motors off at {}, link cut at {}, lost at {}",
        t.max_altitude_m,
        t.max_tilt_rad.to_degrees(),
        t.max_touchdown_speed_m_s,
        if t.crashed { "CRASHED" } else { "no crash" },
        if t.motors_on { "ON" } else { "off" },
        at(t.motors_off_at_s),
        at(t.link_cut_at_s),
        at(t.link_lost_at_s),
    );
    println!(
        "SITL: {} IMU and {} pose packets, {} motor packets (lockstep: {} late answers waited for, {} timeouts, simulation {:.2} ms behind the wall clock on average, at most {:.1} ms); CRTP {} up, {} down, {} lost to the cut; supervisor: {} arming requests dropped, {} emergency stops translated; {} late physics steps (max lag {:.1} ms); {}",
        t.imu_sent,
        t.poses_sent,
        t.motor_packets,
        t.late_replies,
        t.reply_timeouts,
        t.mean_behind_ms,
        t.max_behind_ms,
        t.to_firmware,
        t.to_client,
        t.lost_to_cut,
        t.arm_requests,
        t.emergency_stops,
        t.late_steps,
        t.max_lag_ms,
        match &t.realtime_refused {
            None if t.realtime => "firmware and physics real-time (SCHED_RR)".to_string(),
            None => "normal priority".to_string(),
            Some(e) => format!("normal priority (real-time refused: {e})"),
        }
    );
}

fn print_report(r: &MissionReport) {
    println!(
        "outcome: {}{}",
        r.outcome.name(),
        if r.outcome.reason().is_empty() {
            String::new()
        } else {
            format!(" ({})", r.outcome.reason())
        }
    );
    if let Some(e) = r.tracking_error {
        println!(
            "tracking error (trajectory leg): mean {:.4} m, rms {:.4} m, max {:.4} m",
            e.mean_m, e.rms_m, e.max_m
        );
    }
    if let Some(s) = r.loop_stats {
        let mut t = format!(
            "gain loop: requests {}, applied {}, misses {} (late {}, unreachable {}, rejected {}, skipped {}), fallbacks to nominal {}",
            s.requests,
            s.replies,
            s.misses(),
            s.late,
            s.unreachable,
            s.rejected,
            s.skipped,
            s.fallbacks
        );
        if let Some(l) = Summary::of(&r.latencies_ms) {
            t += &format!(", latency p50 {:.2} ms, max {:.2} ms", l.p50, l.max);
        }
        println!("{t}");
    }
    println!(
        "final gains: {:?} (kR, kOmega not applied unless --attitude-gains map-to-pid)",
        r.final_gains.to_array()
    );
    println!(
        "control loop: {} steps in {:.2} s, {} late, longest step {:.2} ms",
        r.ticks, r.duration_s, r.overruns, r.max_step_ms
    );
}
