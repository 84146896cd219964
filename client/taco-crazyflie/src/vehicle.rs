//! The vehicle interface the bridge flies: a real Crazyflie ([`crate::crazyflie`]) or a
//! simulated one ([`crate::sim_vehicle`]). Every method is called from the 100 Hz control
//! loop and must return at once: implementations hand work to their own tasks (radio I/O,
//! parameter writes) and never wait on the link.

use crate::units::RpytSetpoint;

/// The vehicle's own state estimate, in the bridge's units (see [`crate::units`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StateEstimate {
    pub pos_world_m: [f64; 3],
    pub vel_world_m_s: [f64; 3],
    /// world_from_body, x y z w.
    pub quat_xyzw: [f64; 4],
    pub omega_body_rad_s: [f64; 3],
}

impl From<crate::units::StateSi> for StateEstimate {
    fn from(s: crate::units::StateSi) -> Self {
        Self {
            pos_world_m: s.pos_world_m,
            vel_world_m_s: s.vel_world_m_s,
            quat_xyzw: s.quat_xyzw,
            omega_body_rad_s: s.omega_body_rad_s,
        }
    }
}

impl StateEstimate {
    pub fn is_finite(&self) -> bool {
        self.pos_world_m
            .iter()
            .chain(&self.vel_world_m_s)
            .chain(&self.quat_xyzw)
            .chain(&self.omega_body_rad_s)
            .all(|v| v.is_finite())
    }
}

/// The latest estimate and how long ago it arrived, s.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StateSample {
    pub state: StateEstimate,
    pub age_s: f64,
}

/// An external position (and optionally attitude) measurement for the vehicle's estimator,
/// e.g. from motion capture.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ExternalPose {
    pub pos_world_m: [f64; 3],
    /// world_from_body x y z w; `None` sends position only (`send_external_position`).
    pub quat_xyzw: Option<[f64; 4]>,
}

/// Whether commands can still reach the vehicle.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum LinkStatus {
    Up,
    /// The link is closed (radio gone, no acknowledgements until the link's timeout).
    Lost(String),
}

/// Gains of the onboard attitude (angle) and rate PID loops for roll and pitch, in the
/// firmware's units (`pid_attitude.{roll,pitch}_kp` in (deg/s)/deg, `pid_rate.{roll,pitch}_kp`
/// in PWM per deg/s). See [`crate::position::map_attitude_gains`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AttitudePid {
    pub attitude_kp: f64,
    pub rate_kp: f64,
}

/// A Crazyflie, real or simulated.
pub trait Vehicle: Send {
    /// The most recent state estimate (`None` before the first one).
    fn latest_state(&mut self) -> Option<StateSample>;
    /// Queues an RPYT setpoint.
    fn send_setpoint(&mut self, sp: RpytSetpoint);
    /// Queues the arming request (the supervisor's; thrust is unlocked by a zero setpoint).
    fn arm(&mut self);
    /// Queues a stop setpoint and a disarm request: motors off, the normal end of a flight.
    fn stop_motors(&mut self);
    /// Queues the emergency stop: motors off at once, the supervisor locks until reboot.
    fn emergency_stop(&mut self);
    /// Queues an external pose for the vehicle's estimator.
    fn forward_pose(&mut self, pose: &ExternalPose);
    /// Queues onboard attitude-loop gains (parameter writes; applied some time later).
    fn set_attitude_pid(&mut self, pid: AttitudePid);
    fn link(&self) -> LinkStatus;
    /// The vehicle's mass as the bridge should assume it, kg.
    fn mass_kg(&self) -> f64;
}
