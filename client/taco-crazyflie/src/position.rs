//! The geometric (Lee) position loop of the simulator's SE(3) controller
//! ([`taco_sim::control::se3_control`], RotorPy's `SE3Control`), cut at the attitude: the
//! desired force F = m (a_r − k_p e_x − k_v e_v + g e_3), the collective thrust F · R e_3 and
//! the desired thrust direction b_3d = F/|F|, expressed as the roll and pitch the onboard
//! attitude controller tracks, plus a yaw rate. The tests check it against `se3_control`.
//!
//! # What the 8 TACO gains mean on the vehicle
//!
//! - k_p, k_v (per axis) are applied exactly as in the simulator, every control step, on the
//!   laptop.
//! - k_R, k_Ω are the attitude and body-rate gains of the simulator's inner loop. On the
//!   Crazyflie that loop is the firmware's cascaded PID (attitude at 500 Hz → body rates at
//!   500 Hz → motor mixing), which the RPYT commander feeds. By default (`AttitudeGains::Off`)
//!   they are **not applied**: the firmware keeps its own PID gains and the tuned k_R, k_Ω
//!   are only logged. With `AttitudeGains::MapToPid` the bridge maps them onto the firmware's
//!   roll/pitch PID proportional gains ([`map_attitude_gains`], a linearisation about hover)
//!   and writes the four parameters from a separate task (never the control loop), limited to
//!   a safe range; yaw keeps its firmware gains.

use taco_core::Gains;
use taco_sim::params::VehicleParams;
use taco_sim::traj::ControlReference;

use crate::units::{self, AttitudeThrust, GRAVITY_M_S2};
use crate::vehicle::{AttitudePid, StateEstimate};

/// Settings of the position loop.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PositionLoopConfig {
    pub mass_kg: f64,
    /// The commanded tilt is limited to this, rad.
    pub max_tilt_cmd_rad: f64,
    /// Yaw is commanded as a rate: ψ̇_r + k_yaw · (ψ_r − ψ), 1/s.
    pub yaw_kp_1_s: f64,
    pub max_yaw_rate_rad_s: f64,
    /// The commanded thrust is limited to this, N.
    pub max_thrust_n: f64,
}

impl PositionLoopConfig {
    pub fn crazyflie(mass_kg: f64) -> Self {
        Self {
            mass_kg,
            max_tilt_cmd_rad: 30f64.to_radians(),
            yaw_kp_1_s: 2.0,
            max_yaw_rate_rad_s: 90f64.to_radians(),
            max_thrust_n: units::max_thrust_n(),
        }
    }
}

/// One evaluation of the position loop.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PositionOutput {
    pub command: AttitudeThrust,
    /// x − x_r, m.
    pub pos_err_m: [f64; 3],
    /// v − v_r, m/s.
    pub vel_err_m_s: [f64; 3],
    /// The desired force after the tilt limit, world frame, N.
    pub force_world_n: [f64; 3],
}

/// Columns of `world_from_body` (b1, b2, b3) of a unit quaternion x y z w.
pub fn rotation_columns(q: [f64; 4]) -> [[f64; 3]; 3] {
    let [x, y, z, w] = q;
    [
        [
            1.0 - 2.0 * (y * y + z * z),
            2.0 * (x * y + w * z),
            2.0 * (x * z - w * y),
        ],
        [
            2.0 * (x * y - w * z),
            1.0 - 2.0 * (x * x + z * z),
            2.0 * (y * z + w * x),
        ],
        [
            2.0 * (x * z + w * y),
            2.0 * (y * z - w * x),
            1.0 - 2.0 * (x * x + y * y),
        ],
    ]
}

/// Z-Y-X Euler angles (roll, pitch, yaw) of `world_from_body`, rad.
pub fn euler_zyx(q: [f64; 4]) -> [f64; 3] {
    let [x, y, z, w] = q;
    let roll = (2.0 * (w * x + y * z)).atan2(1.0 - 2.0 * (x * x + y * y));
    let pitch = (2.0 * (w * y - z * x)).clamp(-1.0, 1.0).asin();
    let yaw = (2.0 * (w * z + x * y)).atan2(1.0 - 2.0 * (y * y + z * z));
    [roll, pitch, yaw]
}

/// The quaternion (x y z w) of Z-Y-X Euler angles.
pub fn quat_from_euler_zyx(roll: f64, pitch: f64, yaw: f64) -> [f64; 4] {
    let (sr, cr) = (roll * 0.5).sin_cos();
    let (sp, cp) = (pitch * 0.5).sin_cos();
    let (sy, cy) = (yaw * 0.5).sin_cos();
    [
        sr * cp * cy - cr * sp * sy,
        cr * sp * cy + sr * cp * sy,
        cr * cp * sy - sr * sp * cy,
        cr * cp * cy + sr * sp * sy,
    ]
}

/// Angle between the body z axis and world z, rad.
pub fn tilt_rad(q: [f64; 4]) -> f64 {
    rotation_columns(q)[2][2].clamp(-1.0, 1.0).acos()
}

fn dot(a: &[f64; 3], b: &[f64; 3]) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

/// Roll and pitch (Z-Y-X, relative to the heading `yaw_rad`: what the firmware compares with
/// its estimate) that point the body z axis along `force_world`.
pub fn roll_pitch_for_force(force_world: &[f64; 3], yaw_rad: f64) -> (f64, f64) {
    let (sy, cy) = yaw_rad.sin_cos();
    let fx = cy * force_world[0] + sy * force_world[1];
    let fy = -sy * force_world[0] + cy * force_world[1];
    let fz = force_world[2];
    ((-fy).atan2(fx.hypot(fz)), fx.atan2(fz))
}

/// The position loop (see the module docs).
pub fn position_loop(
    cfg: &PositionLoopConfig,
    gains: &Gains,
    state: &StateEstimate,
    r: &ControlReference,
) -> PositionOutput {
    let m = cfg.mass_kg;
    let ex: [f64; 3] = std::array::from_fn(|k| state.pos_world_m[k] - r.pos_world_m[k]);
    let ev: [f64; 3] = std::array::from_fn(|k| state.vel_world_m_s[k] - r.vel_world_m_s[k]);
    let mut f: [f64; 3] = std::array::from_fn(|k| {
        m * (r.acc_world_m_s2[k] - gains.kp[k] * ex[k] - gains.kv[k] * ev[k])
    });
    f[2] += m * GRAVITY_M_S2;
    // Never ask for a downward force; keep the direction within the tilt limit.
    f[2] = f[2].max(0.1 * m * GRAVITY_M_S2);
    let horiz = f[0].hypot(f[1]);
    let max_horiz = f[2] * cfg.max_tilt_cmd_rad.tan();
    if horiz > max_horiz {
        let s = max_horiz / horiz;
        f[0] *= s;
        f[1] *= s;
    }
    let rot = rotation_columns(state.quat_xyzw);
    let thrust_n = dot(&f, &rot[2]).clamp(0.0, cfg.max_thrust_n);
    let [_, _, yaw] = euler_zyx(state.quat_xyzw);
    let (roll_rad, pitch_rad) = roll_pitch_for_force(&f, yaw);
    let yaw_rate_rad_s = (r.yaw_rate_rad_s + cfg.yaw_kp_1_s * units::wrap_pi(r.yaw_rad - yaw))
        .clamp(-cfg.max_yaw_rate_rad_s, cfg.max_yaw_rate_rad_s);
    PositionOutput {
        command: AttitudeThrust {
            roll_rad,
            pitch_rad,
            yaw_rate_rad_s,
            thrust_n,
        },
        pos_err_m: ex,
        vel_err_m_s: ev,
        force_world_n: f,
    }
}

/// Roll/pitch PID proportional gains equivalent to k_R, k_Ω near hover.
///
/// Near hover the firmware's cascade is θ̈ = c·K_rate·(180/π)·(K_att·(θ_d − θ) − θ̇), with
/// c = 2·a·f′(pwm_hover)/J the angular acceleration per PWM unit of the rate loop's output
/// (the mixer adds ±u/2 to each motor, a = the rotor arm along the rolling axis, f′ the slope
/// of the thrust map at hover). Matching J⁻¹M = −k_R e_R − k_Ω e_ω gives
/// K_rate = k_Ω / (c·180/π) and K_att = k_R / k_Ω. The integral and derivative terms are left
/// at their firmware values. Results are clamped to `[limits.0, limits.1]`.
pub fn map_attitude_gains(
    k_r: f64,
    k_omega: f64,
    params: &VehicleParams,
    limits: &AttitudePidLimits,
) -> AttitudePid {
    let c = pid_output_to_angular_accel(params);
    let rate_kp = k_omega / (c * 180.0 / std::f64::consts::PI);
    let attitude_kp = if k_omega > 0.0 { k_r / k_omega } else { 0.0 };
    AttitudePid {
        attitude_kp: attitude_kp.clamp(limits.attitude_kp.0, limits.attitude_kp.1),
        rate_kp: rate_kp.clamp(limits.rate_kp.0, limits.rate_kp.1),
    }
}

/// Angular acceleration about roll per PWM unit of the rate PID's output at hover, rad/s².
pub fn pid_output_to_angular_accel(params: &VehicleParams) -> f64 {
    let hover_pwm = units::motor_pwm_for_force(params.mass_kg * GRAVITY_M_S2 / 4.0);
    let slope = 2.0 * units::MOTOR_A2 * hover_pwm + units::MOTOR_A1;
    let arm = params.rotor_pos_body_m[0][1].abs();
    2.0 * arm * slope / params.inertia_body_kg_m2[0]
}

/// The range the mapped PID gains are limited to.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AttitudePidLimits {
    pub attitude_kp: (f64, f64),
    pub rate_kp: (f64, f64),
}

impl Default for AttitudePidLimits {
    /// Around the firmware defaults (attitude 6, rate 250) within a factor of about two.
    fn default() -> Self {
        Self {
            attitude_kp: (3.0, 12.0),
            rate_kp: (120.0, 400.0),
        }
    }
}

/// The firmware's default roll/pitch PID proportional gains (platform_defaults_cf2.h).
pub const FIRMWARE_DEFAULT_PID: AttitudePid = AttitudePid {
    attitude_kp: 6.0,
    rate_kp: 250.0,
};

#[cfg(test)]
mod tests {
    use super::*;
    use taco_sim::control::{GainsX4, ReferenceX4, se3_control};
    use taco_sim::dynamics::{Model, StateX4, VehicleState};
    use taco_sim::lanes::{LANES, splat};

    fn state(pos: [f64; 3], vel: [f64; 3], q: [f64; 4]) -> StateEstimate {
        StateEstimate {
            pos_world_m: pos,
            vel_world_m_s: vel,
            quat_xyzw: q,
            omega_body_rad_s: [0.0; 3],
        }
    }

    fn reference(pos: [f64; 3], vel: [f64; 3], acc: [f64; 3], yaw: f64) -> ControlReference {
        ControlReference {
            pos_world_m: pos,
            vel_world_m_s: vel,
            acc_world_m_s2: acc,
            yaw_rad: yaw,
            yaw_rate_rad_s: 0.0,
        }
    }

    fn cfg() -> PositionLoopConfig {
        PositionLoopConfig {
            max_tilt_cmd_rad: 1.4,
            max_thrust_n: 10.0,
            ..PositionLoopConfig::crazyflie(0.03)
        }
    }

    #[test]
    fn matches_the_simulator_controller() {
        let params = VehicleParams::crazyflie();
        let model = Model::new(params.clone(), 0.01, 1).unwrap();
        let gains = Gains::from_array([5.0, 7.0, 12.0, 3.0, 4.5, 8.0, 500.0, 40.0]);
        let cases = [
            (
                [0.1, -0.2, 1.1],
                [0.3, 0.1, -0.2],
                [0.05, -0.02, 0.1, 0.993],
                0.3,
            ),
            (
                [-0.5, 0.4, 0.8],
                [-0.2, 0.4, 0.0],
                [0.0, 0.1, -0.3, 0.948],
                -1.0,
            ),
            ([0.0, 0.0, 1.0], [0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0], 0.0),
        ];
        for (pos, vel, q, yaw_r) in cases {
            let n: f64 = q.iter().map(|c: &f64| c * c).sum::<f64>().sqrt();
            let q = q.map(|c| c / n);
            let st = state(pos, vel, q);
            let r = reference([0.2, 0.1, 1.0], [0.5, -0.3, 0.1], [1.0, 0.5, -0.5], yaw_r);
            let out = position_loop(&cfg(), &gains, &st, &r);
            let mut vs = VehicleState::hover_at(&params, pos);
            vs.vel_world_m_s = vel;
            vs.quat_xyzw = q;
            let sx = StateX4::from_lanes(&[vs; LANES]);
            let rx = ReferenceX4 {
                pos: r.pos_world_m.map(splat),
                vel: r.vel_world_m_s.map(splat),
                acc: r.acc_world_m_s2.map(splat),
                cos_yaw: splat(yaw_r.cos()),
                sin_yaw: splat(yaw_r.sin()),
                yaw_rate: splat(0.0),
            };
            let c = se3_control(&model, &GainsX4::from_lanes(&[gains; LANES]), &sx, &rx);
            let t_sim = c.thrust_n.to_array()[0];
            assert!(
                (out.command.thrust_n - t_sim).abs() < 1e-12,
                "{out:?} vs {t_sim}"
            );
            for k in 0..3 {
                assert!((out.pos_err_m[k] - c.pos_err_m[k].to_array()[0]).abs() < 1e-15);
                assert!((out.vel_err_m_s[k] - c.vel_err_m_s[k].to_array()[0]).abs() < 1e-15);
            }
            // The commanded attitude at the vehicle's heading puts b3 along F.
            let [_, _, yaw] = euler_zyx(q);
            let qd = quat_from_euler_zyx(out.command.roll_rad, out.command.pitch_rad, yaw);
            let b3 = rotation_columns(qd)[2];
            let f = out.force_world_n;
            let fn_ = dot(&f, &f).sqrt();
            for k in 0..3 {
                assert!((b3[k] - f[k] / fn_).abs() < 1e-12, "{b3:?} vs {f:?}");
            }
        }
    }

    #[test]
    fn signs_follow_the_error() {
        let g = Gains::NOMINAL;
        let level = [0.0, 0.0, 0.0, 1.0];
        let r = reference([0.0, 0.0, 1.0], [0.0; 3], [0.0; 3], 0.0);
        // 10 cm behind (−x): pitch forward (nose down, positive).
        let o = position_loop(&cfg(), &g, &state([-0.1, 0.0, 1.0], [0.0; 3], level), &r);
        assert!(o.command.pitch_rad > 0.0 && o.command.roll_rad.abs() < 1e-15);
        // 10 cm to the left (+y): roll right (positive roll tilts thrust to −y).
        let o = position_loop(&cfg(), &g, &state([0.0, 0.1, 1.0], [0.0; 3], level), &r);
        assert!(o.command.roll_rad > 0.0 && o.command.pitch_rad.abs() < 1e-15);
        // Heading 90°: body x is world +y; moving to world +x is moving to body −y: roll right.
        let q90 = quat_from_euler_zyx(0.0, 0.0, std::f64::consts::FRAC_PI_2);
        let r90 = reference(
            [0.0, 0.0, 1.0],
            [0.0; 3],
            [0.0; 3],
            std::f64::consts::FRAC_PI_2,
        );
        let o = position_loop(&cfg(), &g, &state([-0.1, 0.0, 1.0], [0.0; 3], q90), &r90);
        assert!(
            o.command.roll_rad > 0.0 && o.command.pitch_rad.abs() < 1e-12,
            "{o:?}"
        );
        // Below the reference: more than hover thrust; yaw error: turn towards it.
        let o = position_loop(&cfg(), &g, &state([0.0, 0.0, 0.9], [0.0; 3], level), &r);
        assert!(o.command.thrust_n > 0.03 * GRAVITY_M_S2);
        let ry = reference([0.0, 0.0, 1.0], [0.0; 3], [0.0; 3], 0.2);
        let o = position_loop(&cfg(), &g, &state([0.0, 0.0, 1.0], [0.0; 3], level), &ry);
        assert!((o.command.yaw_rate_rad_s - 0.4).abs() < 1e-12);
    }

    #[test]
    fn limits_tilt_thrust_and_yaw_rate() {
        let c = PositionLoopConfig::crazyflie(0.03);
        let level = [0.0, 0.0, 0.0, 1.0];
        let r = reference([0.0, 0.0, 1.0], [0.0; 3], [0.0; 3], 3.0);
        let far = state([-5.0, 3.0, -2.0], [0.0; 3], level);
        let o = position_loop(&c, &Gains::NOMINAL, &far, &r);
        let f = o.force_world_n;
        let tilt = f[0].hypot(f[1]).atan2(f[2]);
        assert!((tilt - c.max_tilt_cmd_rad).abs() < 1e-12);
        assert!(o.command.thrust_n <= c.max_thrust_n);
        assert!((o.command.yaw_rate_rad_s - c.max_yaw_rate_rad_s).abs() < 1e-12);
        // Falling fast from above: never a negative thrust.
        let high = state([0.0, 0.0, 5.0], [0.0, 0.0, 3.0], level);
        let o = position_loop(&c, &Gains::NOMINAL, &high, &r);
        assert!(o.command.thrust_n > 0.0);
    }

    #[test]
    fn euler_roundtrip() {
        for (r, p, y) in [(0.1, -0.2, 0.3), (-0.5, 0.4, -2.5), (0.0, 0.0, 3.1)] {
            let e = euler_zyx(quat_from_euler_zyx(r, p, y));
            assert!(
                (e[0] - r).abs() < 1e-12 && (e[1] - p).abs() < 1e-12 && (e[2] - y).abs() < 1e-12
            );
        }
        assert!((tilt_rad(quat_from_euler_zyx(0.3, 0.0, 1.0)) - 0.3).abs() < 1e-12);
    }

    #[test]
    fn firmware_defaults_are_stiffer_than_rotorpy_nominal() {
        let p = VehicleParams::crazyflie();
        let c = pid_output_to_angular_accel(&p);
        // The firmware's defaults as Lee gains: k_Ω = c·250·180/π, k_R = 6 k_Ω.
        let k_omega = c * 250.0 * 180.0 / std::f64::consts::PI;
        assert!((100.0..250.0).contains(&k_omega), "{k_omega}");
        let wide = AttitudePidLimits {
            attitude_kp: (0.0, 1e9),
            rate_kp: (0.0, 1e9),
        };
        let back = map_attitude_gains(6.0 * k_omega, k_omega, &p, &wide);
        assert!((back.rate_kp - 250.0).abs() < 1e-9 && (back.attitude_kp - 6.0).abs() < 1e-12);
        // RotorPy's nominal maps below the rate limit: clamped.
        let m = map_attitude_gains(544.0, 46.64, &p, &AttitudePidLimits::default());
        assert_eq!(m.rate_kp, 120.0);
        assert!((m.attitude_kp - 544.0 / 46.64).abs() < 1e-12);
    }
}
