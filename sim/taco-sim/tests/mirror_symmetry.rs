//! Property test: an X quadrotor (diagonal inertia, rotors on the diagonals with alternating
//! spin) flying a yaw-0 reference is symmetric under the mirrors x → −x and y → −y, and so
//! under the half turn about z. Mirroring the reference, the position and velocity (vectors),
//! the attitude (a rotation: the mirror M maps R to M R M, the quaternion (x, y, z) to
//! (sy·x, sx·y, sx·sy·z)) and the body rates (a pseudo-vector, the same signs) gives the
//! mirrored flight, with the same gains. The predictor relies on it: `models/train/model.py`
//! maps each input to its canonical mirror image (`TacoMLP.make_canonical`), so a break here
//! (an asymmetric drag term, a yawing reference) must fail this test.

use serde_json::{Value, json};
use taco_sim::scenario::{Scenario, TraceRow};

/// A MinSnap flight from an off-nominal state: tilted, moving, rotating.
fn scenario(preset: &str, sx: f64, sy: f64) -> Scenario {
    let waypoints: Vec<Value> = [
        [0.0, 0.0, 1.0],
        [1.5, 0.5, 1.2],
        [2.5, -1.0, 0.8],
        [1.0, -2.0, 1.5],
        [0.0, 0.0, 1.0],
    ]
    .iter()
    .map(|w| json!([sx * w[0], sy * w[1], w[2]]))
    .collect();
    // A 0.4 rad tilt about an axis with all three components, then normalised.
    let axis = [0.08_f64, -0.05, 0.3];
    let n = axis.iter().map(|a| a * a).sum::<f64>().sqrt();
    let (s, c) = (0.2_f64.sin(), 0.2_f64.cos());
    let q = [s * axis[0] / n, s * axis[1] / n, s * axis[2] / n, c];
    let text = json!({
        "name": "mirror",
        "vehicle": {"preset": preset},
        "dt": 0.01,
        "trajectory": {"type": "minsnap", "waypoints": waypoints, "v_avg": 2.0},
        "gains": {"kp": [12.0, 9.0, 20.0], "kv": [5.0, 4.0, 7.0], "kR": 350.0, "kOmega": 40.0},
        "initial_state": {
            "position": [sx * 0.1, sy * 0.15, 1.05],
            "velocity": [sx * 0.4, sy * -0.3, 0.2],
            "quat_xyzw": [sy * q[0], sx * q[1], sx * sy * q[2], q[3]],
            "body_rates": [sy * 0.5, sx * -0.7, sx * sy * 0.9],
            "rotor_speeds": [1800.0, 1800.0, 1800.0, 1800.0]
        },
        "duration": 3.0
    })
    .to_string();
    Scenario::from_json(&text).unwrap()
}

/// The largest deviation of `b` from the mirror image of `a`, over every row and state field.
fn deviation(a: &[TraceRow], b: &[TraceRow], sx: f64, sy: f64) -> f64 {
    assert_eq!(a.len(), b.len());
    let mut worst = 0.0_f64;
    for (ra, rb) in a.iter().zip(b) {
        let (sa, sb) = (&ra.state, &rb.state);
        let vec_signs = [sx, sy, 1.0];
        let rot_signs = [sy, sx, sx * sy];
        for k in 0..3 {
            worst = worst
                .max((sb.pos_world_m[k] - vec_signs[k] * sa.pos_world_m[k]).abs())
                .max((sb.vel_world_m_s[k] - vec_signs[k] * sa.vel_world_m_s[k]).abs())
                .max((sb.quat_xyzw[k] - rot_signs[k] * sa.quat_xyzw[k]).abs())
                .max((sb.omega_body_rad_s[k] - rot_signs[k] * sa.omega_body_rad_s[k]).abs());
        }
        worst = worst.max((sb.quat_xyzw[3] - sa.quat_xyzw[3]).abs());
    }
    worst
}

#[test]
fn mirrored_flights_mirror_each_other() {
    for preset in ["crazyflie", "hummingbird", "crazyflie-brushless"] {
        let a = scenario(preset, 1.0, 1.0).rollout().unwrap();
        // The flight goes somewhere: more than a metre along x.
        let travel = a
            .iter()
            .map(|r| r.state.pos_world_m[0].abs())
            .fold(0.0, f64::max);
        assert!(travel > 1.0, "{preset}: travel {travel}");
        for (sx, sy) in [(1.0, -1.0), (-1.0, 1.0), (-1.0, -1.0)] {
            let b = scenario(preset, sx, sy).rollout().unwrap();
            let d = deviation(&a, &b, sx, sy);
            assert!(d < 1e-9, "{preset}, mirror ({sx}, {sy}): deviation {d}");
        }
    }
}

#[test]
fn a_flight_is_not_its_own_mirror_image() {
    // The check above can fail: the flight differs from its mirror image by metres.
    let a = scenario("crazyflie", 1.0, 1.0).rollout().unwrap();
    let b = scenario("crazyflie", 1.0, -1.0).rollout().unwrap();
    assert!(deviation(&a, &b, 1.0, 1.0) > 0.5);
}
