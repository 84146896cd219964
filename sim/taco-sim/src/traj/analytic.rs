//! Closed-form references (RotorPy `HoverTraj`, `ThreeDCircularTraj`, `TwoDLissajous`; rotorpy.md
//! §5, peers.md §2.1) and the per-axis 3-D Lissajous of Kunapuli et al. All derivatives through
//! snap are analytic: d^k/dt^k [A sin(ωt + φ)] = A ω^k sin(ωt + φ + kπ/2). Yaw is 0 throughout.
//!
//! Field names accept the scenario-schema spellings as serde aliases (`position`, `center`,
//! `radius`, `freq_hz`, `A`, `B`, `a`, `b`, `delta`, `x_offset`, `y_offset`, `height`).

use serde::{Deserialize, Serialize};

use super::{FlatOutput, Trajectory};

/// `A sin(ωt + φ)` and its first four time derivatives.
#[inline(always)]
fn sin_derivs(amp: f64, w: f64, phase: f64, t: f64) -> [f64; 5] {
    let (s, c) = (w * t + phase).sin_cos();
    let (a1, a2) = (amp * w, amp * w * w);
    let (a3, a4) = (a2 * w, a2 * w * w);
    [amp * s, a1 * c, -a2 * s, -a3 * c, a4 * s]
}

/// `A cos(ωt)` and its first four time derivatives.
#[inline(always)]
fn cos_derivs(amp: f64, w: f64, t: f64) -> [f64; 5] {
    sin_derivs(amp, w, std::f64::consts::FRAC_PI_2, t)
}

/// Assembles a [`FlatOutput`] from per-axis (value, d1..d4) arrays plus constant offsets.
#[inline(always)]
fn flat(offset: [f64; 3], d: [[f64; 5]; 3]) -> FlatOutput {
    FlatOutput {
        pos_world_m: [
            offset[0] + d[0][0],
            offset[1] + d[1][0],
            offset[2] + d[2][0],
        ],
        vel_world_m_s: [d[0][1], d[1][1], d[2][1]],
        acc_world_m_s2: [d[0][2], d[1][2], d[2][2]],
        jerk_world_m_s3: [d[0][3], d[1][3], d[2][3]],
        snap_world_m_s4: [d[0][4], d[1][4], d[2][4]],
        yaw_rad: 0.0,
        yaw_rate_rad_s: 0.0,
    }
}

/// Constant set point (RotorPy `HoverTraj`): all derivatives zero.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Hover {
    #[serde(alias = "position")]
    pub pos_world_m: [f64; 3],
}

impl Trajectory for Hover {
    #[inline]
    fn eval(&self, _t_s: f64) -> FlatOutput {
        FlatOutput {
            pos_world_m: self.pos_world_m,
            ..FlatOutput::default()
        }
    }

    fn duration_s(&self) -> Option<f64> {
        None
    }
}

/// RotorPy `ThreeDCircularTraj` as in the scenario schema:
/// x = cx + rx cos(2π fx t), y = cy + ry sin(2π fy t), z = cz + rz sin(2π fz t).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Circle {
    #[serde(alias = "center")]
    pub center_world_m: [f64; 3],
    #[serde(alias = "radius")]
    pub radius_m: [f64; 3],
    pub freq_hz: [f64; 3],
}

impl Trajectory for Circle {
    #[inline]
    fn eval(&self, t_s: f64) -> FlatOutput {
        let w = self.freq_hz.map(|f| std::f64::consts::TAU * f);
        flat(
            self.center_world_m,
            [
                cos_derivs(self.radius_m[0], w[0], t_s),
                sin_derivs(self.radius_m[1], w[1], 0.0, t_s),
                sin_derivs(self.radius_m[2], w[2], 0.0, t_s),
            ],
        )
    }

    fn duration_s(&self) -> Option<f64> {
        None
    }
}

/// RotorPy `TwoDLissajous` (yaw off): x = x_off + A sin(a t + δ), y = y_off + B sin(b t),
/// z = height, with a, b in rad/s.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Lissajous2D {
    #[serde(alias = "A")]
    pub amp_x_m: f64,
    #[serde(alias = "B")]
    pub amp_y_m: f64,
    #[serde(alias = "a")]
    pub freq_x_rad_s: f64,
    #[serde(alias = "b")]
    pub freq_y_rad_s: f64,
    #[serde(alias = "delta")]
    pub phase_x_rad: f64,
    #[serde(alias = "x_offset")]
    pub x_offset_m: f64,
    #[serde(alias = "y_offset")]
    pub y_offset_m: f64,
    #[serde(alias = "height")]
    pub height_m: f64,
}

impl Trajectory for Lissajous2D {
    #[inline]
    fn eval(&self, t_s: f64) -> FlatOutput {
        flat(
            [self.x_offset_m, self.y_offset_m, self.height_m],
            [
                sin_derivs(self.amp_x_m, self.freq_x_rad_s, self.phase_x_rad, t_s),
                sin_derivs(self.amp_y_m, self.freq_y_rad_s, 0.0, t_s),
                [0.0; 5],
            ],
        )
    }

    fn duration_s(&self) -> Option<f64> {
        None
    }
}

/// Per-axis Lissajous (Kunapuli et al.): p_i = o_i + A_i sin(ω_i t + φ_i), ω in rad/s.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Lissajous3D {
    pub offset_world_m: [f64; 3],
    pub amplitude_m: [f64; 3],
    pub freq_rad_s: [f64; 3],
    pub phase_rad: [f64; 3],
}

impl Trajectory for Lissajous3D {
    #[inline]
    fn eval(&self, t_s: f64) -> FlatOutput {
        flat(
            self.offset_world_m,
            std::array::from_fn(|i| {
                sin_derivs(
                    self.amplitude_m[i],
                    self.freq_rad_s[i],
                    self.phase_rad[i],
                    t_s,
                )
            }),
        )
    }

    fn duration_s(&self) -> Option<f64> {
        None
    }
}

#[cfg(test)]
#[allow(clippy::needless_range_loop)] // per-axis indexing reads more clearly in tests
pub(crate) mod tests {
    use super::*;
    use proptest::prelude::*;

    /// Central differences of each derivative order reproduce the next order.
    pub(crate) fn check_fd(traj: &dyn Trajectory, t: f64, scale: f64) -> Result<(), TestCaseError> {
        let h = 1e-5;
        let stack = |f: FlatOutput| {
            [
                f.pos_world_m,
                f.vel_world_m_s,
                f.acc_world_m_s2,
                f.jerk_world_m_s3,
                f.snap_world_m_s4,
            ]
        };
        let (lo, mid, hi) = (
            stack(traj.eval(t - h)),
            stack(traj.eval(t)),
            stack(traj.eval(t + h)),
        );
        for k in 0..4 {
            for a in 0..3 {
                let fd = (hi[k][a] - lo[k][a]) / (2.0 * h);
                let tol = 1e-6 * scale.powi(k as i32 + 1).max(1.0);
                if (fd - mid[k + 1][a]).abs() > tol {
                    return Err(TestCaseError::fail(format!(
                        "t {t} k {k} axis {a}: fd {fd} vs {}",
                        mid[k + 1][a]
                    )));
                }
            }
        }
        Ok(())
    }

    #[test]
    fn circle_matches_schema_formula() {
        let c = Circle {
            center_world_m: [0.0, 0.0, 1.0],
            radius_m: [1.0, 1.0, 0.3],
            freq_hz: [0.3, 0.3, 0.3],
        };
        let t = 0.7;
        let w = std::f64::consts::TAU * 0.3;
        let f = c.eval(t);
        assert!((f.pos_world_m[0] - (w * t).cos()).abs() < 1e-15);
        assert!((f.pos_world_m[1] - (w * t).sin()).abs() < 1e-15);
        assert!((f.pos_world_m[2] - (1.0 + 0.3 * (w * t).sin())).abs() < 1e-15);
        assert!((f.vel_world_m_s[0] + w * (w * t).sin()).abs() < 1e-14);
        assert_eq!(c.duration_s(), None);
        let parsed: Circle = serde_json::from_str(
            r#"{"center": [0, 0, 1], "radius": [1, 1, 0.3], "freq_hz": [0.3, 0.3, 0.3]}"#,
        )
        .unwrap();
        assert_eq!(parsed, c);
        let h: Hover = serde_json::from_str(r#"{"position": [1, 2, 3]}"#).unwrap();
        assert_eq!(h.eval(5.0).pos_world_m, [1.0, 2.0, 3.0]);
        assert_eq!(h.eval(5.0).vel_world_m_s, [0.0; 3]);
        let l: Lissajous2D = serde_json::from_str(
            r#"{"A": 1, "B": 0.5, "a": 1.0, "b": 2.0, "delta": 0.3, "x_offset": 0.1, "y_offset": 0.2, "height": 1.5}"#,
        )
        .unwrap();
        let f = l.eval(0.4);
        assert!((f.pos_world_m[0] - (0.1 + (0.4f64 + 0.3).sin())).abs() < 1e-15);
        assert!((f.pos_world_m[1] - (0.2 + 0.5 * 0.8f64.sin())).abs() < 1e-15);
        assert_eq!(f.pos_world_m[2], 1.5);
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(48))]

        #[test]
        fn circle_derivatives_match_fd(
            c in prop::array::uniform3(-2.0f64..2.0),
            r in prop::array::uniform3(-2.0f64..2.0),
            f in prop::array::uniform3(-1.0f64..1.0),
            t in -5.0f64..20.0,
        ) {
            let circle = Circle { center_world_m: c, radius_m: r, freq_hz: f };
            check_fd(&circle, t, 2.0 * std::f64::consts::TAU)?;
        }

        #[test]
        fn lissajous_derivatives_match_fd(
            amp in prop::array::uniform3(-2.0f64..2.0),
            w in prop::array::uniform3(-6.0f64..6.0),
            ph in prop::array::uniform3(-3.2f64..3.2),
            o in prop::array::uniform3(-2.0f64..2.0),
            t in -5.0f64..20.0,
        ) {
            let l3 = Lissajous3D { offset_world_m: o, amplitude_m: amp, freq_rad_s: w, phase_rad: ph };
            check_fd(&l3, t, 12.0)?;
            let f = l3.eval(t);
            for i in 0..3 {
                let want = o[i] + amp[i] * (w[i] * t + ph[i]).sin();
                prop_assert!((f.pos_world_m[i] - want).abs() < 1e-12);
            }
            let l2 = Lissajous2D {
                amp_x_m: amp[0], amp_y_m: amp[1], freq_x_rad_s: w[0], freq_y_rad_s: w[1],
                phase_x_rad: ph[0], x_offset_m: o[0], y_offset_m: o[1], height_m: o[2],
            };
            check_fd(&l2, t, 12.0)?;
            let g = l2.eval(t);
            prop_assert_eq!(g.pos_world_m[2], o[2]);
            prop_assert!((g.pos_world_m[1] - (o[1] + amp[1] * (w[1] * t).sin())).abs() < 1e-12);
        }
    }
}
