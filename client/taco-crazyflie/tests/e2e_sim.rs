//! The full bridge (mission, position loop, safety, the shared gain loop over gRPC) flying the
//! simulated Crazyflie in real time against a real `taco-server` on 127.0.0.1 with the
//! shipped model: a trajectory with TACO gains, link faults, and the server killed
//! mid-flight.
//!
//! The server binary is the one next to this package's `taco-crazyflie` (build it first with
//! `cargo build --release -p taco-server`, same profile) or `$TACO_SERVER_BIN`; ONNX Runtime
//! comes from `$ORT_DYLIB_PATH`.

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::AtomicBool;
use std::time::{Duration, Instant};

use taco_core::BudgetRequest;
use taco_core::Gains;
use taco_crazyflie::bridge::{ServerSpec, fly_on_control_thread, gain_loop};
use taco_crazyflie::clock::{VirtualClock, WallClock};
use taco_crazyflie::mission::{Mission, MissionConfig, MissionReport, Outcome, run};
use taco_crazyflie::sim_vehicle::{
    LinkFault, LinkSwitch, SimLinkConfig, SimTelemetry, SimVehicle, SimVehicleConfig,
};
use taco_crazyflie::trajectory::{ShapeSpec, from_csv};
use taco_crazyflie::vehicle::Vehicle;
use taco_e2e::{Server, workspace_root};
use taco_gain_loop::replicas::ReplicaSet;
use taco_gain_loop::scheduler::{GainSource, SchedulerConfig};
use taco_sim::traj::AnyTrajectory;

fn server_bin() -> PathBuf {
    taco_e2e::server_bin(Path::new(env!("CARGO_BIN_EXE_taco-crazyflie")))
}

fn start_server() -> Server {
    Server::start(
        &server_bin(),
        &workspace_root().join("models/full.json"),
        &[],
    )
}

/// A small search budget: keeps the round trip short on a loaded test machine.
fn budget() -> Option<BudgetRequest> {
    Some(BudgetRequest {
        uniform_samples: Some(64),
        perturbations: Some(32),
        iterations: Some(1),
        perturbation_std: None,
        ..BudgetRequest::default()
    })
}

/// figure8.csv at 1/1.5 of its speed: its native peaks (2.1 m/s, 37° of tilt) are beyond the
/// bridge's reference limit (25°).
fn figure8() -> AnyTrajectory {
    from_csv(
        &workspace_root().join("sim/data/figure8.csv"),
        [0.0; 3],
        1.5,
    )
    .unwrap()
}

fn circle() -> AnyTrajectory {
    ShapeSpec {
        center_world_m: [0.0, 0.0, 1.0],
        size_m: 0.4,
        speed_m_s: 0.5,
        loops: 1,
    }
    .circle()
    .unwrap()
}

/// Quicker take-off and landing than the defaults, to keep the tests short.
fn mission(traj: AnyTrajectory) -> Mission {
    let mut c = MissionConfig::new(0.03);
    c.plan.takeoff_speed_m_s = 1.0;
    c.plan.land_speed_m_s = 0.5;
    c.plan.hold_start_s = 0.5;
    Mission::new(c, Arc::new(traj)).unwrap()
}

/// The circle's trajectory leg starts this long after the flight starts (arming 0.5 s,
/// take-off 1.875 s to 1 m, 1 s across to the circle's start, hold 0.5 s).
const TRACK_START_S: f64 = 3.9;

/// Something to do to the running flight at a wall time after its start.
type Action = (f64, Box<dyn FnOnce(&LinkSwitch) + Send>);

struct Flight {
    report: MissionReport,
    sim: SimTelemetry,
    wall_s: f64,
}

/// Flies `traj` in real time with gains from `url` (if any); `at` runs actions at wall times
/// after the start (link faults, killing the server).
fn fly(url: Option<&str>, traj: AnyTrajectory, sched: SchedulerConfig, at: Vec<Action>) -> Flight {
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(1)
        .enable_all()
        .build()
        .unwrap();
    let clock = Arc::new(WallClock::new());
    let v = SimVehicle::new(
        SimVehicleConfig {
            link: SimLinkConfig::default(),
            ..Default::default()
        },
        clock.clone(),
    )
    .unwrap();
    let (tel, sw) = (v.telemetry(), v.link_switch());
    let m = mission(traj);
    let gl = url.map(|u| {
        gain_loop(
            &ServerSpec {
                urls: vec![u.to_string()],
                budget: budget(),
                ..Default::default()
            },
            &sched,
            rt.handle(),
            &*clock,
            "cf-sim",
            Gains::NOMINAL,
        )
        .unwrap()
    });
    let t0 = Instant::now();
    let timer = std::thread::spawn(move || {
        for (t, f) in at {
            if let Some(d) = Duration::from_secs_f64(t).checked_sub(t0.elapsed()) {
                std::thread::sleep(d);
            }
            f(&sw);
        }
    });
    let (report, mut v) = fly_on_control_thread(
        v,
        clock.clone(),
        m,
        gl,
        Arc::new(AtomicBool::new(false)),
        None,
    );
    let wall_s = t0.elapsed().as_secs_f64();
    timer.join().unwrap();
    // Whatever is still in the air comes down.
    std::thread::sleep(Duration::from_millis(2500));
    let _ = v.latest_state();
    let sim = tel.lock().unwrap().clone();
    eprintln!(
        "outcome {:?}, {:.1} s, tracking {:?}, loop {:?}\nevents {:?}\nsim: max alt {:.2} m, max tilt {:.1}°, touchdown {:.2} m/s, crashed {}, supervisor {:?}",
        report.outcome,
        wall_s,
        report.tracking_error,
        report.loop_stats,
        report.events,
        sim.max_altitude_m,
        sim.max_tilt_rad.to_degrees(),
        sim.max_touchdown_speed_m_s,
        sim.crashed,
        sim.supervisor
    );
    Flight {
        report,
        sim,
        wall_s,
    }
}

fn landed_softly(f: &Flight) {
    assert!(!f.sim.crashed, "{:?}", f.sim);
    assert!(!f.sim.motors_on, "motors still on");
    assert!(f.sim.max_touchdown_speed_m_s < 1.0, "{:?}", f.sim);
    let s = f.sim.state.unwrap();
    assert!(s.pos_world_m[2].abs() < 1e-9, "not on the ground: {s:?}");
}

/// Issue #6's acceptance flight: figure8.csv through the bridge with TACO gains from a real
/// server, in real time, then a landing.
#[test]
fn flies_figure8_with_taco_gains_and_lands() {
    let server = start_server();
    let f = fly(
        Some(&server.url()),
        figure8(),
        SchedulerConfig::default(),
        vec![],
    );
    assert_eq!(f.report.outcome, Outcome::Completed);
    landed_softly(&f);
    assert!(f.sim.max_altitude_m > 0.95);
    let st = f.report.loop_stats.unwrap();
    // Tuned legs: 0.5 s hold + 8.67 s figure-8 + 0.5 s hold ≈ 19 requests.
    assert!(st.requests >= 17, "{st:?}");
    // A loaded machine may miss a deadline now and then, not most of them.
    assert!(st.replies >= st.requests - 3, "{st:?}");
    assert_eq!(st.fallbacks, 0, "{st:?}");
    let changes = &f.report.gain_changes;
    assert!(changes.len() >= 10);
    assert!(changes.iter().all(|c| c.source == GainSource::Tuned));
    assert_ne!(f.report.final_gains, Gains::NOMINAL);
    let e = f.report.tracking_error.unwrap();
    assert!(e.mean_m < 0.1 && e.max_m < 0.25, "{e:?}");
    // The same flight on the nominal gains (simulated time, no server) tracks worse.
    let nominal = {
        let clock = VirtualClock::new();
        let mut v = SimVehicle::new(SimVehicleConfig::default(), clock.clone()).unwrap();
        let never = AtomicBool::new(false);
        let r = run::<_, _, ReplicaSet>(&mut v, &clock, mission(figure8()), None, &never, None);
        assert_eq!(r.outcome, Outcome::Completed);
        r.tracking_error.unwrap().mean_m
    };
    eprintln!(
        "mean tracking error: TACO {:.4} m, nominal {nominal:.4} m",
        e.mean_m
    );
    assert!(
        e.mean_m < nominal,
        "TACO {} m vs nominal {nominal} m",
        e.mean_m
    );
    assert!(f.report.overruns <= 5, "{} late steps", f.report.overruns);
    assert!(f.sim.setpoints_received > 1000);
}

/// Telemetry lost mid-trajectory (commands still arrive): blind descent, motors off.
#[test]
fn telemetry_loss_mid_flight_descends_and_stops() {
    let server = start_server();
    let f = fly(
        Some(&server.url()),
        circle(),
        SchedulerConfig::default(),
        vec![(
            TRACK_START_S + 1.5,
            Box::new(|sw| sw.set(LinkFault::Telemetry)),
        )],
    );
    assert!(
        matches!(f.report.outcome, Outcome::BlindDescent { .. }),
        "{:?}",
        f.report.outcome
    );
    landed_softly(&f);
}

/// A 0.5 s total outage: blind until the state is back, then a controlled landing.
#[test]
fn short_link_outage_lands_under_control() {
    let server = start_server();
    let f = fly(
        Some(&server.url()),
        circle(),
        SchedulerConfig::default(),
        vec![
            (TRACK_START_S + 1.0, Box::new(|sw| sw.set(LinkFault::Total))),
            (TRACK_START_S + 1.5, Box::new(|sw| sw.set(LinkFault::None))),
        ],
    );
    assert!(
        matches!(f.report.outcome, Outcome::Landed { .. }),
        "{:?}",
        f.report.outcome
    );
    landed_softly(&f);
}

/// The link gone for good: the bridge gives up when the link times out and the firmware's
/// watchdog levels the vehicle after 0.5 s and stops the motors after 2 s.
#[test]
fn total_link_loss_stops_via_the_firmware_watchdog() {
    let server = start_server();
    let cut = TRACK_START_S + 1.0;
    let f = fly(
        Some(&server.url()),
        circle(),
        SchedulerConfig::default(),
        vec![(cut, Box::new(|sw| sw.set(LinkFault::Total)))],
    );
    assert!(
        matches!(f.report.outcome, Outcome::LinkLost { .. }),
        "{:?}",
        f.report.outcome
    );
    // The bridge returned about a link timeout after the cut.
    assert!(f.wall_s < cut + 2.0, "{}", f.wall_s);
    let lev = f.sim.watchdog_stabilized_at_s.expect("watchdog levelled");
    let off = f.sim.motors_off_at_s.expect("motors off");
    assert!(off - lev > 1.4 && off - lev < 1.6, "{lev} {off}");
    assert!(!f.sim.motors_on);
    assert_eq!(
        f.sim.supervisor,
        Some(taco_crazyflie::firmware::SupervisorState::WatchdogLocked)
    );
}

/// The server killed mid-flight: the flight goes on with the last good, then nominal gains,
/// and lands.
#[test]
fn server_killed_mid_flight_falls_back_and_lands() {
    let server = start_server();
    let url = server.url();
    let slot = std::sync::Mutex::new(Some(server));
    let kill: Box<dyn FnOnce(&LinkSwitch) + Send> = {
        let s = slot.lock().unwrap().take();
        Box::new(move |_| drop(s))
    };
    let sched = SchedulerConfig {
        backoff_max_s: 0.5,
        ..Default::default()
    };
    // figure8.csv starts above the take-off point: its trajectory leg starts at 2.9 s.
    let f = fly(Some(&url), figure8(), sched, vec![(2.9 + 1.5, kill)]);
    assert_eq!(f.report.outcome, Outcome::Completed);
    landed_softly(&f);
    let st = f.report.loop_stats.unwrap();
    assert!(st.replies >= 3, "tuned before the kill: {st:?}");
    assert!(st.unreachable + st.late >= 2, "{st:?}");
    assert!(st.fallbacks >= 1, "{st:?}");
    let sources: Vec<GainSource> = f.report.gain_changes.iter().map(|c| c.source).collect();
    assert_eq!(sources.last(), Some(&GainSource::Nominal), "{sources:?}");
    let e = f.report.tracking_error.unwrap();
    assert!(e.mean_m < 0.12 && e.max_m < 0.3, "{e:?}");
}

/// The command line on the figure-8 as uav_trajectories writes it (a trailing comma on every
/// line, header included, and CRLF): the simulated Crazyflie flies it exactly as the bundled
/// file, with the nominal gains and with TACO's (which track better).
#[test]
fn cli_flies_the_crazyswarm_file_as_distributed() {
    let bundled = workspace_root().join("sim/data/figure8.csv");
    let text = std::fs::read_to_string(&bundled).unwrap();
    let dir = std::env::temp_dir().join(format!("taco-cf-cli-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let trailing = dir.join("figure8_trailing.csv");
    std::fs::write(
        &trailing,
        text.lines()
            .map(|l| format!("{l},\r\n"))
            .collect::<String>(),
    )
    .unwrap();
    let run = |file: &Path, server: Option<&str>| {
        let mut cmd = std::process::Command::new(env!("CARGO_BIN_EXE_taco-crazyflie"));
        cmd.args(["--sim", "--sim-fast", "--time-scale", "1.5", "--trajectory"])
            .arg(file);
        if let Some(url) = server {
            cmd.args([
                "--server",
                url,
                "--uniform-samples",
                "64",
                "--perturbations",
                "32",
                "--iterations",
                "1",
            ]);
        }
        let o = cmd.output().unwrap();
        let stdout = String::from_utf8_lossy(&o.stdout).into_owned();
        assert!(
            o.status.success(),
            "{stdout}\n{}",
            String::from_utf8_lossy(&o.stderr)
        );
        stdout
    };
    let mean_error = |out: &str| -> f64 {
        let line = out
            .lines()
            .find(|l| l.contains("tracking error"))
            .unwrap_or_else(|| panic!("{out}"));
        let after = &line[line.find("mean ").unwrap_or_else(|| panic!("{line}")) + 5..];
        after
            .split_whitespace()
            .next()
            .unwrap()
            .trim_end_matches('m')
            .parse()
            .unwrap_or_else(|_| panic!("{line}"))
    };
    let nominal = run(&trailing, None);
    assert_eq!(
        mean_error(&nominal),
        mean_error(&run(&bundled, None)),
        "{nominal}"
    );
    let server = start_server();
    let taco = run(&trailing, Some(&server.url()));
    assert!(
        mean_error(&taco) < mean_error(&nominal),
        "TACO:\n{taco}\nnominal:\n{nominal}"
    );
}
