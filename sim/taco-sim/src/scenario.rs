//! Scenario files (`shared/reference/rotorpy/README.md`): one vehicle, gains, initial state and
//! a trajectory, rolled out in closed loop to a trace with RotorPy's columns.

use std::fmt::Write as _;
use std::sync::Arc;

use serde::{Deserialize, Serialize};

use crate::batch::{BatchSim, VehicleSetup, VehicleStatus};
use crate::dynamics::{Model, VehicleState};
use crate::params::VehicleParams;
use crate::traj::{AnyTrajectory, Trajectory};
use taco_core::{FieldError, Gains};

/// Errors reading or running a scenario; each names the offending field.
#[derive(Debug, thiserror::Error)]
pub enum ScenarioError {
    /// Malformed JSON or a field of the wrong type or length; `path` names the field.
    #[error("scenario field `{path}`: {msg}")]
    Json { path: String, msg: String },
    /// A value that is out of range (its `field` is the scenario path, e.g. `vehicle.tau_m`).
    #[error("scenario field `{}`: {}", .0.field, .0.msg)]
    Field(#[from] FieldError),
}

impl ScenarioError {
    /// The offending field's path in the scenario file.
    pub fn field(&self) -> &str {
        match self {
            Self::Json { path, .. } => path,
            Self::Field(e) => &e.field,
        }
    }
}

fn field_err(field: &str, msg: impl Into<String>) -> ScenarioError {
    FieldError::new(field, msg).into()
}

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct VehicleSpec {
    pub preset: String,
    /// Overrides the preset's motor time constant, s.
    #[serde(default)]
    pub tau_m: Option<f64>,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct InitialState {
    pub position: [f64; 3],
    pub velocity: [f64; 3],
    pub quat_xyzw: [f64; 4],
    pub body_rates: [f64; 3],
    pub rotor_speeds: [f64; 4],
}

/// The trajectory of a scenario, as in the reference schema.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(tag = "type", rename_all = "lowercase", deny_unknown_fields)]
pub enum TrajectorySpec {
    Hover {
        position: [f64; 3],
    },
    Circle {
        center: [f64; 3],
        radius: [f64; 3],
        freq_hz: [f64; 3],
    },
    #[serde(rename = "lissajous2d")]
    Lissajous2d {
        #[serde(rename = "A")]
        a_amp: f64,
        #[serde(rename = "B")]
        b_amp: f64,
        a: f64,
        b: f64,
        delta: f64,
        x_offset: f64,
        y_offset: f64,
        height: f64,
    },
    Minsnap {
        waypoints: Vec<[f64; 3]>,
        v_avg: f64,
    },
}

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Scenario {
    pub name: String,
    pub vehicle: VehicleSpec,
    pub dt: f64,
    pub duration: f64,
    pub gains: Gains,
    pub initial_state: InitialState,
    pub trajectory: TrajectorySpec,
}

/// One row of a trace: the state at `t_s` (before that step's command) and the reference.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TraceRow {
    pub t_s: f64,
    pub state: VehicleState,
    pub ref_pos_world_m: [f64; 3],
    pub ref_vel_world_m_s: [f64; 3],
}

/// Columns of a trace CSV, in order.
pub const TRACE_COLUMNS: [&str; 24] = [
    "t", "x", "y", "z", "vx", "vy", "vz", "qx", "qy", "qz", "qw", "wx", "wy", "wz", "rotor1",
    "rotor2", "rotor3", "rotor4", "ref_x", "ref_y", "ref_z", "ref_vx", "ref_vy", "ref_vz",
];

fn finite(field: &str, v: &[f64]) -> Result<(), ScenarioError> {
    match v.iter().position(|x| !x.is_finite()) {
        Some(i) => Err(field_err(
            field,
            format!("element {i} is not finite ({})", v[i]),
        )),
        None => Ok(()),
    }
}

impl Scenario {
    pub fn from_json(text: &str) -> Result<Self, ScenarioError> {
        let de = &mut serde_json::Deserializer::from_str(text);
        let s: Scenario =
            serde_path_to_error::deserialize(de).map_err(|e| ScenarioError::Json {
                path: e.path().to_string(),
                msg: e.into_inner().to_string(),
            })?;
        s.validate()?;
        Ok(s)
    }

    /// Checks every field for finiteness and range.
    pub fn validate(&self) -> Result<(), ScenarioError> {
        if !(self.dt.is_finite() && self.dt > 0.0 && self.dt <= 1.0) {
            return Err(field_err(
                "dt",
                format!("must be in (0, 1] s, got {}", self.dt),
            ));
        }
        if !(self.duration.is_finite() && self.duration >= 0.0 && self.duration / self.dt <= 1e7) {
            return Err(field_err(
                "duration",
                format!("must be >= 0 and at most 1e7 steps, got {}", self.duration),
            ));
        }
        self.gains.validate().map_err(|e| e.under("gains"))?;
        let st = &self.initial_state;
        finite("initial_state.position", &st.position)?;
        finite("initial_state.velocity", &st.velocity)?;
        finite("initial_state.quat_xyzw", &st.quat_xyzw)?;
        finite("initial_state.body_rates", &st.body_rates)?;
        finite("initial_state.rotor_speeds", &st.rotor_speeds)?;
        let qn = st.quat_xyzw.iter().map(|c| c * c).sum::<f64>().sqrt();
        if (qn - 1.0).abs() > 1e-6 {
            return Err(field_err(
                "initial_state.quat_xyzw",
                format!("must be a unit quaternion, norm is {qn}"),
            ));
        }
        self.params()?;
        self.build_trajectory()?;
        Ok(())
    }

    pub fn params(&self) -> Result<VehicleParams, ScenarioError> {
        let mut p = VehicleParams::preset_named(&self.vehicle.preset, "vehicle.preset")?;
        if let Some(tau) = self.vehicle.tau_m {
            p.tau_m_s = tau;
        }
        p.validate().map_err(|e| {
            // The scenario sets the motor time constant as `vehicle.tau_m`.
            if e.field == "tau_m_s" && self.vehicle.tau_m.is_some() {
                FieldError {
                    field: "tau_m".into(),
                    ..e
                }
                .under("vehicle")
            } else {
                e.under("vehicle")
            }
        })?;
        Ok(p)
    }

    pub fn build_trajectory(&self) -> Result<AnyTrajectory, ScenarioError> {
        use crate::traj::{Circle, Hover, Lissajous2D, MinSnap};
        Ok(match &self.trajectory {
            TrajectorySpec::Hover { position } => {
                finite("trajectory.position", position)?;
                AnyTrajectory::Hover(Hover {
                    pos_world_m: *position,
                })
            }
            TrajectorySpec::Circle {
                center,
                radius,
                freq_hz,
            } => {
                finite("trajectory.center", center)?;
                finite("trajectory.radius", radius)?;
                finite("trajectory.freq_hz", freq_hz)?;
                AnyTrajectory::Circle(Circle {
                    center_world_m: *center,
                    radius_m: *radius,
                    freq_hz: *freq_hz,
                })
            }
            TrajectorySpec::Lissajous2d {
                a_amp,
                b_amp,
                a,
                b,
                delta,
                x_offset,
                y_offset,
                height,
            } => {
                finite(
                    "trajectory",
                    &[
                        *a_amp, *b_amp, *a, *b, *delta, *x_offset, *y_offset, *height,
                    ],
                )?;
                AnyTrajectory::Lissajous2D(Lissajous2D {
                    amp_x_m: *a_amp,
                    amp_y_m: *b_amp,
                    freq_x_rad_s: *a,
                    freq_y_rad_s: *b,
                    phase_x_rad: *delta,
                    x_offset_m: *x_offset,
                    y_offset_m: *y_offset,
                    height_m: *height,
                })
            }
            TrajectorySpec::Minsnap { waypoints, v_avg } => {
                let ms = MinSnap::with_avg_speed(waypoints, *v_avg)
                    .map_err(|e| field_err("trajectory", e.to_string()))?;
                AnyTrajectory::Piecewise(ms.into_polynomial())
            }
        })
    }

    pub fn initial_vehicle_state(&self) -> VehicleState {
        let st = &self.initial_state;
        VehicleState {
            pos_world_m: st.position,
            vel_world_m_s: st.velocity,
            quat_xyzw: st.quat_xyzw,
            omega_body_rad_s: st.body_rates,
            rotor_rad_s: st.rotor_speeds,
        }
    }

    /// Number of control steps; the trace has one more row.
    pub fn steps(&self) -> u64 {
        (self.duration / self.dt).round() as u64
    }

    /// Rolls the scenario out with the default integrator.
    pub fn rollout(&self) -> Result<Vec<TraceRow>, ScenarioError> {
        let model = Model::new(self.params()?, self.dt, Model::DEFAULT_SUBSTEPS)
            .map_err(|e| field_err("dt", e.to_string()))?;
        let traj = Arc::new(self.build_trajectory()?);
        Ok(rollout_trace(
            model,
            self.initial_vehicle_state(),
            self.gains,
            traj,
            self.steps(),
        ))
    }
}

/// Flies one vehicle for `steps` steps and records a row per step (rows stop at a crash).
pub fn rollout_trace<Tr: Trajectory>(
    model: Model,
    state: VehicleState,
    gains: Gains,
    trajectory: Arc<Tr>,
    steps: u64,
) -> Vec<TraceRow> {
    let mut sim = BatchSim::new(
        model,
        vec![VehicleSetup {
            state,
            gains,
            trajectory,
            t0_s: 0.0,
        }],
    );
    let mut rows = Vec::with_capacity(steps as usize + 1);
    for k in 0..=steps {
        if k > 0 {
            sim.step(1);
            if sim.status(0) != VehicleStatus::Flying {
                break;
            }
        }
        let r = sim.reference(0);
        rows.push(TraceRow {
            t_s: sim.time_s(),
            state: sim.state(0),
            ref_pos_world_m: r.pos_world_m,
            ref_vel_world_m_s: r.vel_world_m_s,
        });
    }
    rows
}

/// Formats a trace as CSV with [`TRACE_COLUMNS`].
pub fn trace_to_csv(rows: &[TraceRow]) -> String {
    let mut out = TRACE_COLUMNS.join(",");
    out.push('\n');
    for r in rows {
        let s = &r.state;
        let vals = std::iter::once(r.t_s)
            .chain(s.pos_world_m)
            .chain(s.vel_world_m_s)
            .chain(s.quat_xyzw)
            .chain(s.omega_body_rad_s)
            .chain(s.rotor_rad_s)
            .chain(r.ref_pos_world_m)
            .chain(r.ref_vel_world_m_s);
        for (i, v) in vals.enumerate() {
            if i > 0 {
                out.push(',');
            }
            let _ = write!(out, "{v}");
        }
        out.push('\n');
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    const HOVER: &str = r#"{
        "name": "hover", "vehicle": {"preset": "crazyflie", "tau_m": 0.005}, "dt": 0.01,
        "trajectory": {"type": "hover", "position": [0, 0, 1]},
        "gains": {"kp": [6.5, 6.5, 15.0], "kv": [4.0, 4.0, 9.0], "kR": 544.0, "kOmega": 46.64},
        "initial_state": {"position": [0, 0, 1], "velocity": [0, 0, 0],
            "quat_xyzw": [0, 0, 0, 1], "body_rates": [0, 0, 0],
            "rotor_speeds": [1788.53, 1788.53, 1788.53, 1788.53]},
        "duration": 0.1
    }"#;

    fn field_of(text: &str) -> String {
        match Scenario::from_json(text) {
            Err(e @ ScenarioError::Field(_)) => e.field().to_string(),
            other => panic!("expected ScenarioError::Field, got {other:?}"),
        }
    }

    #[test]
    fn out_of_range_values_name_the_scenario_field() {
        assert_eq!(
            Scenario::from_json(HOVER).unwrap().rollout().unwrap().len(),
            11
        );
        assert_eq!(field_of(&HOVER.replace("\"dt\": 0.01", "\"dt\": 0")), "dt");
        assert_eq!(
            field_of(&HOVER.replace("\"tau_m\": 0.005", "\"tau_m\": 0")),
            "vehicle.tau_m"
        );
        assert_eq!(
            field_of(&HOVER.replace("crazyflie", "bumblebee")),
            "vehicle.preset"
        );
        assert_eq!(
            field_of(&HOVER.replace("\"kR\": 544.0", "\"kR\": -1")),
            "gains.k_r"
        );
        assert_eq!(
            field_of(&HOVER.replace("[0, 0, 0, 1]", "[0, 0, 0, 2]")),
            "initial_state.quat_xyzw"
        );
        let e = Scenario::from_json(&HOVER.replace("\"dt\": 0.01", "\"dt\": 0")).unwrap_err();
        assert_eq!(
            e.to_string(),
            "scenario field `dt`: must be in (0, 1] s, got 0"
        );
        match Scenario::from_json(&HOVER.replace("\"dt\": 0.01", "\"dt\": \"x\"")) {
            Err(e @ ScenarioError::Json { .. }) => assert_eq!(e.field(), "dt"),
            other => panic!("expected ScenarioError::Json, got {other:?}"),
        }
    }
}
