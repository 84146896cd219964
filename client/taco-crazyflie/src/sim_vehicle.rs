//! A simulated Crazyflie behind the [`Vehicle`] interface: the taco simulator's rigid-body
//! model ([`taco_sim::dynamics::Model`], RotorPy's Crazyflie 2.0) stepped at 500 Hz under the
//! emulated firmware ([`crate::firmware`]), a flat ground, and an emulated radio link with
//! latency, random packet loss and a switch to cut it ([`LinkSwitch`]).
//!
//! The simulation advances lazily to the bridge clock's `now` whenever the bridge calls into
//! the vehicle, so it runs in real time on a [`crate::clock::WallClock`] and as fast as the
//! loop goes on a [`crate::clock::VirtualClock`]. Uplink packets are applied at
//! `sent + uplink latency`; the state estimate (the true state, quantised as the firmware's
//! `stateEstimateZ` log) is sampled every log period and arrives `downlink latency` later.

use std::collections::VecDeque;
use std::sync::atomic::{AtomicU8, Ordering};
use std::sync::{Arc, Mutex};

use taco_core::FieldError;
use taco_sim::dynamics::{Model, StateX4, VehicleState};
use taco_sim::lanes::LANES;
use taco_sim::params::VehicleParams;

use crate::clock::Clock;
use crate::error::BridgeError;
use crate::firmware::{Firmware, FirmwareConfig, SupervisorState};
use crate::position::{euler_zyx, quat_from_euler_zyx, tilt_rad};
use crate::units::{RpytSetpoint, StateEstimateZ, StateSi, motor_force_n};
use crate::vehicle::{AttitudePid, ExternalPose, LinkStatus, StateSample, Vehicle};

/// A touchdown faster than this counts as a crash, m/s (here and in [`crate::sitl`]).
pub const CRASH_TOUCHDOWN_M_S: f64 = 1.5;
/// A touchdown more tilted than this counts as a crash, degrees.
pub const CRASH_TILT_DEG: f64 = 60.0;

/// The emulated radio link.
#[derive(Debug, Clone, PartialEq)]
pub struct SimLinkConfig {
    pub uplink_latency_s: f64,
    pub downlink_latency_s: f64,
    /// Probability that one uplink packet (setpoint, request) is lost.
    pub uplink_loss: f64,
    /// Probability that one state-log packet is lost.
    pub downlink_loss: f64,
    /// Period of the state log block, s (the firmware allows 10 ms and up).
    pub log_period_s: f64,
    /// A link cut in both directions is reported lost after this long, s.
    pub link_timeout_s: f64,
    pub seed: u64,
}

impl Default for SimLinkConfig {
    fn default() -> Self {
        Self {
            uplink_latency_s: 0.004,
            downlink_latency_s: 0.006,
            uplink_loss: 0.01,
            downlink_loss: 0.01,
            log_period_s: 0.01,
            link_timeout_s: 1.0,
            seed: 1,
        }
    }
}

/// Settings of the simulated vehicle.
#[derive(Debug, Clone, PartialEq)]
pub struct SimVehicleConfig {
    pub params: VehicleParams,
    /// Where it sits before take-off; the ground is the plane z = start z.
    pub start_pos_world_m: [f64; 3],
    pub start_yaw_rad: f64,
    pub link: SimLinkConfig,
    pub firmware: FirmwareConfig,
    /// True thrust / the thrust map's (1: the bridge's map is exact).
    pub thrust_scale: f64,
    /// Firmware and physics step, s (the firmware's 500 Hz).
    pub physics_dt_s: f64,
}

impl Default for SimVehicleConfig {
    fn default() -> Self {
        Self {
            params: VehicleParams::crazyflie(),
            start_pos_world_m: [0.0; 3],
            start_yaw_rad: 0.0,
            link: SimLinkConfig::default(),
            firmware: FirmwareConfig::default(),
            thrust_scale: 1.0,
            physics_dt_s: 0.002,
        }
    }
}

/// Which part of the emulated link is cut (shared with the test or CLI that cuts it).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u8)]
pub enum LinkFault {
    None = 0,
    /// State packets lost, commands still delivered.
    Telemetry = 1,
    /// Nothing gets through.
    Total = 2,
}

/// A handle that cuts and restores the simulated link from another thread.
#[derive(Debug, Clone, Default)]
pub struct LinkSwitch(Arc<AtomicU8>);

impl LinkSwitch {
    pub fn set(&self, f: LinkFault) {
        self.0.store(f as u8, Ordering::Release);
    }

    pub fn get(&self) -> LinkFault {
        match self.0.load(Ordering::Acquire) {
            1 => LinkFault::Telemetry,
            2 => LinkFault::Total,
            _ => LinkFault::None,
        }
    }
}

/// What happened to the simulated vehicle (for tests and the `--sim` summary).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct SimTelemetry {
    pub time_s: f64,
    pub state: Option<VehicleState>,
    pub airborne: bool,
    pub max_altitude_m: f64,
    pub max_tilt_rad: f64,
    /// Largest vertical speed at a ground contact, m/s.
    pub max_touchdown_speed_m_s: f64,
    /// A touchdown faster than 1.5 m/s or more than 60° tilted.
    pub crashed: bool,
    pub setpoints_received: u64,
    pub setpoints_lost: u64,
    pub states_sent: u64,
    pub poses_received: u64,
    pub pid_writes: Vec<AttitudePid>,
    pub supervisor: Option<SupervisorState>,
    pub watchdog_stabilized_at_s: Option<f64>,
    /// Last time the motors went from spinning to off, s.
    pub motors_off_at_s: Option<f64>,
    pub motors_on: bool,
}

#[derive(Debug, Clone, Copy)]
enum Uplink {
    Setpoint(RpytSetpoint),
    Stop,
    Arm(bool),
    EmergencyStop,
    Pid(AttitudePid),
    Pose,
}

/// SplitMix64: a tiny deterministic generator for packet loss.
#[derive(Debug, Clone)]
struct Rng(u64);

impl Rng {
    fn next_f64(&mut self) -> f64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^= z >> 31;
        (z >> 11) as f64 / (1u64 << 53) as f64
    }
}

/// The simulated Crazyflie (see the module docs).
pub struct SimVehicle<C: Clock> {
    clock: C,
    cfg: SimVehicleConfig,
    model: Model,
    ground_z_m: f64,
    state: VehicleState,
    t_s: f64,
    fw: Firmware,
    uplink: VecDeque<(f64, Uplink)>,
    downlink: VecDeque<(f64, StateEstimateZ)>,
    latest: Option<(StateEstimateZ, f64)>,
    next_log_s: f64,
    rng: Rng,
    switch: LinkSwitch,
    cut_since_s: Option<f64>,
    telemetry: Arc<Mutex<SimTelemetry>>,
}

impl<C: Clock> SimVehicle<C> {
    /// A simulated vehicle at rest at its start; fails with [`BridgeError::Invalid`] naming
    /// the field of `cfg` (`link.uplink_loss`, `params.mass_kg`, ...) or [`BridgeError::Sim`].
    pub fn new(cfg: SimVehicleConfig, clock: C) -> Result<Self, BridgeError> {
        cfg.params.validate().map_err(|e| e.under("params"))?;
        if !(cfg.physics_dt_s.is_finite() && cfg.physics_dt_s > 0.0) {
            return Err(FieldError::new(
                "physics_dt_s",
                format!("must be finite and > 0 s, got {}", cfg.physics_dt_s),
            )
            .into());
        }
        let model = Model::new(cfg.params.clone(), cfg.physics_dt_s, 1)?;
        let l = &cfg.link;
        for (field, name, v) in [
            ("uplink_latency_s", "uplink latency", l.uplink_latency_s),
            (
                "downlink_latency_s",
                "downlink latency",
                l.downlink_latency_s,
            ),
            ("link_timeout_s", "link timeout", l.link_timeout_s),
        ] {
            if !(v.is_finite() && v >= 0.0) {
                return Err(FieldError::new(
                    format!("link.{field}"),
                    format!("{name} must be finite and >= 0 s, got {v}"),
                )
                .into());
            }
        }
        for (field, name, v) in [
            ("uplink_loss", "uplink loss", l.uplink_loss),
            ("downlink_loss", "downlink loss", l.downlink_loss),
        ] {
            if !(0.0..=1.0).contains(&v) {
                return Err(FieldError::new(
                    format!("link.{field}"),
                    format!("{name} must be a probability in [0, 1], got {v}"),
                )
                .into());
            }
        }
        if !(l.log_period_s >= 0.01 && l.log_period_s.is_finite()) {
            return Err(FieldError::new(
                "link.log_period_s",
                format!(
                    "log period must be >= 0.01 s (the firmware's minimum), got {}",
                    l.log_period_s
                ),
            )
            .into());
        }
        if !(cfg.thrust_scale > 0.0 && cfg.thrust_scale.is_finite()) {
            return Err(FieldError::new(
                "thrust_scale",
                format!("thrust scale must be > 0, got {}", cfg.thrust_scale),
            )
            .into());
        }
        let mut state = VehicleState::hover_at(&cfg.params, cfg.start_pos_world_m);
        state.rotor_rad_s = [0.0; 4];
        state.quat_xyzw = quat_from_euler_zyx(0.0, 0.0, cfg.start_yaw_rad);
        let t0 = clock.now_s();
        let telemetry = SimTelemetry {
            time_s: t0,
            state: Some(state),
            max_altitude_m: cfg.start_pos_world_m[2],
            ..Default::default()
        };
        Ok(Self {
            fw: Firmware::new(cfg.firmware.clone(), &cfg.params),
            rng: Rng(cfg.link.seed),
            ground_z_m: cfg.start_pos_world_m[2],
            next_log_s: t0,
            t_s: t0,
            clock,
            model,
            state,
            uplink: VecDeque::new(),
            downlink: VecDeque::new(),
            latest: None,
            switch: LinkSwitch::default(),
            cut_since_s: None,
            telemetry: Arc::new(Mutex::new(telemetry)),
            cfg,
        })
    }

    /// The switch that cuts this vehicle's link.
    pub fn link_switch(&self) -> LinkSwitch {
        self.switch.clone()
    }

    /// A live view of what happened to the vehicle.
    pub fn telemetry(&self) -> Arc<Mutex<SimTelemetry>> {
        self.telemetry.clone()
    }

    /// The true state now.
    pub fn true_state(&mut self) -> VehicleState {
        self.advance();
        self.state
    }

    fn send(&mut self, u: Uplink) {
        self.advance();
        let lost = self.switch.get() == LinkFault::Total
            || self.rng.next_f64() < self.cfg.link.uplink_loss;
        if lost {
            if matches!(u, Uplink::Setpoint(_)) {
                self.telemetry.lock().unwrap().setpoints_lost += 1;
            }
            return;
        }
        self.uplink
            .push_back((self.t_s + self.cfg.link.uplink_latency_s, u));
    }

    fn deliver(&mut self, u: Uplink, t: f64, tel: &mut SimTelemetry) {
        match u {
            Uplink::Setpoint(sp) => {
                tel.setpoints_received += 1;
                self.fw.on_rpyt(&sp, t);
            }
            Uplink::Stop => self.fw.on_stop(t),
            Uplink::Arm(a) => self.fw.on_arming_request(a),
            Uplink::EmergencyStop => self.fw.on_emergency_stop(),
            Uplink::Pid(p) => {
                tel.pid_writes.push(p);
                self.fw.on_attitude_pid(&p);
            }
            Uplink::Pose => tel.poses_received += 1,
        }
    }

    /// Steps the simulation up to the clock's now.
    fn advance(&mut self) {
        let target = self.clock.now_s();
        let dt = self.cfg.physics_dt_s;
        let tel_arc = self.telemetry.clone();
        let mut tel = tel_arc.lock().unwrap();
        while self.t_s + dt <= target + 1e-9 {
            let t = self.t_s;
            while let Some(&(at, u)) = self.uplink.front() {
                if at > t + 1e-12 {
                    break;
                }
                self.uplink.pop_front();
                self.deliver(u, at, &mut tel);
            }
            if t + 1e-12 >= self.next_log_s {
                self.next_log_s += self.cfg.link.log_period_s;
                let fault = self.switch.get();
                if fault == LinkFault::None && self.rng.next_f64() >= self.cfg.link.downlink_loss {
                    let z = StateEstimateZ::from_si(&StateSi {
                        pos_world_m: self.state.pos_world_m,
                        vel_world_m_s: self.state.vel_world_m_s,
                        quat_xyzw: self.state.quat_xyzw,
                        omega_body_rad_s: self.state.omega_body_rad_s,
                    });
                    self.downlink
                        .push_back((t + self.cfg.link.downlink_latency_s, z));
                    tel.states_sent += 1;
                }
            }
            let scale = self.cfg.thrust_scale;
            let forces = self
                .fw
                .step(t, dt, &self.state, |pwm| scale * motor_force_n(pwm));
            let k_eta = self.cfg.params.k_eta;
            let cmd = forces.map(|f| (f / k_eta).sqrt());
            let on = forces.iter().any(|f| *f > 0.0);
            if tel.motors_on && !on {
                tel.motors_off_at_s = Some(t);
            }
            tel.motors_on = on;
            let x = StateX4::from_lanes(&[self.state; LANES]);
            let cmd4 = cmd.map(taco_sim::lanes::splat);
            self.state = self.model.step(&x, &cmd4).lane(0);
            self.ground_contact(&mut tel);
            self.t_s = t + dt;
            while let Some(&(at, z)) = self.downlink.front() {
                if at > self.t_s + 1e-12 {
                    break;
                }
                self.downlink.pop_front();
                self.latest = Some((z, at));
            }
        }
        let fault = self.switch.get();
        if fault == LinkFault::Total {
            self.cut_since_s.get_or_insert(self.t_s);
        } else {
            self.cut_since_s = None;
        }
        tel.time_s = self.t_s;
        tel.state = Some(self.state);
        tel.supervisor = Some(self.fw.supervisor());
        tel.watchdog_stabilized_at_s = self.fw.watchdog_stabilized_at_s();
    }

    fn ground_contact(&mut self, tel: &mut SimTelemetry) {
        let s = &mut self.state;
        let tilt = tilt_rad(s.quat_xyzw);
        if s.is_finite() {
            tel.max_tilt_rad = tel.max_tilt_rad.max(tilt);
            tel.max_altitude_m = tel.max_altitude_m.max(s.pos_world_m[2]);
        }
        if s.pos_world_m[2] < self.ground_z_m {
            if tel.airborne {
                let v = -s.vel_world_m_s[2];
                tel.max_touchdown_speed_m_s = tel.max_touchdown_speed_m_s.max(v);
                if v > CRASH_TOUCHDOWN_M_S || tilt > CRASH_TILT_DEG.to_radians() {
                    tel.crashed = true;
                }
            }
            tel.airborne = false;
            s.pos_world_m[2] = self.ground_z_m;
            s.vel_world_m_s = [0.0; 3];
            s.omega_body_rad_s = [0.0; 3];
            let yaw = euler_zyx(s.quat_xyzw)[2];
            s.quat_xyzw = quat_from_euler_zyx(0.0, 0.0, yaw);
        } else if s.pos_world_m[2] > self.ground_z_m + 0.01 {
            tel.airborne = true;
        }
        if !s.is_finite() {
            tel.crashed = true;
        }
    }
}

impl<C: Clock> Vehicle for SimVehicle<C> {
    fn latest_state(&mut self) -> Option<StateSample> {
        self.advance();
        let now = self.clock.now_s();
        self.latest.map(|(z, at)| StateSample {
            state: z.to_si().into(),
            age_s: (now - at).max(0.0),
        })
    }

    fn send_setpoint(&mut self, sp: RpytSetpoint) {
        self.send(Uplink::Setpoint(sp));
    }

    fn arm(&mut self) {
        self.send(Uplink::Arm(true));
    }

    fn stop_motors(&mut self) {
        self.send(Uplink::Stop);
        self.send(Uplink::Arm(false));
    }

    fn emergency_stop(&mut self) {
        self.send(Uplink::EmergencyStop);
    }

    fn forward_pose(&mut self, _pose: &ExternalPose) {
        // The simulated estimator is the true state; the pose is only counted.
        self.send(Uplink::Pose);
    }

    fn set_attitude_pid(&mut self, pid: AttitudePid) {
        self.send(Uplink::Pid(pid));
    }

    fn link(&self) -> LinkStatus {
        if self.switch.get() != LinkFault::Total {
            return LinkStatus::Up;
        }
        match self.cut_since_s {
            Some(t) if self.clock.now_s() - t >= self.cfg.link.link_timeout_s => {
                LinkStatus::Lost(format!(
                    "no acknowledgement for {:.1} s",
                    self.cfg.link.link_timeout_s
                ))
            }
            _ => LinkStatus::Up,
        }
    }

    fn mass_kg(&self) -> f64 {
        self.cfg.params.mass_kg
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::clock::VirtualClock;
    use crate::units::AttitudeThrust;

    fn sim() -> (SimVehicle<VirtualClock>, VirtualClock) {
        let clock = VirtualClock::new();
        let cfg = SimVehicleConfig {
            link: SimLinkConfig {
                uplink_loss: 0.0,
                downlink_loss: 0.0,
                ..Default::default()
            },
            ..Default::default()
        };
        (SimVehicle::new(cfg, clock.clone()).unwrap(), clock)
    }

    fn thrust(n: f64) -> RpytSetpoint {
        AttitudeThrust {
            roll_rad: 0.0,
            pitch_rad: 0.0,
            yaw_rate_rad_s: 0.0,
            thrust_n: n,
        }
        .to_rpyt()
    }

    #[test]
    fn sits_on_the_ground_until_armed_and_unlocked() {
        let (mut v, clock) = sim();
        for k in 1..=50 {
            v.send_setpoint(thrust(0.5));
            clock.sleep_until(k as f64 * 0.01);
        }
        assert_eq!(v.true_state().pos_world_m[2], 0.0);
        let s = v.latest_state().unwrap();
        assert!(s.age_s <= 0.01 + 1e-9, "{s:?}");
        v.arm();
        v.send_setpoint(RpytSetpoint::ZERO);
        for k in 51..=100 {
            v.send_setpoint(thrust(0.4));
            clock.sleep_until(k as f64 * 0.01);
        }
        let s = v.true_state();
        assert!(s.pos_world_m[2] > 0.1, "{s:?}");
        assert!(tilt_rad(s.quat_xyzw) < 0.05);
    }

    #[test]
    fn holds_an_attitude_setpoint() {
        let (mut v, clock) = sim();
        v.arm();
        v.send_setpoint(RpytSetpoint::ZERO);
        let sp = AttitudeThrust {
            roll_rad: 0.1,
            pitch_rad: -0.15,
            yaw_rate_rad_s: 0.0,
            thrust_n: 0.35,
        }
        .to_rpyt();
        for k in 1..=80 {
            v.send_setpoint(sp);
            clock.sleep_until(k as f64 * 0.01);
        }
        let e = euler_zyx(v.true_state().quat_xyzw);
        assert!(
            (e[0] - 0.1).abs() < 0.02 && (e[1] + 0.15).abs() < 0.02,
            "{e:?}"
        );
    }

    #[test]
    fn a_cut_link_delivers_nothing_and_is_reported_lost() {
        let (mut v, clock) = sim();
        let sw = v.link_switch();
        clock.sleep_until(0.05);
        assert!(v.latest_state().is_some());
        sw.set(LinkFault::Total);
        v.arm();
        for k in 6..=120 {
            v.send_setpoint(RpytSetpoint::ZERO);
            clock.sleep_until(k as f64 * 0.01);
        }
        let s = v.latest_state().unwrap();
        assert!(s.age_s > 1.0, "{s:?}");
        assert!(matches!(v.link(), LinkStatus::Lost(_)));
        let t = v.telemetry().lock().unwrap().clone();
        assert_eq!(t.setpoints_received, 0);
        assert_eq!(t.supervisor, Some(SupervisorState::Disarmed));
        sw.set(LinkFault::Telemetry);
        clock.sleep_until(1.3);
        assert_eq!(v.link(), LinkStatus::Up);
        assert!(v.latest_state().unwrap().age_s > 1.0);
    }

    #[test]
    fn config_is_validated() {
        let clock = VirtualClock::new();
        let err = |c: SimVehicleConfig| SimVehicle::new(c, clock.clone()).err().unwrap();
        let field = |c: SimVehicleConfig| err(c).field_error().unwrap().field.clone();
        let mut c = SimVehicleConfig::default();
        c.link.uplink_loss = 1.5;
        assert_eq!(field(c.clone()), "link.uplink_loss");
        assert!(err(c).to_string().contains("uplink loss"));
        let mut c = SimVehicleConfig::default();
        c.link.log_period_s = 0.001;
        assert_eq!(field(c.clone()), "link.log_period_s");
        assert!(err(c).to_string().contains("log period"));
        let mut c = SimVehicleConfig::default();
        c.link.downlink_latency_s = -0.1;
        assert_eq!(field(c), "link.downlink_latency_s");
        let c = SimVehicleConfig {
            thrust_scale: 0.0,
            ..Default::default()
        };
        assert_eq!(field(c), "thrust_scale");
        let c = SimVehicleConfig {
            physics_dt_s: f64::NAN,
            ..Default::default()
        };
        assert_eq!(field(c), "physics_dt_s");
        let mut c = SimVehicleConfig::default();
        c.params.mass_kg = 0.0;
        assert_eq!(field(c), "params.mass_kg");
    }
}
