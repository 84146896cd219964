//! A short flight on a real Crazyflie, only when `TACO_CF_URI` is set (e.g.
//! `radio://0/80/2M/E7E7E7E7E7`); otherwise it prints why it skipped and passes.
//!
//! Place the vehicle on the ground near the origin of its positioning system, with at least
//! 1 m of free space around and above. It takes off to 0.5 m, flies 0.3 m along x and back,
//! and lands. With `TACO_SERVER_URL` set, the gains come from that server.

use std::sync::Arc;
use std::sync::atomic::AtomicBool;
use std::time::Duration;

use taco_core::Gains;
use taco_crazyflie::bridge::{ServerSpec, fly_on_control_thread, gain_loop};
use taco_crazyflie::clock::WallClock;
use taco_crazyflie::crazyflie::{CrazyflieConfig, CrazyflieVehicle};
use taco_crazyflie::mission::{Mission, MissionConfig, Outcome};
use taco_gain_loop::scheduler::SchedulerConfig;
use taco_sim::traj::{AnyTrajectory, MinSnap};

#[test]
fn short_hop_on_a_real_crazyflie() {
    let Ok(uri) = std::env::var("TACO_CF_URI") else {
        eprintln!("skipped: set TACO_CF_URI=radio://... to fly a real Crazyflie");
        return;
    };
    let rt = tokio::runtime::Runtime::new().unwrap();
    let cfg = CrazyflieConfig {
        uri,
        mass_kg: 0.03,
        log_period_ms: 10,
        connect_timeout: Duration::from_secs(10),
    };
    let vehicle = rt.block_on(CrazyflieVehicle::connect(&cfg)).unwrap();
    let traj = AnyTrajectory::from(
        MinSnap::with_avg_speed(&[[0.0, 0.0, 0.5], [0.3, 0.0, 0.5], [0.0, 0.0, 0.5]], 0.3).unwrap(),
    );
    let mut mc = MissionConfig::new(0.03);
    mc.safety.fence_min_m = [-1.0, -1.0, -0.1];
    mc.safety.fence_max_m = [1.0, 1.0, 1.2];
    let mission = Mission::new(mc, Arc::new(traj)).unwrap();
    let clock = WallClock::new();
    let gl = std::env::var("TACO_SERVER_URL").ok().map(|u| {
        gain_loop(
            &ServerSpec {
                urls: vec![u.clone()],
                ..Default::default()
            },
            &SchedulerConfig::default(),
            rt.handle(),
            &clock,
            "cf",
            Gains::NOMINAL,
        )
        .unwrap()
    });
    let (report, vehicle) = fly_on_control_thread(
        vehicle,
        clock,
        mission,
        gl,
        Arc::new(AtomicBool::new(false)),
        None,
    );
    rt.block_on(vehicle.shutdown(Duration::from_secs(1)));
    eprintln!("{:#}", report.to_json());
    assert_eq!(report.outcome, Outcome::Completed);
}
