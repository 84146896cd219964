//! An emulation of what the Crazyflie firmware does with RPYT setpoints (for the simulated
//! vehicle): the RPYT decoder (thrust lock, `MIN_THRUST`/`MAX_THRUST`, the legacy yaw-rate
//! sign), the commander watchdog (level after 500 ms without setpoints, motors off after
//! 2 s), the supervisor (arming, emergency stop) and the stock PID controller
//! (`controller_pid.c`, `attitude_pid_controller.c`): an attitude PID on Euler angles feeding
//! a body-rate PID, both at 500 Hz, with the default Crazyflie 2.x gains
//! (`platform_defaults_cf2.h`), then the legacy quad-X mixer and the motor limits.
//!
//! Everything is in right-handed frames (the firmware's legacy pitch inversions cancel; see
//! [`crate::units`]). Not emulated: the state estimator (the simulated vehicle logs its true
//! state), sensor noise and filters other than a 30 Hz low-pass on the rate loop's derivative,
//! battery sag, the high-level commander.

use taco_sim::dynamics::VehicleState;
use taco_sim::params::VehicleParams;

use crate::position::euler_zyx;
use crate::units::{AttitudeThrust, RpytSetpoint, motor_pwm_for_force, rad_to_deg, wrap_pi};
use crate::vehicle::AttitudePid;

/// One PID's gains, in the firmware's units (degrees, degrees/s, PWM).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PidGains {
    pub kp: f64,
    pub ki: f64,
    pub kd: f64,
    pub i_limit: f64,
    /// Cut-off of the derivative's low-pass filter, Hz (`None`: unfiltered).
    pub d_cutoff_hz: Option<f64>,
}

const fn pid(kp: f64, ki: f64, kd: f64, i_limit: f64, d_cutoff_hz: Option<f64>) -> PidGains {
    PidGains {
        kp,
        ki,
        kd,
        i_limit,
        d_cutoff_hz,
    }
}

/// Settings of the emulated firmware.
#[derive(Debug, Clone, PartialEq)]
pub struct FirmwareConfig {
    pub roll_attitude: PidGains,
    pub pitch_attitude: PidGains,
    pub yaw_attitude: PidGains,
    pub roll_rate: PidGains,
    pub pitch_rate: PidGains,
    pub yaw_rate: PidGains,
    /// No setpoint for this long: level attitude, thrust kept, s.
    pub watchdog_stabilize_s: f64,
    /// No setpoint for this long: motors off and the supervisor locked, s.
    pub watchdog_shutdown_s: f64,
}

impl Default for FirmwareConfig {
    fn default() -> Self {
        Self {
            roll_attitude: pid(6.0, 3.0, 0.0, 20.0, None),
            pitch_attitude: pid(6.0, 3.0, 0.0, 20.0, None),
            yaw_attitude: pid(6.0, 1.0, 0.35, 360.0, None),
            roll_rate: pid(250.0, 500.0, 2.5, 33.3, Some(30.0)),
            pitch_rate: pid(250.0, 500.0, 2.5, 33.3, Some(30.0)),
            yaw_rate: pid(120.0, 16.7, 0.0, 166.7, Some(30.0)),
            watchdog_stabilize_s: 0.5,
            watchdog_shutdown_s: 2.0,
        }
    }
}

#[derive(Debug, Clone, Copy, Default)]
struct Pid {
    integ: f64,
    prev_err: Option<f64>,
    deriv: f64,
}

impl Pid {
    fn update(&mut self, g: &PidGains, err: f64, dt: f64) -> f64 {
        self.integ = (self.integ + err * dt).clamp(-g.i_limit, g.i_limit);
        let raw = self.prev_err.map_or(0.0, |p| (err - p) / dt);
        self.prev_err = Some(err);
        self.deriv = match g.d_cutoff_hz {
            Some(fc) => {
                let rc = 1.0 / (std::f64::consts::TAU * fc);
                self.deriv + dt / (dt + rc) * (raw - self.deriv)
            }
            None => raw,
        };
        g.kp * err + g.ki * self.integ + g.kd * self.deriv
    }
}

/// Why the motors are off (or not).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SupervisorState {
    /// Not armed: motors off whatever is commanded.
    Disarmed,
    Armed,
    /// Emergency stop received: locked until reboot.
    EmergencyStopped,
    /// The commander watchdog cut the motors: locked until reboot.
    WatchdogLocked,
}

/// The firmware of one simulated Crazyflie.
#[derive(Debug, Clone)]
pub struct Firmware {
    cfg: FirmwareConfig,
    supervisor: SupervisorState,
    thrust_locked: bool,
    setpoint: AttitudeThrust,
    last_setpoint_s: Option<f64>,
    stabilized: bool,
    desired_yaw_rad: f64,
    att: [Pid; 3],
    rate: [Pid; 3],
    /// Signs of roll, pitch and yaw moments per rotor (taco_sim's rotor order).
    mix: [[f64; 3]; 4],
    watchdog_stabilized_at_s: Option<f64>,
}

impl Firmware {
    pub fn new(cfg: FirmwareConfig, params: &VehicleParams) -> Self {
        let mix = std::array::from_fn(|i| {
            let [x, y, _] = params.rotor_pos_body_m[i];
            [y.signum(), -x.signum(), params.rotor_dir[i].signum()]
        });
        Self {
            cfg,
            supervisor: SupervisorState::Disarmed,
            thrust_locked: true,
            setpoint: AttitudeThrust::from_rpyt(&RpytSetpoint::ZERO),
            last_setpoint_s: None,
            stabilized: false,
            desired_yaw_rad: 0.0,
            att: Default::default(),
            rate: Default::default(),
            mix,
            watchdog_stabilized_at_s: None,
        }
    }

    pub fn supervisor(&self) -> SupervisorState {
        self.supervisor
    }

    pub fn thrust_locked(&self) -> bool {
        self.thrust_locked
    }

    /// When the watchdog last levelled the vehicle, s.
    pub fn watchdog_stabilized_at_s(&self) -> Option<f64> {
        self.watchdog_stabilized_at_s
    }

    pub fn config(&self) -> &FirmwareConfig {
        &self.cfg
    }

    /// An RPYT setpoint arrives at `t_s`.
    pub fn on_rpyt(&mut self, sp: &RpytSetpoint, t_s: f64) {
        if sp.thrust_cmd == 0 {
            self.thrust_locked = false;
        }
        let mut a = AttitudeThrust::from_rpyt(sp);
        if self.thrust_locked {
            a.thrust_n = 0.0;
        }
        self.setpoint = a;
        self.last_setpoint_s = Some(t_s);
    }

    /// The generic stop setpoint: no thrust.
    pub fn on_stop(&mut self, t_s: f64) {
        self.setpoint = AttitudeThrust::from_rpyt(&RpytSetpoint::ZERO);
        self.last_setpoint_s = Some(t_s);
    }

    pub fn on_arming_request(&mut self, arm: bool) {
        if matches!(
            self.supervisor,
            SupervisorState::Disarmed | SupervisorState::Armed
        ) {
            self.supervisor = if arm {
                SupervisorState::Armed
            } else {
                SupervisorState::Disarmed
            };
        }
    }

    pub fn on_emergency_stop(&mut self) {
        self.supervisor = SupervisorState::EmergencyStopped;
    }

    /// Parameter writes `pid_attitude.{roll,pitch}_kp`, `pid_rate.{roll,pitch}_kp`.
    pub fn on_attitude_pid(&mut self, p: &AttitudePid) {
        self.cfg.roll_attitude.kp = p.attitude_kp;
        self.cfg.pitch_attitude.kp = p.attitude_kp;
        self.cfg.roll_rate.kp = p.rate_kp;
        self.cfg.pitch_rate.kp = p.rate_kp;
    }

    /// One control tick at `t_s` of length `dt_s` on the true `state`: per-motor thrusts in
    /// taco_sim's rotor order (each from its PWM ratio through `motor_force`), N.
    pub fn step(
        &mut self,
        t_s: f64,
        dt_s: f64,
        state: &VehicleState,
        motor_force: impl Fn(f64) -> f64,
    ) -> [f64; 4] {
        let off = [0.0; 4];
        if self.supervisor != SupervisorState::Armed {
            self.reset(state);
            return off;
        }
        let Some(last) = self.last_setpoint_s else {
            self.reset(state);
            return off;
        };
        let idle_s = t_s - last;
        let mut sp = self.setpoint;
        if idle_s > self.cfg.watchdog_shutdown_s {
            self.supervisor = SupervisorState::WatchdogLocked;
            self.reset(state);
            return off;
        }
        if idle_s > self.cfg.watchdog_stabilize_s {
            if !self.stabilized {
                self.stabilized = true;
                self.watchdog_stabilized_at_s = Some(t_s);
            }
            sp.roll_rad = 0.0;
            sp.pitch_rad = 0.0;
            sp.yaw_rate_rad_s = 0.0;
        } else {
            self.stabilized = false;
        }
        if sp.thrust_n <= 0.0 {
            self.reset(state);
            return off;
        }
        let [roll, pitch, yaw] = euler_zyx(state.quat_xyzw);
        self.desired_yaw_rad = wrap_pi(self.desired_yaw_rad + sp.yaw_rate_rad_s * dt_s);
        let c = &self.cfg;
        let err_deg = [
            rad_to_deg(sp.roll_rad - roll),
            rad_to_deg(sp.pitch_rad - pitch),
            rad_to_deg(wrap_pi(self.desired_yaw_rad - yaw)),
        ];
        let rate_des = [
            self.att[0].update(&c.roll_attitude, err_deg[0], dt_s),
            self.att[1].update(&c.pitch_attitude, err_deg[1], dt_s),
            self.att[2].update(&c.yaw_attitude, err_deg[2], dt_s),
        ];
        let w = state.omega_body_rad_s.map(rad_to_deg);
        let sat = |v: f64| v.clamp(-32767.0, 32767.0);
        let out = [
            sat(self.rate[0].update(&c.roll_rate, rate_des[0] - w[0], dt_s)),
            sat(self.rate[1].update(&c.pitch_rate, rate_des[1] - w[1], dt_s)),
            sat(self.rate[2].update(&c.yaw_rate, rate_des[2] - w[2], dt_s)),
        ];
        // The thrust command the setpoint carried (its force inverted through the map).
        let thrust_pwm = motor_pwm_for_force(sp.thrust_n / 4.0).round();
        let mut pwm: [f64; 4] = std::array::from_fn(|i| {
            let m = self.mix[i];
            thrust_pwm + m[0] * out[0] / 2.0 + m[1] * out[1] / 2.0 + m[2] * out[2]
        });
        // powerDistributionCap: keep the moments, give up thrust above full scale.
        let max = pwm.iter().copied().fold(f64::MIN, f64::max);
        if max > 65535.0 {
            pwm.iter_mut().for_each(|p| *p -= max - 65535.0);
        }
        pwm.map(|p| motor_force(p.clamp(0.0, 65535.0)))
    }

    fn reset(&mut self, state: &VehicleState) {
        self.att = Default::default();
        self.rate = Default::default();
        self.desired_yaw_rad = euler_zyx(state.quat_xyzw)[2];
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::units::{AttitudeThrust, motor_force_n};

    fn fw() -> (Firmware, VehicleState) {
        let p = VehicleParams::crazyflie();
        (
            Firmware::new(FirmwareConfig::default(), &p),
            VehicleState::hover_at(&p, [0.0, 0.0, 1.0]),
        )
    }

    fn hover_sp() -> RpytSetpoint {
        AttitudeThrust {
            roll_rad: 0.0,
            pitch_rad: 0.0,
            yaw_rate_rad_s: 0.0,
            thrust_n: 0.03 * 9.81,
        }
        .to_rpyt()
    }

    #[test]
    fn needs_arming_and_thrust_unlock() {
        let (mut f, s) = fw();
        f.on_rpyt(&hover_sp(), 0.0);
        assert_eq!(f.step(0.0, 0.002, &s, motor_force_n), [0.0; 4], "not armed");
        f.on_arming_request(true);
        assert_eq!(
            f.step(0.0, 0.002, &s, motor_force_n),
            [0.0; 4],
            "thrust locked"
        );
        f.on_rpyt(&RpytSetpoint::ZERO, 0.01);
        assert!(!f.thrust_locked());
        f.on_rpyt(&hover_sp(), 0.02);
        let m = f.step(0.02, 0.002, &s, motor_force_n);
        let total: f64 = m.iter().sum();
        assert!((total - 0.03 * 9.81).abs() < 1e-4, "{m:?}");
    }

    #[test]
    fn mixer_signs_give_right_handed_moments() {
        let p = VehicleParams::crazyflie();
        let (mut f, s) = fw();
        f.on_arming_request(true);
        f.on_rpyt(&RpytSetpoint::ZERO, 0.0);
        // Roll right (+), pitch nose down (+), yaw clockwise (legacy +) setpoints.
        for (sp, axis, sign) in [
            (
                RpytSetpoint {
                    roll_deg: 10.0,
                    ..hover_sp()
                },
                0,
                1.0,
            ),
            (
                RpytSetpoint {
                    pitch_deg: 10.0,
                    ..hover_sp()
                },
                1,
                1.0,
            ),
            (
                RpytSetpoint {
                    yaw_rate_deg_s: 90.0,
                    ..hover_sp()
                },
                2,
                -1.0,
            ),
        ] {
            let mut f = f.clone();
            f.on_rpyt(&sp, 0.0);
            let m = f.step(0.002, 0.002, &s, motor_force_n);
            let omega = m.map(|fi| (fi / p.k_eta).sqrt());
            let (_, moment) = p.thrust_moment_from_rotor_speeds(omega);
            assert!(moment[axis] * sign > 0.0, "axis {axis}: {moment:?}");
        }
    }

    #[test]
    fn watchdog_levels_then_locks() {
        let (mut f, s) = fw();
        f.on_arming_request(true);
        f.on_rpyt(&RpytSetpoint::ZERO, 0.0);
        f.on_rpyt(
            &RpytSetpoint {
                roll_deg: 20.0,
                ..hover_sp()
            },
            0.0,
        );
        let tilted = f.clone().step(0.1, 0.002, &s, motor_force_n);
        let level = f.step(0.6, 0.002, &s, motor_force_n);
        assert_ne!(tilted, level);
        assert_eq!(f.watchdog_stabilized_at_s(), Some(0.6));
        let sum: f64 = level.iter().sum();
        assert!(sum > 0.2, "thrust kept while levelling");
        assert_eq!(f.step(2.1, 0.002, &s, motor_force_n), [0.0; 4]);
        assert_eq!(f.supervisor(), SupervisorState::WatchdogLocked);
        f.on_arming_request(true);
        f.on_rpyt(&hover_sp(), 2.2);
        assert_eq!(f.step(2.2, 0.002, &s, motor_force_n), [0.0; 4], "locked");
    }

    #[test]
    fn emergency_stop_locks() {
        let (mut f, s) = fw();
        f.on_arming_request(true);
        f.on_rpyt(&RpytSetpoint::ZERO, 0.0);
        f.on_rpyt(&hover_sp(), 0.0);
        f.on_emergency_stop();
        assert_eq!(f.step(0.01, 0.002, &s, motor_force_n), [0.0; 4]);
        f.on_arming_request(true);
        assert_eq!(f.supervisor(), SupervisorState::EmergencyStopped);
    }
}
