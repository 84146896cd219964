//! The mission: arm and unlock, take off, track, land, and every abort path, as a state
//! machine stepped once per control period ([`Mission::step`], pure apart from its own
//! state), and the 100 Hz driver that wires it to a [`Vehicle`], a [`Clock`] and the shared
//! gain-scheduling loop ([`run`]).
//!
//! The driver never waits on the network: the gain loop is polled (`Pacing::Realtime` on the
//! wall clock: replies are applied when they have arrived), vehicle calls only queue packets.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Instant;

use serde_json::json;
use taco_core::{FieldError, Gains};
use taco_gain_loop::gain_loop::{Fleet, GainChange, GainLoop};
use taco_gain_loop::scheduler::SchedulerStats;
use taco_gain_loop::tuner::{Snapshot, Tuner};
use taco_sim::dynamics::VehicleState;
use taco_sim::params::VehicleParams;
use taco_sim::traj::{AnyTrajectory, ControlReference, Trajectory};

use crate::clock::Clock;
use crate::error::BridgeError;
use crate::plan::{LegKind, Plan, PlanConfig};
use crate::position::{
    AttitudePidLimits, PositionLoopConfig, euler_zyx, map_attitude_gains, position_loop,
    roll_pitch_for_force, tilt_rad,
};
use crate::safety::{Safety, SafetyConfig, Violation};
use crate::units::{AttitudeThrust, GRAVITY_M_S2, RpytSetpoint};
use crate::vehicle::{ExternalPose, LinkStatus, StateEstimate, StateSample, Vehicle};

/// What the tuned k_R, k_Ω do on the vehicle (see [`crate::position`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum AttitudeGains {
    /// Not applied: the firmware's PID gains stay.
    Off,
    /// Mapped to the firmware's roll/pitch PID proportional gains by parameter writes.
    MapToPid,
}

/// Limits on the position gains a reply may set (the scheduler already rejects non-finite
/// and negative ones).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GainLimits {
    pub kp: (f64, f64),
    pub kv: (f64, f64),
}

impl Default for GainLimits {
    fn default() -> Self {
        Self {
            kp: (1.0, 30.0),
            kv: (0.5, 15.0),
        }
    }
}

impl GainLimits {
    pub fn clamp(&self, g: &Gains) -> Gains {
        Gains {
            kp: g.kp.map(|v| v.clamp(self.kp.0, self.kp.1)),
            kv: g.kv.map(|v| v.clamp(self.kv.0, self.kv.1)),
            ..*g
        }
    }
}

/// Settings of one mission.
#[derive(Debug, Clone, PartialEq)]
pub struct MissionConfig {
    pub control_rate_hz: f64,
    pub plan: PlanConfig,
    pub safety: SafetyConfig,
    pub position: PositionLoopConfig,
    pub gain_limits: GainLimits,
    /// Gains flown until the first reply (and without a server).
    pub initial_gains: Gains,
    pub attitude_gains: AttitudeGains,
    /// The vehicle model used to map attitude gains.
    pub params: VehicleParams,
    /// Give up if no state estimate arrives within this, s.
    pub state_wait_s: f64,
    /// Zero setpoints after the arming request, before take-off (thrust unlock), s.
    pub arm_s: f64,
    /// Net downward acceleration of a blind descent, m/s².
    pub blind_descent_accel_m_s2: f64,
    /// The airframe sent with every tuning request (issue 16; `--airframe`); `None`: the
    /// Crazyflie 2.0.
    pub airframe: Option<taco_core::Airframe>,
}

impl MissionConfig {
    pub fn new(mass_kg: f64) -> Self {
        let params = VehicleParams {
            mass_kg,
            ..VehicleParams::crazyflie()
        };
        Self {
            control_rate_hz: 100.0,
            plan: PlanConfig::default(),
            safety: SafetyConfig::default(),
            position: PositionLoopConfig::crazyflie(mass_kg),
            gain_limits: GainLimits::default(),
            initial_gains: Gains::NOMINAL,
            attitude_gains: AttitudeGains::Off,
            params,
            state_wait_s: 5.0,
            arm_s: 0.5,
            blind_descent_accel_m_s2: 0.2,
            airframe: None,
        }
    }
}

/// How a mission ended.
#[derive(Debug, Clone, PartialEq)]
pub enum Outcome {
    /// Flew the plan and landed.
    Completed,
    /// A safety check triggered a controlled landing; landed.
    Landed { reason: String },
    /// The state estimate went stale: descended blind and stopped the motors.
    BlindDescent { reason: String },
    /// Motors cut (tilt, far outside the fence, Ctrl-C).
    EmergencyStop { reason: String },
    /// The link is gone: the firmware's watchdog levels the vehicle after 0.5 s and stops the
    /// motors after 2 s.
    LinkLost { reason: String },
    /// Never took off.
    Refused { reason: String },
}

impl Outcome {
    pub fn name(&self) -> &'static str {
        match self {
            Self::Completed => "completed",
            Self::Landed { .. } => "landed",
            Self::BlindDescent { .. } => "blind_descent",
            Self::EmergencyStop { .. } => "emergency_stop",
            Self::LinkLost { .. } => "link_lost",
            Self::Refused { .. } => "refused",
        }
    }

    pub fn reason(&self) -> &str {
        match self {
            Self::Completed => "",
            Self::Landed { reason }
            | Self::BlindDescent { reason }
            | Self::EmergencyStop { reason }
            | Self::LinkLost { reason }
            | Self::Refused { reason } => reason,
        }
    }
}

/// What to send this control step.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Tick {
    pub arm: bool,
    pub setpoint: Option<RpytSetpoint>,
    pub stop: bool,
    pub emergency_stop: bool,
}

#[derive(Debug, Clone)]
enum Phase {
    WaitState {
        since_s: f64,
    },
    Arming {
        since_s: f64,
        start: StateEstimate,
    },
    Flying {
        plan: Plan,
        t0_s: f64,
        /// Set for abort landings.
        abort: Option<String>,
    },
    Blind {
        since_s: f64,
        from: StateEstimate,
        hover_thrust_n: f64,
        ground_z_m: f64,
        reason: String,
        fresh_ticks: u32,
    },
    /// Sending stop (or emergency stop) for a few ticks, then done.
    Stopping {
        ticks_left: u32,
        emergency: bool,
        outcome: Outcome,
    },
    Done(Outcome),
}

/// Position tracking error statistics, m.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct ErrorStats {
    pub n: u64,
    pub mean_m: f64,
    pub rms_m: f64,
    pub max_m: f64,
}

#[derive(Debug, Clone, Copy, Default)]
struct ErrAcc {
    n: u64,
    sum: f64,
    sum_sq: f64,
    max: f64,
}

impl ErrAcc {
    fn add(&mut self, e: f64) {
        self.n += 1;
        self.sum += e;
        self.sum_sq += e * e;
        self.max = self.max.max(e);
    }

    fn stats(&self) -> Option<ErrorStats> {
        (self.n > 0).then(|| ErrorStats {
            n: self.n,
            mean_m: self.sum / self.n as f64,
            rms_m: (self.sum_sq / self.n as f64).sqrt(),
            max_m: self.max,
        })
    }
}

/// The mission state machine.
pub struct Mission {
    cfg: MissionConfig,
    safety: Safety,
    traj: Arc<AnyTrajectory>,
    phase: Phase,
    gains: Gains,
    hover_thrust_n: f64,
    events: Vec<(f64, String)>,
    track_err: ErrAcc,
    flight_err: ErrAcc,
    last_reference: Option<ControlReference>,
}

const STOP_TICKS: u32 = 5;

impl Mission {
    /// Checks the settings ([`BridgeError::Invalid`], the field under `safety`,
    /// `initial_gains`, `params`, ...) and the trajectory (fence, tilt, thrust:
    /// [`BridgeError::TrajectoryRefused`]) before anything flies.
    pub fn new(cfg: MissionConfig, traj: Arc<AnyTrajectory>) -> Result<Self, BridgeError> {
        let safety = Safety::new(cfg.safety).map_err(|e| e.under("safety"))?;
        if !(cfg.control_rate_hz >= 10.0 && cfg.control_rate_hz <= 500.0) {
            return Err(FieldError::new(
                "control_rate_hz",
                format!(
                    "control rate must be in 10..=500 Hz, got {}",
                    cfg.control_rate_hz
                ),
            )
            .into());
        }
        cfg.initial_gains
            .validate()
            .map_err(|e| e.under("initial_gains"))?;
        cfg.params.validate().map_err(|e| e.under("params"))?;
        safety.check_trajectory(&*traj, cfg.position.mass_kg, cfg.position.max_thrust_n)?;
        let hover = cfg.position.mass_kg * GRAVITY_M_S2;
        Ok(Self {
            gains: cfg.gain_limits.clamp(&cfg.initial_gains),
            safety,
            traj,
            phase: Phase::WaitState { since_s: f64::NAN },
            hover_thrust_n: hover,
            events: Vec::new(),
            track_err: ErrAcc::default(),
            flight_err: ErrAcc::default(),
            last_reference: None,
            cfg,
        })
    }

    pub fn config(&self) -> &MissionConfig {
        &self.cfg
    }

    pub fn gains(&self) -> Gains {
        self.gains
    }

    /// New gains from the gain loop (position gains limited to [`GainLimits`]).
    pub fn set_gains(&mut self, g: &Gains) {
        self.gains = self.cfg.gain_limits.clamp(g);
    }

    pub fn outcome(&self) -> Option<&Outcome> {
        match &self.phase {
            Phase::Done(o) => Some(o),
            _ => None,
        }
    }

    pub fn events(&self) -> &[(f64, String)] {
        &self.events
    }

    /// Tracking error during the trajectory leg (estimate vs reference).
    pub fn tracking_error(&self) -> Option<ErrorStats> {
        self.track_err.stats()
    }

    /// Tracking error over every flying leg.
    pub fn flight_error(&self) -> Option<ErrorStats> {
        self.flight_err.stats()
    }

    /// The phase's name (for logs and tests).
    pub fn phase_name(&self) -> &'static str {
        match &self.phase {
            Phase::WaitState { .. } => "wait_state",
            Phase::Arming { .. } => "arming",
            Phase::Flying { abort: None, .. } => "flying",
            Phase::Flying { .. } => "abort_landing",
            Phase::Blind { .. } => "blind_descent",
            Phase::Stopping { .. } => "stopping",
            Phase::Done(_) => "done",
        }
    }

    /// The gain request inputs now: the snapshot, if the current leg is tuned and the state
    /// is fresh.
    pub fn gain_snapshot(&self, now_s: f64, sample: Option<&StateSample>) -> Option<Snapshot> {
        let Phase::Flying {
            plan,
            t0_s,
            abort: None,
        } = &self.phase
        else {
            return None;
        };
        let s = sample?;
        if self.safety.check_age(s.age_s).is_err() {
            return None;
        }
        let t = now_s - t0_s;
        let (i, _) = plan.leg_at(t);
        if !plan.leg(i).tune {
            return None;
        }
        let vs = VehicleState {
            pos_world_m: s.state.pos_world_m,
            vel_world_m_s: s.state.vel_world_m_s,
            quat_xyzw: s.state.quat_xyzw,
            omega_body_rad_s: s.state.omega_body_rad_s,
            rotor_rad_s: [0.0; 4],
        };
        Some(Snapshot::new(&vs, plan, t))
    }

    fn event(&mut self, t_s: f64, msg: String) {
        tracing::info!(t_s, "{msg}");
        self.events.push((t_s, msg));
    }

    fn finish(&mut self, t_s: f64, o: Outcome) {
        self.event(t_s, format!("mission over: {} {}", o.name(), o.reason()));
        self.phase = Phase::Done(o);
    }

    fn stop(&mut self, t_s: f64, emergency: bool, outcome: Outcome) -> Tick {
        self.event(
            t_s,
            format!(
                "{} ({})",
                if emergency {
                    "EMERGENCY STOP"
                } else {
                    "motors off"
                },
                outcome.name()
            ),
        );
        self.phase = Phase::Stopping {
            ticks_left: STOP_TICKS - 1,
            emergency,
            outcome,
        };
        Tick {
            stop: !emergency,
            emergency_stop: emergency,
            ..Tick::default()
        }
    }

    fn start_landing(&mut self, t_s: f64, s: &StateEstimate, reason: String) {
        self.event(t_s, format!("landing: {reason}"));
        let yaw = euler_zyx(s.quat_xyzw)[2];
        let ground = self.ground_z_m(s);
        self.phase = Phase::Flying {
            plan: Plan::landing(s.pos_world_m, ground, yaw, &self.cfg.plan),
            t0_s: t_s,
            abort: Some(reason),
        };
    }

    /// The ground under the current flight (the take-off height), or below `s` otherwise.
    fn ground_z_m(&self, s: &StateEstimate) -> f64 {
        match &self.phase {
            Phase::Flying { plan, .. } => plan.ground_z_m,
            Phase::Blind { ground_z_m, .. } => *ground_z_m,
            _ => self.cfg.safety.fence_min_m[2]
                .max(0.0)
                .min(s.pos_world_m[2]),
        }
    }

    fn start_blind(&mut self, t_s: f64, from: StateEstimate, reason: String) {
        self.event(
            t_s,
            format!(
                "blind descent: {reason} (from z {:.2} m, v {:?} m/s, hover thrust {:.4} N)",
                from.pos_world_m[2],
                from.vel_world_m_s.map(|v| (v * 100.0).round() / 100.0),
                self.hover_thrust_n
            ),
        );
        self.phase = Phase::Blind {
            since_s: t_s,
            ground_z_m: self.ground_z_m(&from),
            from,
            hover_thrust_n: self.hover_thrust_n,
            reason,
            fresh_ticks: 0,
        };
    }

    /// One control step at `now_s`.
    pub fn step(
        &mut self,
        now_s: f64,
        sample: Option<&StateSample>,
        link: &LinkStatus,
        interrupted: bool,
    ) -> Tick {
        if let Phase::Done(_) = self.phase {
            return Tick::default();
        }
        if let Phase::Stopping {
            ticks_left,
            emergency,
            outcome,
        } = &mut self.phase
        {
            let tick = Tick {
                stop: !*emergency,
                emergency_stop: *emergency,
                ..Tick::default()
            };
            if *ticks_left == 0 {
                let o = outcome.clone();
                self.finish(now_s, o);
            } else {
                *ticks_left -= 1;
            }
            return tick;
        }
        if interrupted {
            return self.stop(
                now_s,
                true,
                Outcome::EmergencyStop {
                    reason: "interrupted (Ctrl-C)".into(),
                },
            );
        }
        if let LinkStatus::Lost(why) = link {
            let o = match self.phase {
                Phase::WaitState { .. } => Outcome::Refused {
                    reason: format!("link lost before take-off: {why}"),
                },
                _ => Outcome::LinkLost {
                    reason: why.clone(),
                },
            };
            self.finish(now_s, o);
            return Tick::default();
        }
        match self.phase.clone() {
            Phase::WaitState { since_s } => {
                let since = if since_s.is_nan() { now_s } else { since_s };
                self.phase = Phase::WaitState { since_s: since };
                let Some(s) = sample.filter(|s| self.safety.check_age(s.age_s).is_ok()) else {
                    if now_s - since > self.cfg.state_wait_s {
                        self.finish(
                            now_s,
                            Outcome::Refused {
                                reason: format!(
                                    "no fresh state estimate within {} s",
                                    self.cfg.state_wait_s
                                ),
                            },
                        );
                    }
                    return Tick::default();
                };
                if let Err(why) = self.check_start(&s.state) {
                    self.finish(
                        now_s,
                        Outcome::Refused {
                            reason: why.to_string(),
                        },
                    );
                    return Tick::default();
                }
                self.event(
                    now_s,
                    format!(
                        "arming at {:?} m",
                        s.state.pos_world_m.map(|v| (v * 1e3).round() / 1e3)
                    ),
                );
                self.phase = Phase::Arming {
                    since_s: now_s,
                    start: s.state,
                };
                Tick {
                    arm: true,
                    setpoint: Some(RpytSetpoint::ZERO),
                    ..Tick::default()
                }
            }
            Phase::Arming { since_s, start } => {
                if now_s - since_s >= self.cfg.arm_s {
                    let plan = Plan::flight(start.pos_world_m, self.traj.clone(), &self.cfg.plan);
                    self.event(
                        now_s,
                        format!(
                            "take-off: {} legs, {:.2} s",
                            plan.legs().len(),
                            plan.total_s()
                        ),
                    );
                    self.phase = Phase::Flying {
                        plan,
                        t0_s: now_s,
                        abort: None,
                    };
                    return self.fly(now_s, sample);
                }
                Tick {
                    setpoint: Some(RpytSetpoint::ZERO),
                    ..Tick::default()
                }
            }
            Phase::Flying { .. } => self.fly(now_s, sample),
            Phase::Blind {
                since_s,
                from,
                hover_thrust_n,
                ground_z_m,
                reason,
                fresh_ticks,
            } => {
                // Fresh estimates again: land under position control from where it is.
                let fresh = sample.filter(|s| self.safety.check_age(s.age_s).is_ok());
                if let Some(s) = fresh
                    && fresh_ticks + 1 >= 10
                {
                    let s = s.state;
                    self.start_landing(now_s, &s, format!("state back after: {reason}"));
                    return self.fly(now_s, sample);
                }
                if let Phase::Blind { fresh_ticks: f, .. } = &mut self.phase {
                    *f = if fresh.is_some() { fresh_ticks + 1 } else { 0 };
                }
                let t = now_s - since_s;
                match self.blind_command(t, &from, ground_z_m, hover_thrust_n) {
                    Some(c) => Tick {
                        setpoint: Some(c.to_rpyt()),
                        ..Tick::default()
                    },
                    None => self.stop(now_s, false, Outcome::BlindDescent { reason }),
                }
            }
            Phase::Stopping { .. } | Phase::Done(_) => unreachable!("handled above"),
        }
    }

    /// [`BridgeError::UnsafeStart`] or [`BridgeError::NotAtRest`].
    fn check_start(&self, s: &StateEstimate) -> Result<(), BridgeError> {
        self.safety
            .check_state(s)
            .map_err(BridgeError::UnsafeStart)?;
        let speed = s.vel_world_m_s.iter().map(|v| v * v).sum::<f64>().sqrt();
        let tilt = tilt_rad(s.quat_xyzw).to_degrees();
        if speed > 0.2 || tilt > 10.0 {
            return Err(BridgeError::NotAtRest {
                speed_m_s: speed,
                tilt_deg: tilt,
            });
        }
        Ok(())
    }

    /// Open-loop descent from the last known state: brake its velocity at 2.5 m/s² (tilted
    /// against it), then level with the thrust for a net `blind_descent_accel_m_s2` downwards
    /// until even a 0.1 m/s² descent would have reached the ground, then `None` (motors off).
    /// Never longer than `blind_descent_s`.
    fn blind_command(
        &self,
        t_s: f64,
        from: &StateEstimate,
        ground: f64,
        hover_n: f64,
    ) -> Option<AttitudeThrust> {
        let g = GRAVITY_M_S2;
        let v0 = from.vel_world_m_s;
        let speed = v0.iter().map(|v| v * v).sum::<f64>().sqrt();
        // The onboard attitude loop takes ~0.15 s to reach the braking tilt.
        let a_brake = 2.5;
        let t_b = if speed > 0.05 {
            (speed / a_brake + 0.15).min(1.2)
        } else {
            0.0
        };
        let yaw = euler_zyx(from.quat_xyzw)[2];
        let level = |thrust_n: f64| AttitudeThrust {
            roll_rad: 0.0,
            pitch_rad: 0.0,
            yaw_rate_rad_s: 0.0,
            thrust_n,
        };
        if t_s < t_b {
            let f: [f64; 3] =
                std::array::from_fn(|k| -v0[k] / speed * a_brake + if k == 2 { g } else { 0.0 });
            let (roll_rad, pitch_rad) = roll_pitch_for_force(&f, yaw);
            let norm = f.iter().map(|c| c * c).sum::<f64>().sqrt();
            return Some(AttitudeThrust {
                roll_rad,
                pitch_rad,
                yaw_rate_rad_s: 0.0,
                thrust_n: hover_n * norm / g,
            });
        }
        let t = t_s - t_b;
        // A constant net downward acceleration is robust to a hover thrust known to ±1 %
        // (±0.1 m/s²): the touchdown speed stays near √(2·a·h). The motors stop once even
        // 0.1 m/s² would have reached the ground.
        let a = self.cfg.blind_descent_accel_m_s2;
        let z_b = from.pos_world_m[2] + 0.5 * v0[2] * t_b;
        let height = (z_b - ground).max(0.0);
        let t_ground = (2.0 * height / (a - 0.1).max(0.05)).sqrt() + 0.5;
        if t_s > self.cfg.safety.blind_descent_s || t > t_ground {
            return None;
        }
        Some(level(hover_n * (1.0 - a / g)))
    }

    fn fly(&mut self, now_s: f64, sample: Option<&StateSample>) -> Tick {
        let Phase::Flying { plan, t0_s, abort } = &self.phase else {
            unreachable!("fly outside Flying")
        };
        let (plan, t0, abort) = (plan.clone(), *t0_s, abort.clone());
        let Some(s) = sample else {
            let from = StateEstimate {
                pos_world_m: plan.eval(now_s - t0).pos_world_m,
                vel_world_m_s: [0.0; 3],
                quat_xyzw: [0.0, 0.0, 0.0, 1.0],
                omega_body_rad_s: [0.0; 3],
            };
            self.start_blind(now_s, from, "no state estimate".into());
            return self.step(now_s, None, &LinkStatus::Up, false);
        };
        if let Err(v) = self.safety.check_age(s.age_s) {
            self.start_blind(now_s, s.state, v.to_string());
            return self.step(now_s, Some(s), &LinkStatus::Up, false);
        }
        match self.safety.check_state(&s.state) {
            Err(v) if v.needs_emergency_stop() => {
                return self.stop(
                    now_s,
                    true,
                    Outcome::EmergencyStop {
                        reason: v.to_string(),
                    },
                );
            }
            Err(v @ Violation::OutsideFence { .. }) if abort.is_none() => {
                self.start_landing(now_s, &s.state, v.to_string());
                return self.fly(now_s, sample);
            }
            _ => {}
        }
        // The reference at the estimate's own time: state and reference are compared at the
        // same instant, and an estimate that stops updating does not build up an error (and
        // a tilt) against a reference that moves on.
        let t = now_s - t0 - s.age_s;
        let (i, tau) = plan.leg_at(t.max(0.0));
        let leg = plan.leg(i);
        let r = ControlReference::from(&plan.eval(t));
        let err = (0..3)
            .map(|k| (s.state.pos_world_m[k] - r.pos_world_m[k]).powi(2))
            .sum::<f64>()
            .sqrt();
        self.flight_err.add(err);
        if leg.kind == LegKind::Track && abort.is_none() {
            self.track_err.add(err);
        }
        // Landed: the landing reference is at the ground and the vehicle has settled on it.
        if leg.kind == LegKind::Land {
            let z = s.state.pos_world_m[2] - plan.ground_z_m;
            let ref_low = r.pos_world_m[2] - plan.ground_z_m < 0.05;
            let settled = z < 0.05 && s.state.vel_world_m_s[2].abs() < 0.15;
            let overdue = i + 1 == plan.legs().len() && tau > leg.duration_s + 2.0;
            if ref_low && settled || overdue {
                let o = match abort {
                    None => Outcome::Completed,
                    Some(reason) => Outcome::Landed { reason },
                };
                self.event(now_s, format!("touchdown at z = {z:.3} m"));
                return self.stop(now_s, false, o);
            }
        }
        let out = position_loop(&self.cfg.position, &self.gains, &s.state, &r);
        // Learn the hover thrust in calm flight (for a blind descent).
        let speed = s
            .state
            .vel_world_m_s
            .iter()
            .map(|v| v * v)
            .sum::<f64>()
            .sqrt();
        let calm = r.acc_world_m_s2.iter().all(|a| a.abs() < 0.2)
            && speed < 0.2
            && out.pos_err_m[2].abs() < 0.03
            && s.state.pos_world_m[2] - plan.ground_z_m > 0.2;
        if calm {
            self.hover_thrust_n += 0.003 * (out.command.thrust_n - self.hover_thrust_n);
        }
        self.last_reference = Some(r);
        Tick {
            setpoint: Some(out.command.to_rpyt()),
            ..Tick::default()
        }
    }
}

/// The gain loop's view of the bridge: one vehicle.
#[derive(Debug, Default)]
pub struct BridgeFleet {
    snapshot: Option<Snapshot>,
    applied: Option<Gains>,
    airframe: Option<taco_core::Airframe>,
}

impl Fleet for BridgeFleet {
    fn len(&self) -> usize {
        1
    }

    fn is_active(&self, _i: usize) -> bool {
        self.snapshot.is_some()
    }

    fn observe(&self, _i: usize) -> Snapshot {
        self.snapshot.expect("observed only while active")
    }

    fn apply_gains(&mut self, _i: usize, gains: &Gains) {
        self.applied = Some(*gains);
    }

    fn airframe(&self, _i: usize) -> Option<taco_core::Airframe> {
        self.airframe
    }
}

/// A shared slot for the latest external pose (written by a pose source, forwarded by the
/// control loop at most once per step).
pub type PoseSlot = Arc<Mutex<Option<ExternalPose>>>;

/// Everything about one run.
#[derive(Debug, Clone)]
pub struct MissionReport {
    pub outcome: Outcome,
    pub duration_s: f64,
    pub tracking_error: Option<ErrorStats>,
    pub flight_error: Option<ErrorStats>,
    pub events: Vec<(f64, String)>,
    pub gain_changes: Vec<GainChange>,
    pub loop_stats: Option<SchedulerStats>,
    pub latencies_ms: Vec<f64>,
    pub final_gains: Gains,
    pub ticks: u64,
    /// Control steps that started more than half a period late.
    pub overruns: u64,
    /// Longest time one control step took (wall clock), ms.
    pub max_step_ms: f64,
    pub poses_forwarded: u64,
}

impl MissionReport {
    pub fn to_json(&self) -> serde_json::Value {
        let err = |e: &Option<ErrorStats>| {
            e.map(|e| json!({"n": e.n, "mean_m": e.mean_m, "rms_m": e.rms_m, "max_m": e.max_m}))
        };
        json!({
            "outcome": self.outcome.name(),
            "reason": self.outcome.reason(),
            "duration_s": self.duration_s,
            "tracking_error": err(&self.tracking_error),
            "flight_error": err(&self.flight_error),
            "events": self.events.iter().map(|(t, m)| json!({"t_s": t, "event": m})).collect::<Vec<_>>(),
            "gain_changes": self.gain_changes,
            "loop_stats": self.loop_stats,
            "latencies_ms": self.latencies_ms,
            "final_gains": self.final_gains.to_array(),
            "ticks": self.ticks,
            "overruns": self.overruns,
            "max_step_ms": self.max_step_ms,
            "poses_forwarded": self.poses_forwarded,
        })
    }
}

/// Flies `mission` with `vehicle` on `clock`, with gains from `gain_loop` (or fixed gains
/// without one), until the mission is over. `interrupt` is polled every step (Ctrl-C);
/// `poses` are forwarded to the vehicle as they come.
pub fn run<V: Vehicle, C: Clock, T: Tuner>(
    vehicle: &mut V,
    clock: &C,
    mut mission: Mission,
    mut gain_loop: Option<&mut GainLoop<T>>,
    interrupt: &AtomicBool,
    poses: Option<&PoseSlot>,
) -> MissionReport {
    let period = 1.0 / mission.config().control_rate_hz;
    let mut fleet = BridgeFleet {
        airframe: mission.config().airframe,
        ..BridgeFleet::default()
    };
    let t_start = clock.now_s();
    let mut k: u64 = 0;
    let mut overruns = 0;
    let mut max_step_ms: f64 = 0.0;
    let mut poses_forwarded = 0;
    let mapped = mission.config().attitude_gains == AttitudeGains::MapToPid;
    let limits = AttitudePidLimits::default();
    loop {
        let wall0 = Instant::now();
        let now = clock.now_s();
        if now - (t_start + k as f64 * period) > 0.5 * period {
            overruns += 1;
        }
        let sample = vehicle.latest_state();
        let link = vehicle.link();
        if let Some(gl) = gain_loop.as_deref_mut() {
            fleet.snapshot = mission.gain_snapshot(now, sample.as_ref());
            gl.poll(&mut fleet, now);
            if let Some(g) = fleet.applied.take() {
                mission.set_gains(&g);
                if mapped {
                    let pid =
                        map_attitude_gains(g.k_r, g.k_omega, &mission.config().params, &limits);
                    vehicle.set_attitude_pid(pid);
                }
            }
        }
        let tick = mission.step(
            now,
            sample.as_ref(),
            &link,
            interrupt.load(Ordering::Acquire),
        );
        if tick.arm {
            vehicle.arm();
        }
        if let Some(sp) = tick.setpoint {
            vehicle.send_setpoint(sp);
        }
        if tick.stop {
            vehicle.stop_motors();
        }
        if tick.emergency_stop {
            vehicle.emergency_stop();
        }
        if let Some(slot) = poses
            && let Some(p) = slot.lock().expect("pose slot").take()
        {
            vehicle.forward_pose(&p);
            poses_forwarded += 1;
        }
        max_step_ms = max_step_ms.max(wall0.elapsed().as_secs_f64() * 1e3);
        if mission.outcome().is_some() {
            break;
        }
        k += 1;
        let mut next = t_start + k as f64 * period;
        let after = clock.now_s();
        if next < after - period {
            // Far behind (a stall): back onto the grid after now.
            k = ((after - t_start) / period).ceil() as u64;
            next = t_start + k as f64 * period;
        }
        clock.sleep_until(next);
    }
    let outcome = mission.outcome().cloned().expect("loop ends when done");
    MissionReport {
        duration_s: clock.now_s() - t_start,
        tracking_error: mission.tracking_error(),
        flight_error: mission.flight_error(),
        events: mission.events().to_vec(),
        gain_changes: gain_loop
            .as_deref()
            .map_or_else(Vec::new, |l| l.gain_changes().to_vec()),
        loop_stats: gain_loop.as_deref().map(|l| *l.stats(0)),
        latencies_ms: gain_loop
            .as_deref()
            .map_or_else(Vec::new, |l| l.latencies_ms(0).to_vec()),
        final_gains: mission.gains(),
        ticks: k + 1,
        overruns,
        max_step_ms,
        poses_forwarded,
        outcome,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::clock::VirtualClock;
    use crate::safety::TrajectoryError;
    use crate::sim_vehicle::{LinkFault, SimLinkConfig, SimVehicle, SimVehicleConfig};
    use taco_gain_loop::tuner::{TuneError, TuneReply, TuneRequest};
    use taco_sim::traj::MinSnap;

    /// A tuner that is never asked (flights without a server).
    struct Never;
    impl Tuner for Never {
        async fn tune(&self, _: TuneRequest) -> Result<TuneReply, TuneError> {
            unreachable!()
        }
    }

    fn line() -> Arc<AnyTrajectory> {
        Arc::new(AnyTrajectory::from(
            MinSnap::with_avg_speed(&[[0.0, 0.0, 0.8], [0.6, 0.3, 0.9], [0.0, 0.6, 0.8]], 0.5)
                .unwrap(),
        ))
    }

    fn sim(link: SimLinkConfig) -> (SimVehicle<VirtualClock>, VirtualClock) {
        let clock = VirtualClock::new();
        let v = SimVehicle::new(
            SimVehicleConfig {
                link,
                ..Default::default()
            },
            clock.clone(),
        )
        .unwrap();
        (v, clock)
    }

    fn fly(v: &mut SimVehicle<VirtualClock>, clock: &VirtualClock, m: Mission) -> MissionReport {
        run::<_, _, Never>(v, clock, m, None, &AtomicBool::new(false), None)
    }

    #[test]
    fn flies_a_plan_and_lands_in_simulation() {
        let (mut v, clock) = sim(SimLinkConfig::default());
        let tel = v.telemetry();
        let m = Mission::new(MissionConfig::new(0.03), line()).unwrap();
        let r = fly(&mut v, &clock, m);
        let t = tel.lock().unwrap().clone();
        assert_eq!(r.outcome, Outcome::Completed, "{:?}", r.events);
        let e = r.tracking_error.unwrap();
        // ±20° of tilt through the onboard attitude loop's lag (~0.17 s).
        assert!(e.mean_m < 0.1 && e.max_m < 0.2, "{e:?}");
        assert!(!t.crashed && t.max_touchdown_speed_m_s < 0.5, "{t:?}");
        assert!(!t.motors_on);
        assert!(t.max_altitude_m > 0.8);
        assert_eq!(r.overruns, 0);
    }

    /// Steps the mission by hand until `until_s` (virtual time).
    fn fly_until(
        v: &mut SimVehicle<VirtualClock>,
        clock: &VirtualClock,
        m: &mut Mission,
        until_s: f64,
    ) {
        let mut k = (clock.now_s() / 0.01).round() as u64;
        while clock.now_s() < until_s {
            let s = v.latest_state();
            let tick = m.step(clock.now_s(), s.as_ref(), &v.link(), false);
            if tick.arm {
                v.arm();
            }
            if let Some(sp) = tick.setpoint {
                v.send_setpoint(sp);
            }
            k += 1;
            clock.sleep_until(k as f64 * 0.01);
        }
    }

    #[test]
    fn stale_state_descends_blind_and_stops() {
        let (mut v, clock) = sim(SimLinkConfig::default());
        let (tel, sw) = (v.telemetry(), v.link_switch());
        let mut m = Mission::new(MissionConfig::new(0.03), line()).unwrap();
        // Fly until 5 s, then lose telemetry (commands still get through).
        fly_until(&mut v, &clock, &mut m, 5.0);
        assert_eq!(m.phase_name(), "flying");
        sw.set(LinkFault::Telemetry);
        let r = fly(&mut v, &clock, m);
        // Let whatever is still in the air come down.
        clock.sleep_until(clock.now_s() + 2.0);
        let _ = v.true_state();
        let t = tel.lock().unwrap().clone();
        assert!(
            matches!(r.outcome, Outcome::BlindDescent { .. }),
            "{:?}",
            r.outcome
        );
        assert!(!t.crashed && !t.motors_on, "{t:?}");
        // Open loop from a state moving at ~1 m/s: a firm but safe touchdown.
        assert!(t.max_touchdown_speed_m_s < 1.0, "{t:?}");
        assert!(t.state.unwrap().pos_world_m[2] < 0.01);
    }

    #[test]
    fn interrupt_is_an_emergency_stop() {
        let (mut v, clock) = sim(SimLinkConfig::default());
        let tel = v.telemetry();
        let mut m = Mission::new(MissionConfig::new(0.03), line()).unwrap();
        fly_until(&mut v, &clock, &mut m, 3.0);
        assert!(tel.lock().unwrap().airborne);
        let r = run::<_, _, Never>(&mut v, &clock, m, None, &AtomicBool::new(true), None);
        assert!(
            matches!(r.outcome, Outcome::EmergencyStop { .. }),
            "{:?}",
            r.outcome
        );
        clock.sleep_until(clock.now_s() + 0.1);
        let _ = v.true_state();
        let t = tel.lock().unwrap().clone();
        assert_eq!(
            t.supervisor,
            Some(crate::firmware::SupervisorState::EmergencyStopped)
        );
        assert!(!t.motors_on);
    }

    #[test]
    fn refuses_bad_starts_and_trajectories() {
        let far = Arc::new(AnyTrajectory::from(
            MinSnap::with_avg_speed(&[[0.0, 0.0, 1.0], [3.0, 0.0, 1.0]], 0.5).unwrap(),
        ));
        let e = Mission::new(MissionConfig::new(0.03), far).err().unwrap();
        assert!(
            matches!(
                e,
                BridgeError::TrajectoryRefused(TrajectoryError::OutsideFence { .. })
            ),
            "{e:?}"
        );
        assert!(e.to_string().contains("geofence"), "{e}");
        // Invalid settings name their field.
        let field = |c: MissionConfig| {
            Mission::new(c, line())
                .err()
                .unwrap()
                .field_error()
                .unwrap()
                .field
                .clone()
        };
        let mut c = MissionConfig::new(0.03);
        c.safety.stale_state_s = 0.0;
        assert_eq!(field(c), "safety.stale_state_s");
        let mut c = MissionConfig::new(0.03);
        c.control_rate_hz = 5.0;
        assert_eq!(field(c), "control_rate_hz");
        let mut c = MissionConfig::new(0.03);
        c.initial_gains.k_r = f64::NAN;
        assert_eq!(field(c), "initial_gains.k_r");
        let mut c = MissionConfig::new(0.03);
        c.params.mass_kg = -1.0;
        assert_eq!(field(c), "params.mass_kg");
        // No state ever: refused after the wait.
        let mut m = Mission::new(MissionConfig::new(0.03), line()).unwrap();
        assert_eq!(m.step(0.0, None, &LinkStatus::Up, false), Tick::default());
        let _ = m.step(5.1, None, &LinkStatus::Up, false);
        assert!(matches!(m.outcome(), Some(Outcome::Refused { .. })));
        // A vehicle that is moving is not armed.
        let mut m = Mission::new(MissionConfig::new(0.03), line()).unwrap();
        let s = StateSample {
            state: StateEstimate {
                pos_world_m: [0.0; 3],
                vel_world_m_s: [0.5, 0.0, 0.0],
                quat_xyzw: [0.0, 0.0, 0.0, 1.0],
                omega_body_rad_s: [0.0; 3],
            },
            age_s: 0.0,
        };
        let t = m.step(0.0, Some(&s), &LinkStatus::Up, false);
        assert!(!t.arm);
        assert!(m.outcome().unwrap().reason().contains("rest"));
        assert!(matches!(
            m.check_start(&s.state),
            Err(BridgeError::NotAtRest { speed_m_s, .. }) if (speed_m_s - 0.5).abs() < 1e-12
        ));
        // Nor one outside the geofence.
        let mut m = Mission::new(MissionConfig::new(0.03), line()).unwrap();
        let mut out = s;
        out.state.vel_world_m_s = [0.0; 3];
        out.state.pos_world_m = [2.2, 0.0, 0.0];
        assert!(matches!(
            m.check_start(&out.state),
            Err(BridgeError::UnsafeStart(Violation::OutsideFence { .. }))
        ));
        let _ = m.step(0.0, Some(&out), &LinkStatus::Up, false);
        assert!(
            m.outcome()
                .unwrap()
                .reason()
                .starts_with("not safe to take off")
        );
    }

    #[test]
    fn gains_are_limited() {
        let l = GainLimits::default();
        let g = l.clamp(&Gains::from_array([
            100.0, 0.0, 5.0, 50.0, 0.1, 2.0, 1.0, 2.0,
        ]));
        assert_eq!(g.to_array(), [30.0, 1.0, 5.0, 15.0, 0.5, 2.0, 1.0, 2.0]);
    }
}
