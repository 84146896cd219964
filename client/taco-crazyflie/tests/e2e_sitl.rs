//! The bridge against the real Crazyflie firmware, software in the loop (issue #17): the SITL
//! build of the vendored firmware (`../shared/vendor/crazyflie-firmware-sitl`, or
//! `$TACO_CF_FIRMWARE_DIR`), copied, patched and built once per run of this test binary
//! (`target/tmp/cf2-sitl`), flies on taco-sim's physics while the unchanged
//! `CrazyflieVehicle` talks to it through crazyflie-lib: the bundled figure-8 (×1.5) with
//! TACO gains from a real `taco-server` and with the nominal gains, the link cut for good
//! mid-trajectory, and the server killed mid-flight.
//!
//! Real time, on the wall clock (the firmware's FreeRTOS runs on it), so the flights run one
//! after the other in one test function. Without cmake, make, gcc or python, or without the
//! firmware tree, the test fails and says what is missing; it never skips.
//!
//! The server binary is the one next to this package's `taco-crazyflie` (build it first with
//! `cargo build --release -p taco-server`) or `$TACO_SERVER_BIN`; ONNX Runtime comes from
//! `$ORT_DYLIB_PATH`.

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::AtomicBool;
use std::time::{Duration, Instant};

use taco_core::BudgetRequest;
use taco_core::Gains;
use taco_crazyflie::bridge::{ServerSpec, fly_on_control_thread, gain_loop};
use taco_crazyflie::clock::WallClock;
use taco_crazyflie::crazyflie::CrazyflieConfig;
use taco_crazyflie::mission::{Mission, MissionConfig, MissionReport, Outcome};
use taco_crazyflie::plan::{LegKind, Plan};
use taco_crazyflie::sim_vehicle::{LinkFault, LinkSwitch};
use taco_crazyflie::sitl::{SitlConfig, SitlTelemetry, build, start_connected};
use taco_crazyflie::trajectory::from_csv;
use taco_e2e::{Server, workspace_root};
use taco_gain_loop::scheduler::{GainSource, SchedulerConfig};
use taco_sim::traj::{AnyTrajectory, Trajectory};

fn server_bin() -> PathBuf {
    taco_e2e::server_bin(Path::new(env!("CARGO_BIN_EXE_taco-crazyflie")))
}

/// The vendored firmware tree: `$TACO_CF_FIRMWARE_DIR` or `<repo>/../shared/vendor/…`.
fn firmware_dir() -> PathBuf {
    let dir = std::env::var_os("TACO_CF_FIRMWARE_DIR").map_or_else(
        || workspace_root().join("../shared/vendor/crazyflie-firmware-sitl"),
        PathBuf::from,
    );
    assert!(
        dir.join(build::PROTOCOL_HEADER).is_file(),
        "the Crazyflie firmware's SITL tree is not at {} (set TACO_CF_FIRMWARE_DIR)",
        dir.display()
    );
    dir
}

/// Builds `cf2` once (reused while the tree, its build info and the patches are the same).
fn cf2() -> PathBuf {
    let src = firmware_dir();
    build::check_tools().unwrap_or_else(|e| panic!("{e}"));
    let work = Path::new(env!("CARGO_TARGET_TMPDIR")).join("cf2-sitl");
    let bin = work.join("crazyflie-firmware/sitl_make/build/cf2");
    let stamp = format!(
        "{}\n{:?}\n{}",
        src.display(),
        build::PATCHES,
        std::fs::read_to_string(src.join("build_info.json")).unwrap_or_default()
    );
    let stamp_file = work.join("stamp");
    if bin.is_file() && std::fs::read_to_string(&stamp_file).ok().as_deref() == Some(&stamp) {
        eprintln!("cf2: reusing {}", bin.display());
        return bin;
    }
    let t0 = Instant::now();
    let _ = std::fs::remove_file(&stamp_file);
    let bin = build::build_cf2(&src, &work, 2).unwrap_or_else(|e| panic!("{e}"));
    std::fs::write(&stamp_file, stamp).unwrap();
    eprintln!("cf2: built in {:.1} s", t0.elapsed().as_secs_f64());
    bin
}

fn budget() -> Option<BudgetRequest> {
    Some(BudgetRequest {
        uniform_samples: Some(64),
        perturbations: Some(32),
        iterations: Some(1),
        perturbation_std: None,
        ..BudgetRequest::default()
    })
}

fn figure8() -> AnyTrajectory {
    from_csv(
        &workspace_root().join("sim/data/figure8.csv"),
        [0.0; 3],
        1.5,
    )
    .unwrap()
}

/// As tests/e2e_sim.rs: quicker take-off and landing than the defaults.
fn mission(traj: AnyTrajectory) -> Mission {
    let mut c = MissionConfig::new(0.03);
    c.plan.takeoff_speed_m_s = 1.0;
    c.plan.land_speed_m_s = 0.5;
    c.plan.hold_start_s = 0.5;
    Mission::new(c, Arc::new(traj)).unwrap()
}

/// figure8.csv's trajectory leg starts this long after the flight starts (as in e2e_sim).
const TRACK_START_S: f64 = 2.9;

type Action = (f64, Box<dyn FnOnce(&LinkSwitch) + Send>);

struct Flight {
    report: MissionReport,
    sitl: SitlTelemetry,
    /// The flight's start on the SITL's clock, s.
    start_s: f64,
    wall_s: f64,
}

fn fly(
    cf2: &Path,
    name: &str,
    url: Option<&str>,
    sched: SchedulerConfig,
    at: Vec<Action>,
) -> Flight {
    let log = Path::new(env!("CARGO_TARGET_TMPDIR")).join(format!("cf2-{name}.log"));
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(1)
        .enable_all()
        .build()
        .unwrap();
    let cfg = CrazyflieConfig {
        uri: "sitl".into(),
        mass_kg: 0.03,
        log_period_ms: 10,
        connect_timeout: Duration::from_secs(5),
    };
    let mut sitl_cfg = SitlConfig::new(cf2.to_path_buf(), log);
    // TACO_SITL_REALTIME=0: the firmware and the physics at normal priority (for comparison).
    sitl_cfg.realtime = std::env::var("TACO_SITL_REALTIME").as_deref() != Ok("0");
    let (sitl, v) = start_connected(&sitl_cfg, &cfg, rt.handle()).unwrap();
    let clock = WallClock::new();
    // The mission's times are seconds since the clock's creation.
    let start_s = sitl.now_s();
    let gl = url.map(|u| {
        gain_loop(
            &ServerSpec {
                urls: vec![u.to_string()],
                budget: budget(),
                ..Default::default()
            },
            &sched,
            rt.handle(),
            &clock,
            "cf-sitl",
            Gains::NOMINAL,
        )
        .unwrap()
    });
    let sw = sitl.link_switch();
    let t0 = Instant::now();
    let timer = std::thread::spawn(move || {
        for (t, f) in at {
            if let Some(d) = Duration::from_secs_f64(t).checked_sub(t0.elapsed()) {
                std::thread::sleep(d);
            }
            f(&sw);
        }
    });
    let (report, v) = fly_on_control_thread(
        v,
        clock,
        mission(figure8()),
        gl,
        Arc::new(AtomicBool::new(false)),
        None,
    );
    let wall_s = t0.elapsed().as_secs_f64();
    timer.join().unwrap();
    rt.block_on(v.shutdown(Duration::from_secs(1)));
    // Whatever is still in the air comes down (or the firmware's watchdog acts).
    std::thread::sleep(Duration::from_millis(2500));
    let t = sitl.telemetry();
    if !t.realtime {
        eprintln!(
            "[{name}] WARNING: the firmware and the physics ran at normal priority ({}): on a loaded machine the flights lose their real-time timing (bridge README, SITL section)",
            t.realtime_refused
                .as_deref()
                .unwrap_or("TACO_SITL_REALTIME=0")
        );
    }
    eprintln!(
        "[{name}] outcome {:?}, {wall_s:.1} s, tracking {:?}, loop {:?}\nevents {:?}\nSITL (started in {} attempt(s), real-time {}{}): max alt {:.2} m, max tilt {:.1}°, touchdown {:.2} m/s, crashed {}, motors off at {:?}, cut at {:?}, lost at {:?}, arming requests {}, {} late physics steps (max lag {:.1} ms), lockstep: {} of {} answers late, {} timeouts, {:.2} ms behind on average, at most {:.1} ms, late control steps {}, load {}",
        report.outcome,
        report.tracking_error,
        report.loop_stats,
        report.events,
        sitl.start_attempts(),
        t.realtime,
        t.realtime_refused
            .as_ref()
            .map_or(String::new(), |e| format!(" (refused: {e})")),
        t.max_altitude_m,
        t.max_tilt_rad.to_degrees(),
        t.max_touchdown_speed_m_s,
        t.crashed,
        t.motors_off_at_s,
        t.link_cut_at_s,
        t.link_lost_at_s,
        t.arm_requests,
        t.late_steps,
        t.max_lag_ms,
        t.late_replies,
        t.imu_sent,
        t.reply_timeouts,
        t.mean_behind_ms,
        t.max_behind_ms,
        report.overruns,
        load_average(),
    );
    Flight {
        report,
        sitl: t,
        start_s,
        wall_s,
    }
}

/// The 1-, 5- and 15-minute load averages (`/proc/loadavg`), for the log.
fn load_average() -> String {
    std::fs::read_to_string("/proc/loadavg")
        .map(|l| l.split_whitespace().take(3).collect::<Vec<_>>().join(" "))
        .unwrap_or_else(|_| "?".into())
}

/// The trajectory leg on the SITL's clock, s, and the reference.
fn track_leg(f: &Flight) -> (f64, f64, Arc<AnyTrajectory>) {
    let traj = Arc::new(figure8());
    let m = mission(figure8());
    let plan = Plan::flight([0.0; 3], traj.clone(), &m.config().plan);
    let take_off_s = f
        .report
        .events
        .iter()
        .find(|(_, e)| e.starts_with("take-off"))
        .expect("take-off event")
        .0;
    let legs = plan.legs();
    let track = legs.iter().position(|l| l.kind == LegKind::Track).unwrap();
    let t_track = f.start_s + take_off_s + legs[..track].iter().map(|l| l.duration_s).sum::<f64>();
    (t_track, t_track + legs[track].duration_s, traj)
}

/// The true tracking error (mean, max) over the trajectory leg, m: the physics' positions
/// (every 10 ms) against the reference, where the report's error is the firmware's estimate
/// against it.
fn true_tracking_error(f: &Flight) -> (f64, f64) {
    let (t_track, t_end, traj) = track_leg(f);
    let errs: Vec<f64> = f
        .sitl
        .trace
        .iter()
        .filter(|p| p.t_s >= t_track && p.t_s <= t_end)
        .map(|p| {
            let r = traj.eval(p.t_s - t_track).pos_world_m;
            (0..3)
                .map(|i| (p.pos_world_m[i] - r[i]).powi(2))
                .sum::<f64>()
                .sqrt()
        })
        .collect();
    assert!(errs.len() > 500, "{} samples", errs.len());
    let mean = errs.iter().sum::<f64>() / errs.len() as f64;
    (mean, errs.iter().copied().fold(0.0, f64::max))
}

/// The share of the trajectory leg's samples (every 10 ms) with a motor at full PWM. The
/// rate loop's 50 Hz limit cycle (bridge README, SITL section) put 2–15 % there; a quiet
/// loop none on this figure-8 (its thrust peaks near 45 000).
fn saturated_share(f: &Flight) -> f64 {
    let (t0, t1, _) = track_leg(f);
    let on_leg: Vec<_> = f
        .sitl
        .trace
        .iter()
        .filter(|p| p.t_s >= t0 && p.t_s <= t1)
        .collect();
    on_leg.iter().filter(|p| p.max_pwm == u16::MAX).count() as f64 / on_leg.len().max(1) as f64
}

fn landed_softly(f: &Flight) {
    let t = &f.sitl;
    assert!(!t.crashed, "{t:?}");
    assert!(!t.motors_on, "motors still on");
    assert!(t.max_touchdown_speed_m_s < 1.0, "{t:?}");
    let s = t.state.unwrap();
    assert!(s.pos_world_m[2].abs() < 1e-9, "not on the ground: {s:?}");
}

/// All SITL flights, one after the other (the firmware and the physics run in real time).
#[test]
fn sitl_flights_against_the_real_firmware() {
    let t_all = Instant::now();
    let cf2 = cf2();
    let server = start_server();

    // 1. figure8.csv ×1.5 with TACO gains from the real server, then a landing.
    let taco = fly(
        &cf2,
        "taco",
        Some(&server.url()),
        SchedulerConfig::default(),
        vec![],
    );
    assert_eq!(taco.report.outcome, Outcome::Completed);
    landed_softly(&taco);
    assert!(taco.sitl.max_altitude_m > 0.95);
    // The firmware auto-arms (this build); the bridge's arming requests were not forwarded.
    assert!(taco.sitl.arm_requests >= 1);
    let st = taco.report.loop_stats.unwrap();
    assert!(st.requests >= 17, "{st:?}");
    assert!(st.replies + 3 >= st.requests, "{st:?}");
    assert_eq!(st.fallbacks, 0, "{st:?}");
    assert!(
        taco.report
            .gain_changes
            .iter()
            .all(|c| c.source == GainSource::Tuned)
    );
    let e_taco = taco.report.tracking_error.unwrap();
    assert!(e_taco.mean_m < 0.1 && e_taco.max_m < 0.25, "{e_taco:?}");

    // 2. The same on the nominal gains.
    let nominal = fly(&cf2, "nominal", None, SchedulerConfig::default(), vec![]);
    assert_eq!(nominal.report.outcome, Outcome::Completed);
    landed_softly(&nominal);
    let e_nominal = nominal.report.tracking_error.unwrap();
    let (true_taco, true_nominal) = (true_tracking_error(&taco), true_tracking_error(&nominal));
    let (sat_taco, sat_nominal) = (saturated_share(&taco), saturated_share(&nominal));
    eprintln!(
        "SITL mean tracking error (firmware estimate): TACO {:.4} m, nominal {:.4} m; true: TACO {:.4} m (max {:.4}), nominal {:.4} m (max {:.4}); samples with a motor at full PWM: TACO {:.1} %, nominal {:.1} %",
        e_taco.mean_m,
        e_nominal.mean_m,
        true_taco.0,
        true_taco.1,
        true_nominal.0,
        true_nominal.1,
        100.0 * sat_taco,
        100.0 * sat_nominal
    );
    // The firmware's rate loop is quiet: no limit cycle driving the motors to full power.
    for (name, f, sat) in [
        ("TACO", &taco, sat_taco),
        ("nominal", &nominal, sat_nominal),
    ] {
        assert!(
            sat < 0.01,
            "{name}: {:.1} % of the samples with a motor at full PWM (real-time: {}, {} late answers, {} timeouts)",
            100.0 * sat,
            f.sitl.realtime,
            f.sitl.late_replies,
            f.sitl.reply_timeouts
        );
    }
    // The estimator (Kalman filter on noise-free motion capture) is close to the truth. The
    // bridge closes its loop on the estimate, so the estimate tracks a little better than the
    // vehicle: by 0.45-0.84 cm with TACO's gains and 0-0.2 cm with the nominal ones in 15 runs
    // (the estimate itself is 0.5-0.6 cm off the true position on average).
    assert!(
        (true_taco.0 - e_taco.mean_m).abs() < 0.015,
        "{true_taco:?} {e_taco:?}"
    );
    // TACO tracks better, on the truth as on the estimate (true: 3.6-4.3 cm vs 5.8-7.6 cm in
    // 15 runs, four of them beside three busy loops).
    assert!(
        true_taco.0 < true_nominal.0,
        "true error: TACO {true_taco:?} vs nominal {true_nominal:?}"
    );
    assert!(
        e_taco.mean_m < e_nominal.mean_m,
        "TACO {e_taco:?} vs nominal {e_nominal:?}"
    );

    // 3. The link cut for good 1 s into the trajectory: the bridge stops at the link timeout;
    //    the firmware's commander watchdog levels the vehicle after 0.5 s and stops the
    //    motors after 2 s (supervisor.c: COMMANDER_WDT_TIMEOUT_STABILIZE / _SHUTDOWN).
    let cut = TRACK_START_S + 1.0;
    let lost = fly(
        &cf2,
        "link-cut",
        Some(&server.url()),
        SchedulerConfig::default(),
        vec![(cut, Box::new(|sw| sw.set(LinkFault::Total)))],
    );
    assert!(
        matches!(lost.report.outcome, Outcome::LinkLost { .. }),
        "{:?}",
        lost.report.outcome
    );
    assert!(lost.wall_s < cut + 2.0, "{}", lost.wall_s);
    let t = &lost.sitl;
    let cut_at = t.link_cut_at_s.expect("cut");
    assert!(
        (cut_at - lost.start_s - cut).abs() < 0.2,
        "{cut_at} {}",
        lost.start_s
    );
    let off = t.motors_off_at_s.expect("motors off");
    eprintln!(
        "link cut at {cut_at:.2} s: motors off {:.2} s later",
        off - cut_at
    );
    assert!(off - cut_at > 1.9 && off - cut_at < 2.6, "{cut_at} {off}");
    assert!(!t.motors_on);
    // Levelled between the stabilize and the shutdown timeouts.
    let tilt_max = t
        .trace
        .iter()
        .filter(|p| p.t_s > cut_at + 0.8 && p.t_s < off)
        .map(|p| p.tilt_rad.to_degrees())
        .fold(0.0, f64::max);
    eprintln!("tilt from 0.8 s after the cut to motors off: max {tilt_max:.1}°");
    // 1.3°–3.8° in six runs before the timing fixes, 1.4°–2.1° in fifteen after; the bound
    // leaves room for a loaded machine.
    assert!(tilt_max < 8.0, "{tilt_max}");
    // Then it fell: nothing onboard lands it.
    assert!(t.state.unwrap().pos_world_m[2].abs() < 1e-9);

    // 4. The server killed 1.5 s into the trajectory: last good gains, then nominal, then a
    //    landing.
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
    let killed = fly(
        &cf2,
        "server-killed",
        Some(&url),
        sched,
        vec![(TRACK_START_S + 1.5, kill)],
    );
    assert_eq!(killed.report.outcome, Outcome::Completed);
    landed_softly(&killed);
    let st = killed.report.loop_stats.unwrap();
    assert!(st.replies >= 3, "tuned before the kill: {st:?}");
    assert!(st.unreachable + st.late >= 2, "{st:?}");
    assert!(st.fallbacks >= 1, "{st:?}");
    let sources: Vec<GainSource> = killed
        .report
        .gain_changes
        .iter()
        .map(|c| c.source)
        .collect();
    assert_eq!(sources.last(), Some(&GainSource::Nominal), "{sources:?}");
    let e = killed.report.tracking_error.unwrap();
    assert!(e.mean_m < 0.12 && e.max_m < 0.3, "{e:?}");
    eprintln!("all SITL flights: {:.1} s", t_all.elapsed().as_secs_f64());
}

fn start_server() -> Server {
    Server::start(
        &server_bin(),
        &workspace_root().join("models/full.json"),
        &[],
    )
}
