//! The predictor's input (paper §IV-A): a row is g (8 gains) followed by the context, either
//! o = [v, q, ω] and τ̄ (Full model) or o and e_p (No-Traj ablation). The training data
//! (`taco-sim datagen`), the model metadata (`taco-model`) and the search (`taco-tuner`) all
//! build rows through this module.

use serde::{Deserialize, Serialize};

use crate::airframe::{AIRFRAME_DIM, AIRFRAME_NAMES, Airframe};
use crate::gains::{GAIN_NAMES, NUM_GAINS};

/// Control step of the simulator and the controller, s (RotorPy's 100 Hz).
pub const CONTROL_DT_S: f64 = 0.01;
/// Control steps H of the window the measures are taken over (1 s).
pub const HORIZON_STEPS: u32 = 100;

/// Observation o = [v (3, world, m/s), q (4, x y z w, world_from_body), ω (3, body, rad/s)].
pub const OBS_DIM: usize = 10;
/// Observation names, in order.
pub const OBS_NAMES: [&str; OBS_DIM] = [
    "vx_world_m_s",
    "vy_world_m_s",
    "vz_world_m_s",
    "qx",
    "qy",
    "qz",
    "qw",
    "wx_body_rad_s",
    "wy_body_rad_s",
    "wz_body_rad_s",
];
/// Quaternion order of the observation (and of every boundary).
pub const QUATERNION_ORDER: &str = "xyzw";

/// Lookahead points of τ̄: τ(t + k·Δ) − x(t) for k = 0..=20 (1 s ahead).
pub const LOOKAHEAD_POINTS: usize = 21;
/// Δ between lookahead points, s.
pub const LOOKAHEAD_DT_S: f64 = 0.05;
/// τ̄: the reference at t + k·[`LOOKAHEAD_DT_S`] relative to the current position, world
/// frame, m.
pub type Lookahead = [[f64; 3]; LOOKAHEAD_POINTS];

/// Names of the No-Traj model's position error e_p = x(t) − τ(t), world frame.
pub const POS_ERR_NAMES: [&str; 3] = ["ex_world_m", "ey_world_m", "ez_world_m"];

/// Input width of the Full model: g (8) + o (10) + τ̄ (21 × 3).
pub const FULL_INPUT_DIM: usize = NUM_GAINS + OBS_DIM + 3 * LOOKAHEAD_POINTS;
/// Input width of the multi-airframe Full model: the Full row + the airframe (15).
pub const FULL_AIRFRAME_INPUT_DIM: usize = FULL_INPUT_DIM + AIRFRAME_DIM;
/// Input width of the No-Traj model: g (8) + o (10) + e_p (3).
pub const NOTRAJ_INPUT_DIM: usize = NUM_GAINS + OBS_DIM + 3;

/// The vehicle state the predictor observes.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Observation {
    pub vel_world_m_s: [f64; 3],
    /// world_from_body, x y z w, unit norm.
    pub quat_xyzw: [f64; 4],
    pub omega_body_rad_s: [f64; 3],
    /// The position (not a model input: τ̄ is relative to it).
    pub pos_world_m: Option<[f64; 3]>,
}

impl Observation {
    /// o in input order ([`OBS_NAMES`]).
    pub fn to_array(&self) -> [f64; OBS_DIM] {
        let [vx, vy, vz] = self.vel_world_m_s;
        let [qx, qy, qz, qw] = self.quat_xyzw;
        let [wx, wy, wz] = self.omega_body_rad_s;
        [vx, vy, vz, qx, qy, qz, qw, wx, wy, wz]
    }
}

/// Which predictor a row is built for: with the trajectory lookahead τ̄ (Full), with the
/// position error only (the paper's No-Traj ablation), or the Full row followed by the
/// vehicle's airframe (one model for many airframes, issue #16). The model metadata's `name`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ModelKind {
    /// o (10) + τ̄ (63).
    Full,
    /// o (10) + e_p (3).
    NoTraj,
    /// o (10) + τ̄ (63) + the airframe ([`AIRFRAME_NAMES`], 15).
    #[serde(rename = "full_airframe")]
    FullAirframe,
}

impl ModelKind {
    /// The metadata `name` of this kind.
    pub fn name(self) -> &'static str {
        match self {
            Self::Full => "full",
            Self::NoTraj => "notraj",
            Self::FullAirframe => "full_airframe",
        }
    }

    /// Every kind, in name order of the docs.
    pub const ALL: [ModelKind; 3] = [Self::Full, Self::NoTraj, Self::FullAirframe];

    /// Whether the rows carry the vehicle's airframe.
    pub fn takes_airframe(self) -> bool {
        self == Self::FullAirframe
    }

    /// Parses a metadata `name`.
    pub fn from_name(name: &str) -> Option<Self> {
        match name {
            "full" => Some(Self::Full),
            "notraj" => Some(Self::NoTraj),
            "full_airframe" => Some(Self::FullAirframe),
            _ => None,
        }
    }

    /// Values after the gains.
    pub fn len(self) -> usize {
        self.input_dim() - NUM_GAINS
    }

    pub fn is_empty(self) -> bool {
        false
    }

    /// Row width: gains + context.
    pub fn input_dim(self) -> usize {
        match self {
            Self::Full => FULL_INPUT_DIM,
            Self::NoTraj => NOTRAJ_INPUT_DIM,
            Self::FullAirframe => FULL_AIRFRAME_INPUT_DIM,
        }
    }

    /// The input names of a row, in order: the gains, o, then `tau{k}_{x,y,z}` or e_p, then
    /// (multi-airframe) the airframe.
    pub fn input_layout(self) -> Vec<String> {
        let mut names: Vec<String> = GAIN_NAMES
            .iter()
            .chain(&OBS_NAMES)
            .map(|s| s.to_string())
            .collect();
        match self {
            Self::Full | Self::FullAirframe => {
                for k in 0..LOOKAHEAD_POINTS {
                    for a in ["x", "y", "z"] {
                        names.push(format!("tau{k}_{a}"));
                    }
                }
                if self == Self::FullAirframe {
                    names.extend(AIRFRAME_NAMES.map(String::from));
                }
            }
            Self::NoTraj => names.extend(POS_ERR_NAMES.map(String::from)),
        }
        names
    }

    /// The context after the gains, in f32 as the model takes it (`airframe` is only part of
    /// the multi-airframe rows).
    pub fn context(
        self,
        obs: &Observation,
        lookahead: &Lookahead,
        airframe: &Airframe,
    ) -> Vec<f32> {
        let mut out = Vec::with_capacity(self.len());
        out.extend(obs.to_array().map(|v| v as f32));
        match self {
            Self::Full => out.extend(lookahead.iter().flatten().map(|v| *v as f32)),
            // e_p = x(t) − τ(t) = −τ̄₀.
            Self::NoTraj => out.extend(lookahead[0].map(|v| (-v) as f32)),
            Self::FullAirframe => {
                out.extend(lookahead.iter().flatten().map(|v| *v as f32));
                out.extend(airframe.to_array().map(|v| v as f32));
            }
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn context_layouts() {
        let obs = Observation {
            vel_world_m_s: [1.0, 2.0, 3.0],
            quat_xyzw: [0.0, 0.0, 0.0, 1.0],
            omega_body_rad_s: [0.1, 0.2, 0.3],
            pos_world_m: None,
        };
        let mut la = [[0.0; 3]; LOOKAHEAD_POINTS];
        for (k, p) in la.iter_mut().enumerate() {
            *p = [k as f64, -(k as f64), 0.5];
        }
        la[0] = [0.1, -0.2, 0.3];
        let cf = crate::airframe::CRAZYFLIE;
        let full = ModelKind::Full.context(&obs, &la, &cf);
        assert_eq!(full.len(), 73);
        assert_eq!(
            &full[..10],
            &[1.0, 2.0, 3.0, 0.0, 0.0, 0.0, 1.0, 0.1, 0.2, 0.3]
        );
        assert_eq!(&full[10..13], &[0.1, -0.2, 0.3]);
        assert_eq!(full[13 + 3 * 4], 5.0);
        let nt = ModelKind::NoTraj.context(&obs, &la, &cf);
        assert_eq!(nt.len(), 13);
        assert_eq!(&nt[10..], &[-0.1, 0.2, -0.3]);
        let hb = crate::airframe::HUMMINGBIRD;
        let af = ModelKind::FullAirframe.context(&obs, &la, &hb);
        assert_eq!(af.len(), 88);
        assert_eq!(&af[..73], &full[..]);
        assert_eq!(af[73], 0.5);
        assert_eq!(af[87], 1500.0);
    }

    #[test]
    fn names_round_trip() {
        for k in ModelKind::ALL {
            assert_eq!(ModelKind::from_name(k.name()), Some(k));
            let json = serde_json::to_string(&k).unwrap();
            assert_eq!(json, format!("\"{}\"", k.name()));
        }
        assert_eq!(ModelKind::from_name("Full"), None);
    }

    #[test]
    fn layouts_have_their_widths() {
        for k in ModelKind::ALL {
            let l = k.input_layout();
            assert_eq!(l.len(), k.input_dim());
            assert_eq!(&l[..NUM_GAINS], &GAIN_NAMES);
            assert_eq!(&l[NUM_GAINS..NUM_GAINS + OBS_DIM], &OBS_NAMES);
        }
        assert_eq!(ModelKind::Full.input_layout()[80], "tau20_z");
        assert_eq!(ModelKind::NoTraj.input_layout()[20], "ez_world_m");
        assert_eq!(ModelKind::FullAirframe.input_layout()[81], "mass_kg");
        assert_eq!(ModelKind::FullAirframe.input_dim(), 96);
    }
}
