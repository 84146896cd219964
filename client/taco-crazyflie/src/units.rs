//! Every unit and sign convention between the bridge (SI units, right-handed frames, z up,
//! quaternions x y z w `world_from_body`) and the Crazyflie's wire formats. Nothing else in
//! the crate converts units.
//!
//! # Thrust command ↔ newtons
//!
//! The RPYT commander's thrust is a 16-bit command that the stock PID controller
//! (`stabilizer.controller = 1`) passes to every motor as its PWM ratio (plus the attitude
//! corrections, which sum to zero). Per motor, the force is Förster's static identification of
//! the Crazyflie 2.0 with stock motors and propellers (J. Förster, "System Identification of
//! the Crazyflie 2.0 Nano Quadrocopter", ETH Zürich BSc thesis, 2015; the same coefficients are
//! used by Crazyswarm's simulators, gym-pybullet-drones and others):
//!
//! f(pwm) = 2.130295e-11 · pwm² + 1.032633e-6 · pwm + 5.484560e-4  [N],  pwm ∈ [0, 65535]
//!
//! so the collective thrust is 4 · f(cmd). Assumptions: a full battery (the map was identified
//! on a bench supply; a sagging battery gives less thrust for the same command, which the
//! position loop's z error absorbs), no thrust-upgrade kit, the PID controller. The firmware
//! forces commands below [`MIN_THRUST_CMD`] to 0 and caps them at [`MAX_THRUST_CMD`].
//!
//! # RPYT sign conventions (`crazyflie-lib` `Commander::setpoint_rpyt` arguments)
//!
//! - `roll_deg`, `pitch_deg`: the right-handed Z-Y-X Euler angles of the desired attitude
//!   relative to the vehicle's own heading: positive pitch tilts the nose down (thrust towards
//!   body +x), positive roll tilts thrust towards −y. (crazyflie-lib negates pitch on the wire
//!   and the firmware compares it with its legacy, inverted pitch estimate: the two cancel.)
//! - `yaw_rate_deg_s`: the legacy RPYT decoder negates it (`attitudeRate.yaw = -values->yaw`),
//!   so a positive argument turns clockwise seen from above: ψ̇ = −yaw_rate_deg_s.
//! - Thrust: see above.
//!
//! # State estimate log (`stateEstimateZ`)
//!
//! Position in mm, velocity in mm/s (world frame), attitude as the firmware's 32-bit
//! compressed quaternion (x y z w), body rates in mrad/s with the pitch rate negated (legacy
//! frame: `ratePitch = -gyro.y`).

/// Standard gravity used throughout (the simulator's value), m/s².
pub const GRAVITY_M_S2: f64 = taco_sim::params::GRAVITY_M_S2;

/// Largest 16-bit thrust command.
pub const FULL_SCALE_THRUST_CMD: u16 = u16::MAX;
/// The RPYT decoder caps thrust here (`MAX_THRUST` in `crtp_commander_rpyt.c`).
pub const MAX_THRUST_CMD: u16 = 60_000;
/// Commands below this are zero thrust (`MIN_THRUST`).
pub const MIN_THRUST_CMD: u16 = 1_000;

/// Förster 2015, per motor: f = A2·pwm² + A1·pwm + A0, N.
pub const MOTOR_A2: f64 = 2.130295e-11;
pub const MOTOR_A1: f64 = 1.032633e-6;
pub const MOTOR_A0: f64 = 5.484560e-4;

pub fn deg_to_rad(deg: f64) -> f64 {
    deg.to_radians()
}

pub fn rad_to_deg(rad: f64) -> f64 {
    rad.to_degrees()
}

/// Wraps an angle to (−π, π].
pub fn wrap_pi(a_rad: f64) -> f64 {
    let w = a_rad.rem_euclid(std::f64::consts::TAU);
    if w > std::f64::consts::PI {
        w - std::f64::consts::TAU
    } else {
        w
    }
}

/// One motor's static thrust at a PWM ratio (0 at 0: the fit's offset is not a force of a
/// stopped motor), N.
pub fn motor_force_n(pwm: f64) -> f64 {
    if pwm <= 0.0 {
        return 0.0;
    }
    let p = pwm.min(f64::from(FULL_SCALE_THRUST_CMD));
    (MOTOR_A2 * p + MOTOR_A1) * p + MOTOR_A0
}

/// The PWM ratio at which one motor gives `force_n` (0 below the fit's offset, full scale
/// above its maximum), not rounded.
pub fn motor_pwm_for_force(force_n: f64) -> f64 {
    if force_n.is_nan() || force_n <= MOTOR_A0 {
        return 0.0;
    }
    let disc = MOTOR_A1 * MOTOR_A1 + 4.0 * MOTOR_A2 * (force_n - MOTOR_A0);
    let pwm = (-MOTOR_A1 + disc.sqrt()) / (2.0 * MOTOR_A2);
    pwm.min(f64::from(FULL_SCALE_THRUST_CMD))
}

/// Collective thrust of all four motors at thrust command `cmd`, N.
pub fn thrust_cmd_to_newtons(cmd: u16) -> f64 {
    4.0 * motor_force_n(f64::from(cmd))
}

/// The thrust command for a collective thrust, rounded and limited to `[0, MAX_THRUST_CMD]`;
/// NaN gives 0.
pub fn newtons_to_thrust_cmd(thrust_n: f64) -> u16 {
    let pwm = motor_pwm_for_force(thrust_n / 4.0).round();
    pwm.clamp(0.0, f64::from(MAX_THRUST_CMD)) as u16
}

/// Largest collective thrust the bridge can command, N.
pub fn max_thrust_n() -> f64 {
    thrust_cmd_to_newtons(MAX_THRUST_CMD)
}

/// An RPYT setpoint exactly as `crazyflie-lib`'s `Commander::setpoint_rpyt` takes it (see the
/// module docs for the sign conventions).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RpytSetpoint {
    pub roll_deg: f32,
    pub pitch_deg: f32,
    /// Legacy sign: positive is clockwise seen from above.
    pub yaw_rate_deg_s: f32,
    pub thrust_cmd: u16,
}

impl RpytSetpoint {
    /// Level, no thrust: the thrust-unlock setpoint, and what the bridge sends on the ground.
    pub const ZERO: Self = Self {
        roll_deg: 0.0,
        pitch_deg: 0.0,
        yaw_rate_deg_s: 0.0,
        thrust_cmd: 0,
    };
}

/// The same setpoint in the bridge's units: right-handed angles, yaw rate about world +z.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AttitudeThrust {
    pub roll_rad: f64,
    pub pitch_rad: f64,
    pub yaw_rate_rad_s: f64,
    pub thrust_n: f64,
}

impl AttitudeThrust {
    /// To the wire form (thrust rounded and limited, angles to f32).
    pub fn to_rpyt(&self) -> RpytSetpoint {
        RpytSetpoint {
            roll_deg: rad_to_deg(self.roll_rad) as f32,
            pitch_deg: rad_to_deg(self.pitch_rad) as f32,
            yaw_rate_deg_s: (-rad_to_deg(self.yaw_rate_rad_s)) as f32,
            thrust_cmd: newtons_to_thrust_cmd(self.thrust_n),
        }
    }

    /// What the firmware makes of a wire setpoint (thrust below `MIN_THRUST_CMD` is 0).
    pub fn from_rpyt(sp: &RpytSetpoint) -> Self {
        let cmd = if sp.thrust_cmd < MIN_THRUST_CMD {
            0
        } else {
            sp.thrust_cmd.min(MAX_THRUST_CMD)
        };
        Self {
            roll_rad: deg_to_rad(f64::from(sp.roll_deg)),
            pitch_rad: deg_to_rad(f64::from(sp.pitch_deg)),
            yaw_rate_rad_s: -deg_to_rad(f64::from(sp.yaw_rate_deg_s)),
            thrust_n: thrust_cmd_to_newtons(cmd),
        }
    }
}

/// The firmware's `quatcompress` (`quatcompress.h`): the largest component's index in the top
/// two bits, the other three as sign + 9-bit magnitude scaled by 1/√2, in index order, the
/// largest component made positive. Used by tests and the simulated vehicle's log.
pub fn quat_compress(q_xyzw: [f64; 4]) -> u32 {
    let n = q_xyzw.iter().map(|c| c * c).sum::<f64>().sqrt();
    let q = if n > 0.0 && n.is_finite() {
        q_xyzw.map(|c| c / n)
    } else {
        [0.0, 0.0, 0.0, 1.0]
    };
    let mut largest = 0;
    for i in 1..4 {
        if q[i].abs() > q[largest].abs() {
            largest = i;
        }
    }
    let negate = q[largest] < 0.0;
    let mut comp = largest as u32;
    for (i, c) in q.iter().enumerate() {
        if i != largest {
            let neg = (*c < 0.0) ^ negate;
            let mag = (511.0 * c.abs() / std::f64::consts::FRAC_1_SQRT_2 + 0.5) as u32;
            comp = (comp << 10) | (u32::from(neg) << 9) | mag.min(511);
        }
    }
    comp
}

/// The firmware's `quatdecompress`: x y z w, unit norm.
pub fn quat_decompress(comp: u32) -> [f64; 4] {
    let largest = (comp >> 30) as usize;
    let mut c = comp;
    let mut q = [0.0; 4];
    let mut sum_sq = 0.0;
    for i in (0..4).rev() {
        if i != largest {
            let mag = f64::from(c & 511);
            let neg = (c >> 9) & 1 == 1;
            c >>= 10;
            let v = std::f64::consts::FRAC_1_SQRT_2 * mag / 511.0;
            q[i] = if neg { -v } else { v };
            sum_sq += v * v;
        }
    }
    q[largest] = (1.0 - sum_sq).max(0.0).sqrt();
    q
}

/// One sample of the `stateEstimateZ` log group in its wire units.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct StateEstimateZ {
    pub x_mm: i16,
    pub y_mm: i16,
    pub z_mm: i16,
    pub vx_mm_s: i16,
    pub vy_mm_s: i16,
    pub vz_mm_s: i16,
    pub quat: u32,
    pub rate_roll_mrad_s: i16,
    /// Legacy sign: −gyro.y.
    pub rate_pitch_mrad_s: i16,
    pub rate_yaw_mrad_s: i16,
}

/// A state estimate in the bridge's units.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StateSi {
    pub pos_world_m: [f64; 3],
    pub vel_world_m_s: [f64; 3],
    pub quat_xyzw: [f64; 4],
    pub omega_body_rad_s: [f64; 3],
}

fn to_i16_milli(v: f64) -> i16 {
    (v * 1e3)
        .round()
        .clamp(f64::from(i16::MIN), f64::from(i16::MAX)) as i16
}

impl StateEstimateZ {
    pub fn to_si(&self) -> StateSi {
        let m = |v: i16| f64::from(v) * 1e-3;
        StateSi {
            pos_world_m: [m(self.x_mm), m(self.y_mm), m(self.z_mm)],
            vel_world_m_s: [m(self.vx_mm_s), m(self.vy_mm_s), m(self.vz_mm_s)],
            quat_xyzw: quat_decompress(self.quat),
            omega_body_rad_s: [
                m(self.rate_roll_mrad_s),
                -m(self.rate_pitch_mrad_s),
                m(self.rate_yaw_mrad_s),
            ],
        }
    }

    /// What the firmware logs for a state (values beyond ±32.767 saturate).
    pub fn from_si(s: &StateSi) -> Self {
        Self {
            x_mm: to_i16_milli(s.pos_world_m[0]),
            y_mm: to_i16_milli(s.pos_world_m[1]),
            z_mm: to_i16_milli(s.pos_world_m[2]),
            vx_mm_s: to_i16_milli(s.vel_world_m_s[0]),
            vy_mm_s: to_i16_milli(s.vel_world_m_s[1]),
            vz_mm_s: to_i16_milli(s.vel_world_m_s[2]),
            quat: quat_compress(s.quat_xyzw),
            rate_roll_mrad_s: to_i16_milli(s.omega_body_rad_s[0]),
            rate_pitch_mrad_s: to_i16_milli(-s.omega_body_rad_s[1]),
            rate_yaw_mrad_s: to_i16_milli(s.omega_body_rad_s[2]),
        }
    }
}

/// External position for `send_external_position`/`send_external_pose` (f32 on the wire).
pub fn pose_to_wire(pos_world_m: [f64; 3], quat_xyzw: [f64; 4]) -> ([f32; 3], [f32; 4]) {
    (pos_world_m.map(|v| v as f32), quat_xyzw.map(|v| v as f32))
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    #[test]
    fn thrust_map_matches_forster_and_hover() {
        // Per motor at full scale: 2.130295e-11·65535² + 1.032633e-6·65535 + 5.48456e-4.
        let full = 4.0 * (2.130295e-11 * 65535f64.powi(2) + 1.032633e-6 * 65535.0 + 5.48456e-4);
        assert!((thrust_cmd_to_newtons(65535) - full).abs() < 1e-12);
        assert!((full - 0.6397).abs() < 1e-3, "{full}");
        assert_eq!(thrust_cmd_to_newtons(0), 0.0);
        // A 30 g Crazyflie hovers near 38 000 (≈ 58 % of full scale), as flown in practice.
        let hover = newtons_to_thrust_cmd(0.03 * GRAVITY_M_S2);
        assert!((37_000..39_500).contains(&hover), "{hover}");
        // Limits.
        assert_eq!(newtons_to_thrust_cmd(10.0), MAX_THRUST_CMD);
        assert_eq!(newtons_to_thrust_cmd(-1.0), 0);
        assert_eq!(newtons_to_thrust_cmd(f64::NAN), 0);
        assert_eq!(newtons_to_thrust_cmd(f64::INFINITY), MAX_THRUST_CMD);
        assert!(thrust_cmd_to_newtons(MAX_THRUST_CMD) > 0.55);
    }

    #[test]
    fn angles() {
        assert!((deg_to_rad(180.0) - std::f64::consts::PI).abs() < 1e-15);
        assert!((rad_to_deg(std::f64::consts::FRAC_PI_2) - 90.0).abs() < 1e-12);
        assert!((wrap_pi(3.0 * std::f64::consts::PI) - std::f64::consts::PI).abs() < 1e-12);
        assert!((wrap_pi(-0.5) + 0.5).abs() < 1e-15);
        assert!((wrap_pi(7.0) - (7.0 - std::f64::consts::TAU)).abs() < 1e-12);
    }

    #[test]
    fn rpyt_signs() {
        let a = AttitudeThrust {
            roll_rad: 0.1,
            pitch_rad: -0.2,
            yaw_rate_rad_s: 0.5,
            thrust_n: 0.3,
        };
        let w = a.to_rpyt();
        assert!((f64::from(w.roll_deg) - 5.729578).abs() < 1e-4);
        assert!((f64::from(w.pitch_deg) + 11.459156).abs() < 1e-4);
        // Counter-clockwise (positive about +z) is a negative legacy yaw rate.
        assert!((f64::from(w.yaw_rate_deg_s) + 28.647890).abs() < 1e-4);
        // Thrust below MIN_THRUST is no thrust for the firmware.
        let low = RpytSetpoint {
            thrust_cmd: 999,
            ..RpytSetpoint::ZERO
        };
        assert_eq!(AttitudeThrust::from_rpyt(&low).thrust_n, 0.0);
        let high = RpytSetpoint {
            thrust_cmd: 65_000,
            ..RpytSetpoint::ZERO
        };
        assert_eq!(
            AttitudeThrust::from_rpyt(&high).thrust_n,
            thrust_cmd_to_newtons(MAX_THRUST_CMD)
        );
    }

    #[test]
    fn quaternion_compression_matches_crazyflie_lib() {
        // crazyflie-lib's compress_quaternion (commander.rs) on the identity: index 3, zeros.
        assert_eq!(quat_compress([0.0, 0.0, 0.0, 1.0]), 3 << 30);
        assert_eq!(quat_decompress(3 << 30), [0.0, 0.0, 0.0, 1.0]);
        // −q is the same rotation and compresses the same.
        let q = [0.1, -0.3, 0.2, 0.927_361_849_549_570_4];
        assert_eq!(quat_compress(q), quat_compress(q.map(|c| -c)));
    }

    #[test]
    fn state_log_decodes_with_legacy_pitch_rate() {
        let z = StateEstimateZ {
            x_mm: 1000,
            y_mm: -250,
            z_mm: 500,
            vx_mm_s: 10,
            vy_mm_s: 0,
            vz_mm_s: -20,
            quat: 3 << 30,
            rate_roll_mrad_s: 100,
            rate_pitch_mrad_s: 200,
            rate_yaw_mrad_s: -300,
        };
        let s = z.to_si();
        assert_eq!(s.pos_world_m, [1.0, -0.25, 0.5]);
        assert_eq!(s.vel_world_m_s, [0.01, 0.0, -0.02]);
        assert_eq!(s.omega_body_rad_s, [0.1, -0.2, -0.3]);
        assert_eq!(StateEstimateZ::from_si(&s), z);
    }

    fn unit_quat() -> impl Strategy<Value = [f64; 4]> {
        prop::array::uniform4(-1.0f64..1.0)
            .prop_filter("non-degenerate", |q| {
                q.iter().map(|c| c * c).sum::<f64>() > 1e-3
            })
            .prop_map(|q| {
                let n = q.iter().map(|c| c * c).sum::<f64>().sqrt();
                q.map(|c| c / n)
            })
    }

    proptest! {
        #[test]
        fn thrust_cmd_roundtrip(cmd in MIN_THRUST_CMD..=MAX_THRUST_CMD) {
            prop_assert_eq!(newtons_to_thrust_cmd(thrust_cmd_to_newtons(cmd)), cmd);
        }

        #[test]
        fn newtons_roundtrip_within_one_step(n in 0.01f64..0.55) {
            let cmd = newtons_to_thrust_cmd(n);
            let back = thrust_cmd_to_newtons(cmd);
            // One command step is < 2e-5 N around hover.
            prop_assert!((back - n).abs() < 2e-5, "{} N -> {} -> {} N", n, cmd, back);
            prop_assert!(thrust_cmd_to_newtons(cmd.saturating_add(1)) >= back);
        }

        #[test]
        fn degrees_roundtrip(r in -10.0f64..10.0) {
            prop_assert!((deg_to_rad(rad_to_deg(r)) - r).abs() < 1e-12);
        }

        #[test]
        fn rpyt_roundtrip(roll in -0.6f64..0.6, pitch in -0.6f64..0.6, yr in -3.0f64..3.0, t in 0.05f64..0.5) {
            let a = AttitudeThrust { roll_rad: roll, pitch_rad: pitch, yaw_rate_rad_s: yr, thrust_n: t };
            let b = AttitudeThrust::from_rpyt(&a.to_rpyt());
            prop_assert!((a.roll_rad - b.roll_rad).abs() < 1e-6);
            prop_assert!((a.pitch_rad - b.pitch_rad).abs() < 1e-6);
            prop_assert!((a.yaw_rate_rad_s - b.yaw_rate_rad_s).abs() < 1e-6);
            prop_assert!((a.thrust_n - b.thrust_n).abs() < 2e-5);
        }

        #[test]
        fn quaternion_roundtrip(q in unit_quat()) {
            let d = quat_decompress(quat_compress(q));
            // Same rotation up to sign, within the 9-bit resolution.
            let dot: f64 = q.iter().zip(&d).map(|(a, b)| a * b).sum();
            prop_assert!(dot.abs() > 1.0 - 2e-5, "{:?} -> {:?}", q, d);
            let n: f64 = d.iter().map(|c| c * c).sum();
            prop_assert!((n - 1.0).abs() < 1e-9);
        }
    }
}
