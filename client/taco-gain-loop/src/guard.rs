//! The training-envelope guard: a [`Tuner`] wrapper that answers the fallback (nominal) gains
//! itself, without asking the model, when the vehicle is far outside the states the predictor
//! was trained on.
//!
//! The datasets draw the initial state within ±0.2 m and ±0.3 m/s of the reference
//! (`DatagenConfig::pos_offset_m`, `vel_offset_m_s`); a vehicle 1 m off its reference after a
//! ZigZag corner asks the model to extrapolate, and the gains it then picks can drive the error
//! further up. Beyond the envelope the guard keeps the gains the controller was designed with.
//! Position error is |τ̄₀| (the first lookahead point is τ(t) − x); velocity error is
//! |v − τ̇(t)| with τ̇ from the first two lookahead points.

use taco_core::{FieldError, Gains};

use taco_core::LOOKAHEAD_DT_S;

use crate::tuner::{Snapshot, TuneError, TuneReply, TuneRequest, Tuner};

/// Where the guard stops trusting the model.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Envelope {
    pub max_pos_err_m: f64,
    pub max_vel_err_m_s: f64,
}

impl Envelope {
    /// Both limits finite and > 0; the error names the limit.
    pub fn validate(&self) -> Result<(), FieldError> {
        for (field, v) in [
            ("max_pos_err_m", self.max_pos_err_m),
            ("max_vel_err_m_s", self.max_vel_err_m_s),
        ] {
            if !(v.is_finite() && v > 0.0) {
                return Err(FieldError::new(
                    field,
                    format!("envelope limits must be finite and > 0, got {v}"),
                ));
            }
        }
        Ok(())
    }

    /// Position and velocity error of a snapshot, m and m/s.
    pub fn errors(s: &Snapshot) -> (f64, f64) {
        let [t0, t1] = [s.lookahead_m[0], s.lookahead_m[1]];
        let norm = |v: [f64; 3]| v.iter().map(|x| x * x).sum::<f64>().sqrt();
        let ref_vel: [f64; 3] = std::array::from_fn(|a| (t1[a] - t0[a]) / LOOKAHEAD_DT_S);
        (
            norm(t0),
            norm(std::array::from_fn(|a| s.vel_world_m_s[a] - ref_vel[a])),
        )
    }

    pub fn contains(&self, s: &Snapshot) -> bool {
        let (p, v) = Self::errors(s);
        p <= self.max_pos_err_m && v <= self.max_vel_err_m_s
    }
}

/// `inner` inside the envelope (always, without one), `fallback` outside.
pub struct Guarded<T> {
    inner: T,
    envelope: Option<Envelope>,
    fallback: Gains,
    guarded: std::sync::atomic::AtomicU64,
}

impl<T: Tuner> Guarded<T> {
    pub fn new(inner: T, envelope: Option<Envelope>, fallback: Gains) -> Self {
        Self {
            inner,
            envelope,
            fallback,
            guarded: Default::default(),
        }
    }

    /// Requests answered with the fallback so far.
    pub fn guarded(&self) -> u64 {
        self.guarded.load(std::sync::atomic::Ordering::Relaxed)
    }

    pub fn inner(&self) -> &T {
        &self.inner
    }
}

impl<T: Tuner> Tuner for Guarded<T> {
    async fn tune(&self, request: TuneRequest) -> Result<TuneReply, TuneError> {
        if self.envelope.is_none_or(|e| e.contains(&request.snapshot)) {
            return self.inner.tune(request).await;
        }
        self.guarded
            .fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        Ok(TuneReply {
            gains: self.fallback,
            predicted_cost: f64::NAN,
            server_compute_ms: 0.0,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::time::Duration;
    use taco_core::LOOKAHEAD_POINTS;

    struct Fixed;
    impl Tuner for Fixed {
        async fn tune(&self, _: TuneRequest) -> Result<TuneReply, TuneError> {
            Ok(TuneReply {
                gains: Gains::from_array([9.0; 8]),
                predicted_cost: 1.0,
                server_compute_ms: 0.0,
            })
        }
    }

    fn snap(offset_m: f64, vel_m_s: f64) -> Snapshot {
        // Reference moving at 1 m/s in x, vehicle `offset_m` behind it.
        Snapshot {
            pos_world_m: [0.0; 3],
            vel_world_m_s: [vel_m_s, 0.0, 0.0],
            quat_xyzw: [0.0, 0.0, 0.0, 1.0],
            omega_body_rad_s: [0.0; 3],
            lookahead_m: std::array::from_fn(|k| [offset_m + k as f64 * LOOKAHEAD_DT_S, 0.0, 0.0]),
        }
    }

    #[test]
    fn errors_come_from_the_lookahead() {
        let (p, v) = Envelope::errors(&snap(0.3, 1.5));
        assert!((p - 0.3).abs() < 1e-12);
        assert!((v - 0.5).abs() < 1e-9);
        assert_eq!(LOOKAHEAD_POINTS, 21);
    }

    #[test]
    fn outside_the_envelope_the_fallback_answers() {
        let rt = tokio::runtime::Builder::new_current_thread()
            .build()
            .unwrap();
        let g = Guarded::new(
            Fixed,
            Some(Envelope {
                max_pos_err_m: 0.5,
                max_vel_err_m_s: 1.0,
            }),
            Gains::NOMINAL,
        );
        let ask = |s| TuneRequest {
            vehicle_id: "v".into(),
            snapshot: s,
            current_gains: None,
            timeout: Duration::from_millis(100),
            airframe: None,
        };
        let inside = rt.block_on(g.tune(ask(snap(0.2, 1.2)))).unwrap();
        assert_eq!(inside.gains, Gains::from_array([9.0; 8]));
        let far = rt.block_on(g.tune(ask(snap(0.8, 1.0)))).unwrap();
        assert_eq!(far.gains, Gains::NOMINAL);
        let fast = rt.block_on(g.tune(ask(snap(0.0, 2.5)))).unwrap();
        assert_eq!(fast.gains, Gains::NOMINAL);
        assert_eq!(g.guarded(), 2);
    }

    #[test]
    fn envelopes_are_validated() {
        let ok = Envelope {
            max_pos_err_m: 0.5,
            max_vel_err_m_s: 1.0,
        };
        assert_eq!(ok.validate(), Ok(()));
        let e = Envelope {
            max_pos_err_m: f64::NAN,
            ..ok
        }
        .validate()
        .unwrap_err();
        assert_eq!(e.field, "max_pos_err_m");
        let e = Envelope {
            max_vel_err_m_s: 0.0,
            ..ok
        }
        .validate()
        .unwrap_err();
        assert_eq!(e.field, "max_vel_err_m_s");
    }
}
