//! The UDP protocol between the Crazyflie firmware's SITL build and its simulator, and the
//! translation of the two places where that fork and `crazyflie-lib` 0.8 disagree. One
//! datagram is one raw CRTP packet (header byte + up to 30 data bytes, no framing, no
//! checksum: `src/hal/src/socketlink.c`).
//!
//! - Handshake: the firmware (the UDP client) sends the byte `0xF3` until the simulator
//!   answers `0xF3` (`socketlinkInit`, socketlink.c).
//! - Simulator → firmware on CRTP port 9 (`CRTP_PORT_SETPOINT_SIM`, `crtp.h`): the IMU,
//!   type 0, accelerometer then gyroscope as int16 × 3 each (`processAccGyroMeasurements`,
//!   `src/hal/src/sensors_sitl.c`). Every packet on that port releases one stabilizer
//!   iteration, so the IMU is the firmware's 1 kHz clock.
//! - Simulator → firmware on port 6 channel 1: the external pose, type `EXT_POSE` = 8, then
//!   x y z qx qy qz qw as float32 (`extPoseHandler`, `crtp_localization_service.c`) — the
//!   motion-capture path of the TACO paper's flights.
//! - Firmware → simulator on port 9: the four motor PWM ratios as uint16 (`motorsSetRatio`,
//!   `src/modules/src/power_distribution_sitl.c`; M1..M4) and, once, a one-byte "gyro bias
//!   found" notice (`sensorsTask`, sensors_sitl.c). Every other packet is for the client.
//!
//! Port 9 is the supervisor's port in current firmware and in `crazyflie-lib` 0.8
//! (`SUPERVISOR_PORT`): its arming request and emergency stop would reach this fork's
//! sensor task as sensor data. [`translate_uplink`] never forwards them: the arming request
//! is dropped (this build arms itself: `AUTO_ARMING` is 1 without
//! `CONFIG_MOTORS_REQUIRE_ARMING`, `supervisor.c`, and its platform `armSystem` command is
//! compiled out under `CONFIG_PLATFORM_SITL`, `platformservice.c`), and the emergency stop
//! becomes this firmware's own, the localization service's `EMERGENCY_STOP` packet.

use crate::units::GRAVITY_M_S2;

/// The handshake byte, both ways (socketlink.c).
pub const HANDSHAKE: u8 = 0xF3;
/// CRTP's largest payload (`CRTP_MAX_DATA_SIZE`, crtp.h).
pub const CRTP_MAX_DATA_BYTES: usize = 30;
/// The fork's simulator port (`CRTP_PORT_SETPOINT_SIM`, crtp.h).
pub const SIM_PORT: u8 = 0x09;
/// `SENSOR_GYRO_ACC_SIM` (sensors_sitl.c).
pub const SENSOR_GYRO_ACC: u8 = 0;
/// Accelerometer LSB, g (`SENSORS_G_PER_LSB_CFG` = 2·16/65536, sensors_sitl.c).
pub const ACC_G_PER_LSB: f64 = 2.0 * 16.0 / 65536.0;
/// Gyroscope LSB, °/s (`SENSORS_DEG_PER_LSB_CFG` = 2·2000/65536, sensors_sitl.c).
pub const GYRO_DEG_S_PER_LSB: f64 = 2.0 * 2000.0 / 65536.0;
/// `CRTP_PORT_LOCALIZATION` (crtp.h).
pub const LOCALIZATION_PORT: u8 = 0x06;
/// The localization service's generic channel (`GENERIC_TYPE`, crtp_localization_service.c).
pub const LOCALIZATION_GENERIC_CHANNEL: u8 = 1;
/// `EMERGENCY_STOP` (crtp_localization_service.h).
pub const LOC_EMERGENCY_STOP: u8 = 3;
/// `EXT_POSE` (crtp_localization_service.h).
pub const LOC_EXT_POSE: u8 = 8;
/// crazyflie-lib 0.8's supervisor command channel and commands (`supervisor.rs`:
/// `SUPERVISOR_CH_COMMAND`, `CMD_ARM_SYSTEM`, `CMD_EMERGENCY_STOP`).
pub const SUPERVISOR_CH_COMMAND: u8 = 1;
pub const CMD_ARM_SYSTEM: u8 = 0x01;
pub const CMD_EMERGENCY_STOP: u8 = 0x03;

/// The IMU datagram's length: header, type, 6 × int16.
pub const IMU_LEN: usize = 2 + 12;
/// The external pose datagram's length: header, type, 7 × float32.
pub const EXT_POSE_LEN: usize = 2 + 28;

/// `CRTP_HEADER(port, channel)` (crtp.h).
pub const fn crtp_header(port: u8, channel: u8) -> u8 {
    ((port & 0x0F) << 4) | (channel & 0x03)
}

/// The port of a CRTP header byte.
pub const fn crtp_port(header: u8) -> u8 {
    header >> 4
}

/// The channel of a CRTP header byte.
pub const fn crtp_channel(header: u8) -> u8 {
    header & 0x03
}

fn to_i16(v: f64) -> i16 {
    // NaN → 0; the sensors saturate at their range.
    if v.is_nan() {
        return 0;
    }
    v.round().clamp(f64::from(i16::MIN), f64::from(i16::MAX)) as i16
}

/// The IMU packet for a specific force (what an accelerometer measures: acceleration minus
/// gravity) and the body rates, both in the body frame (x forward, y left, z up), m/s² and
/// rad/s. Saturates at the sensors' ±16 g and ±2000 °/s.
pub fn imu_packet(specific_force_body_m_s2: [f64; 3], omega_body_rad_s: [f64; 3]) -> [u8; IMU_LEN] {
    let mut p = [0u8; IMU_LEN];
    p[0] = crtp_header(SIM_PORT, 0);
    p[1] = SENSOR_GYRO_ACC;
    for i in 0..3 {
        let acc = to_i16(specific_force_body_m_s2[i] / GRAVITY_M_S2 / ACC_G_PER_LSB);
        let gyro = to_i16(omega_body_rad_s[i].to_degrees() / GYRO_DEG_S_PER_LSB);
        p[2 + 2 * i..4 + 2 * i].copy_from_slice(&acc.to_le_bytes());
        p[8 + 2 * i..10 + 2 * i].copy_from_slice(&gyro.to_le_bytes());
    }
    p
}

/// The external pose packet: position, m, and attitude `world_from_body` (x, y, z, w).
pub fn ext_pose_packet(pos_world_m: [f64; 3], quat_xyzw: [f64; 4]) -> [u8; EXT_POSE_LEN] {
    let mut p = [0u8; EXT_POSE_LEN];
    p[0] = crtp_header(LOCALIZATION_PORT, LOCALIZATION_GENERIC_CHANNEL);
    p[1] = LOC_EXT_POSE;
    for (i, v) in pos_world_m.iter().chain(&quat_xyzw).enumerate() {
        p[2 + 4 * i..6 + 4 * i].copy_from_slice(&(*v as f32).to_le_bytes());
    }
    p
}

/// One datagram from the firmware.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum FromFirmware<'a> {
    /// `0xF3`: the firmware is looking for its simulator.
    Handshake,
    /// PWM ratios of M1..M4 (0..=65535).
    Motors([u16; 4]),
    /// The gyroscope bias is found: the firmware's estimator runs from now on.
    GyroCalibrated,
    /// Other simulator-port traffic (not expected; dropped).
    OtherSim(&'a [u8]),
    /// An ordinary CRTP packet for the client (header + data).
    Crtp(&'a [u8]),
    /// An empty or oversized datagram (dropped).
    Malformed(usize),
}

/// Sorts a datagram from the firmware.
pub fn classify(d: &[u8]) -> FromFirmware<'_> {
    if d.is_empty() || d.len() > 1 + CRTP_MAX_DATA_BYTES {
        return FromFirmware::Malformed(d.len());
    }
    if d == [HANDSHAKE] {
        return FromFirmware::Handshake;
    }
    if crtp_port(d[0]) != SIM_PORT {
        return FromFirmware::Crtp(d);
    }
    match d.len() - 1 {
        8 => FromFirmware::Motors(std::array::from_fn(|i| {
            u16::from_le_bytes([d[1 + 2 * i], d[2 + 2 * i]])
        })),
        1 if d[1] != 0 => FromFirmware::GyroCalibrated,
        _ => FromFirmware::OtherSim(d),
    }
}

/// What to do with one packet from the client (`crazyflie-lib`).
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Uplink {
    /// Send these bytes to the firmware.
    Forward(Vec<u8>),
    /// The supervisor's arming request (`true`: arm): not forwarded, this build arms itself.
    ArmRequest(bool),
    /// The supervisor's emergency stop, sent as this firmware's localization-port one.
    EmergencyStop(Vec<u8>),
    /// Other supervisor-port traffic (state queries, crash recovery): not forwarded, this
    /// firmware has no supervisor port.
    SupervisorDropped,
    /// Not a CRTP packet (empty or longer than 31 bytes).
    Malformed(usize),
}

/// Routes one client packet (header + data) past the port-9 collision (see the module docs).
pub fn translate_uplink(p: &[u8]) -> Uplink {
    if p.is_empty() || p.len() > 1 + CRTP_MAX_DATA_BYTES {
        return Uplink::Malformed(p.len());
    }
    if crtp_port(p[0]) != SIM_PORT {
        return Uplink::Forward(p.to_vec());
    }
    match (crtp_channel(p[0]), &p[1..]) {
        (SUPERVISOR_CH_COMMAND, [CMD_ARM_SYSTEM, arm, ..]) => Uplink::ArmRequest(*arm != 0),
        (SUPERVISOR_CH_COMMAND, [CMD_EMERGENCY_STOP, ..]) => Uplink::EmergencyStop(vec![
            crtp_header(LOCALIZATION_PORT, LOCALIZATION_GENERIC_CHANNEL),
            LOC_EMERGENCY_STOP,
        ]),
        _ => Uplink::SupervisorDropped,
    }
}

/// Where each firmware motor (M1..M4) sits in taco_sim's rotor order
/// (`VehicleParams::crazyflie`: front-left, front-right, back-right, back-left). The
/// Crazyflie 2.x has M1 front-right, then clockwise seen from above: M2 back-right, M3
/// back-left, M4 front-left (the legacy mixer in power_distribution_sitl.c: M1, M2 take
/// −roll, M1, M4 +pitch of the legacy-inverted pitch).
pub const TACO_ROTOR_OF_MOTOR: [usize; 4] = [1, 2, 3, 0];

/// The motors' PWM ratios (M1..M4) in taco_sim's rotor order.
pub fn pwm_in_rotor_order(pwm_m1_m4: [u16; 4]) -> [u16; 4] {
    let mut out = [0; 4];
    for (m, &r) in TACO_ROTOR_OF_MOTOR.iter().enumerate() {
        out[r] = pwm_m1_m4[m];
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use taco_sim::params::VehicleParams;

    #[test]
    fn imu_packets_carry_the_firmware_units() {
        let p = imu_packet([0.0, -GRAVITY_M_S2, GRAVITY_M_S2], [0.0, 1.0, -1.0]);
        assert_eq!(p[0], 0x90);
        assert_eq!(p[1], 0);
        let v = |i: usize| i16::from_le_bytes([p[2 + 2 * i], p[3 + 2 * i]]);
        // 1 g is 2048 LSB at ±16 g full scale.
        assert_eq!([v(0), v(1), v(2)], [0, -2048, 2048]);
        // 1 rad/s = 57.2958 °/s = 938.7 LSB at ±2000 °/s.
        assert_eq!([v(3), v(4), v(5)], [0, 939, -939]);
        // What sensors_sitl.c computes back.
        assert!((f64::from(v(4)) * GYRO_DEG_S_PER_LSB - 57.2958).abs() < 0.07);
        // Saturation and NaN.
        let p = imu_packet([1e4, f64::NAN, -1e4], [100.0, 0.0, 0.0]);
        let w = |i: usize| i16::from_le_bytes([p[2 + 2 * i], p[3 + 2 * i]]);
        assert_eq!([w(0), w(1), w(2), w(3)], [i16::MAX, 0, i16::MIN, i16::MAX]);
    }

    #[test]
    fn ext_pose_packets_are_float32_xyz_then_xyzw() {
        let p = ext_pose_packet([1.0, -2.0, 0.5], [0.0, 0.0, 0.6, 0.8]);
        assert_eq!(p.len(), 30, "header + type + 28: fits CRTP's 30 data bytes");
        assert_eq!(p[0], 0x61);
        assert_eq!(p[1], 8);
        let f = |i: usize| f32::from_le_bytes(p[2 + 4 * i..6 + 4 * i].try_into().unwrap());
        assert_eq!(
            (0..7).map(f).collect::<Vec<_>>(),
            [1.0, -2.0, 0.5, 0.0, 0.0, 0.6, 0.8]
        );
    }

    #[test]
    fn firmware_datagrams_are_sorted() {
        assert_eq!(classify(&[0xF3]), FromFirmware::Handshake);
        let mut m = vec![0x90];
        for v in [1000u16, 2000, 65535, 0] {
            m.extend_from_slice(&v.to_le_bytes());
        }
        assert_eq!(classify(&m), FromFirmware::Motors([1000, 2000, 65535, 0]));
        assert_eq!(classify(&[0x90, 1]), FromFirmware::GyroCalibrated);
        assert_eq!(classify(&[0x90, 0]), FromFirmware::OtherSim(&[0x90, 0]));
        let log = [0x52, 1, 2, 3];
        assert_eq!(classify(&log), FromFirmware::Crtp(&log));
        assert_eq!(classify(&[]), FromFirmware::Malformed(0));
        assert_eq!(classify(&[0u8; 32]), FromFirmware::Malformed(32));
    }

    #[test]
    fn supervisor_packets_never_reach_the_sensor_task() {
        let sup = crtp_header(9, SUPERVISOR_CH_COMMAND);
        assert_eq!(translate_uplink(&[sup, 1, 1]), Uplink::ArmRequest(true));
        assert_eq!(translate_uplink(&[sup, 1, 0]), Uplink::ArmRequest(false));
        assert_eq!(
            translate_uplink(&[sup, 3]),
            Uplink::EmergencyStop(vec![0x61, 3])
        );
        assert_eq!(
            translate_uplink(&[crtp_header(9, 0), 0x0C]),
            Uplink::SupervisorDropped
        );
        assert_eq!(translate_uplink(&[sup, 2]), Uplink::SupervisorDropped);
        // Everything else goes through untouched (here an RPYT setpoint).
        let rpyt = [crtp_header(3, 0), 1, 2, 3];
        assert_eq!(translate_uplink(&rpyt), Uplink::Forward(rpyt.to_vec()));
        assert_eq!(translate_uplink(&[]), Uplink::Malformed(0));
    }

    /// The motor mapping follows the geometry: M1 front-right, M2 back-right, M3 back-left,
    /// M4 front-left; and the firmware's yaw mixing (M1, M3 take +yaw of an output the PID
    /// controller negated, controller_pid.c) needs M1 and M3 to push the body clockwise
    /// (a −z reaction moment), as taco_sim's `rotor_dir` has them.
    #[test]
    fn motors_map_to_the_right_rotors() {
        let p = VehicleParams::crazyflie();
        let quadrant = [(1.0, -1.0), (-1.0, -1.0), (-1.0, 1.0), (1.0, 1.0)];
        for (m, &r) in TACO_ROTOR_OF_MOTOR.iter().enumerate() {
            let [x, y, _] = p.rotor_pos_body_m[r];
            assert_eq!((x.signum(), y.signum()), quadrant[m], "M{}", m + 1);
            let dir = if m % 2 == 0 { -1.0 } else { 1.0 };
            assert_eq!(p.rotor_dir[r], dir, "M{}", m + 1);
        }
        assert_eq!(pwm_in_rotor_order([1, 2, 3, 4]), [4, 1, 2, 3]);
    }
}
