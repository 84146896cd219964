//! Piecewise degree-7 polynomial trajectories (the MinSnap representation of Mellinger & Kumar,
//! ICRA 2011; RotorPy `MinSnap`): per segment and per flat output (x, y, z, ψ) eight
//! ascending-power coefficients in **physical segment-local time** τ = t − t_i ∈ [0, Δt_i],
//! p_i(τ) = Σ_j c_ij τ^j.
//!
//! Also reads and writes the Crazyswarm / `uav_trajectories` CSV format: an optional header line
//! `Duration,x^0,...,x^7,y^0,...,y^7,z^0,...,z^7,yaw^0,...,yaw^7` and one 33-column row per piece.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use super::{ControlReference, FlatOutput, PolyPiece, Trajectory};

/// Coefficients per polynomial (degree 7).
pub const NUM_COEFFS: usize = 8;
/// Flat outputs carried per segment: x, y, z, yaw.
pub const NUM_AXES: usize = 4;
/// Columns of a Crazyswarm CSV row: duration + 4 × 8 coefficients.
pub const CSV_COLUMNS: usize = 1 + NUM_AXES * NUM_COEFFS;

/// Ascending-power coefficients of one degree-7 polynomial.
pub type Poly7 = [f64; NUM_COEFFS];
/// One segment: polynomials for x, y, z, yaw (in that order).
pub type SegmentCoeffs = [Poly7; NUM_AXES];

/// `FALLING[k][j] = j!/(j−k)!` (0 for j < k): the factor of τ^(j−k) in the k-th derivative of τ^j.
pub(crate) const FALLING: [[f64; NUM_COEFFS]; NUM_COEFFS] = {
    let mut t = [[0.0; NUM_COEFFS]; NUM_COEFFS];
    let mut k = 0;
    while k < NUM_COEFFS {
        let mut j = k;
        while j < NUM_COEFFS {
            let mut p = 1.0;
            let mut q = 0;
            while q < k {
                p *= (j - q) as f64;
                q += 1;
            }
            t[k][j] = p;
            j += 1;
        }
        k += 1;
    }
    t
};

/// k-th derivative of the polynomial `c` at `tau` (Horner on the differentiated coefficients).
#[inline(always)]
pub(crate) fn poly_derivative(c: &Poly7, k: usize, tau: f64) -> f64 {
    let mut acc = 0.0;
    let mut j = NUM_COEFFS;
    while j > k {
        j -= 1;
        acc = acc * tau + c[j] * FALLING[k][j];
    }
    acc
}

/// Value and derivatives 1..=4 of `c` at `tau`.
#[inline(always)]
fn poly_derivatives_0_to_4(c: &Poly7, tau: f64) -> [f64; 5] {
    [
        poly_derivative(c, 0, tau),
        poly_derivative(c, 1, tau),
        poly_derivative(c, 2, tau),
        poly_derivative(c, 3, tau),
        poly_derivative(c, 4, tau),
    ]
}

/// Invalid pieces passed to [`PiecewisePolynomial::new`].
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum PiecewiseError {
    #[error("a piecewise polynomial needs at least one segment")]
    NoSegments,
    #[error("{durations} durations but {segments} coefficient segments")]
    LengthMismatch { durations: usize, segments: usize },
    #[error("segment {segment}: duration {duration_s} s must be finite and positive")]
    BadDuration { segment: usize, duration_s: f64 },
    #[error("segment {segment}, {column}: coefficient {value} is not finite")]
    NonFiniteCoefficient {
        segment: usize,
        column: String,
        value: f64,
    },
    #[error("split time {t_s} s is not inside the trajectory (0, {duration_s}) s")]
    SplitOutside { t_s: f64, duration_s: f64 },
    #[error("time scale must be in 0.5 ..= 10, got {time_scale}")]
    BadTimeScale { time_scale: f64 },
    #[error("offset {offset_world_m:?} m is not finite")]
    BadOffset { offset_world_m: [f64; 3] },
}

/// The time scales [`PiecewisePolynomial::shifted_scaled`] accepts (Crazyswarm's `timescale`:
/// 2 flies a trajectory half as fast).
pub const TIME_SCALE_RANGE: std::ops::RangeInclusive<f64> = 0.5..=10.0;

/// Splits closer than this to a knot split at the knot, s.
const SPLIT_SNAP_S: f64 = 1e-9;

/// Malformed Crazyswarm CSV input. Lines and columns are 1-based, as an editor shows them.
#[derive(Debug, thiserror::Error)]
pub enum CsvError {
    #[error("trajectory CSV has no data rows")]
    Empty,
    #[error("line {line}: expected {CSV_COLUMNS} columns, found {found}")]
    ColumnCount { line: usize, found: usize },
    #[error("line {line}, column {column} ({name}): `{text}` is not a number")]
    NotANumber {
        line: usize,
        column: usize,
        name: String,
        text: String,
    },
    #[error("line {line}, column {column} ({name}): {value} is not finite")]
    NonFinite {
        line: usize,
        column: usize,
        name: String,
        value: f64,
    },
    #[error("line {line}, column 1 (Duration): duration {value} s must be positive")]
    NonPositiveDuration { line: usize, value: f64 },
    #[error("reading {path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
}

/// Name of a CSV column (0-based index): `Duration`, `x^0` … `yaw^7`.
pub fn csv_column_name(index: usize) -> String {
    const AXES: [&str; NUM_AXES] = ["x", "y", "z", "yaw"];
    match index {
        0 => "Duration".to_owned(),
        i if i < CSV_COLUMNS => format!("{}^{}", AXES[(i - 1) / NUM_COEFFS], (i - 1) % NUM_COEFFS),
        i => format!("column {}", i + 1),
    }
}

/// Piecewise degree-7 polynomial in x, y, z, yaw with physical segment-local time.
///
/// Evaluation finds the segment by binary search over the cumulative knot times (at an interior
/// knot the later segment is used) and evaluates by Horner's rule; it never allocates. Before
/// t = 0 it holds the start point, after the end the end point, with zero derivatives.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(try_from = "PiecewiseRepr", into = "PiecewiseRepr")]
pub struct PiecewisePolynomial {
    durations_s: Vec<f64>,
    /// Cumulative start times, `len = segments + 1`, `knot_times_s[0] = 0`.
    knot_times_s: Vec<f64>,
    coeffs: Vec<SegmentCoeffs>,
    start: FlatOutput,
    end: FlatOutput,
}

/// Serialised form: durations and physical coefficients only; validated on deserialisation.
#[derive(Serialize, Deserialize)]
struct PiecewiseRepr {
    durations_s: Vec<f64>,
    /// Per segment `[x, y, z, yaw]`, each 8 ascending-power coefficients.
    coeffs: Vec<SegmentCoeffs>,
}

impl TryFrom<PiecewiseRepr> for PiecewisePolynomial {
    type Error = PiecewiseError;
    fn try_from(r: PiecewiseRepr) -> Result<Self, Self::Error> {
        Self::new(r.durations_s, r.coeffs)
    }
}

impl From<PiecewisePolynomial> for PiecewiseRepr {
    fn from(p: PiecewisePolynomial) -> Self {
        Self {
            durations_s: p.durations_s,
            coeffs: p.coeffs,
        }
    }
}

impl PiecewisePolynomial {
    /// Builds a trajectory from segment durations and physical-time coefficients
    /// (`coeffs[i][axis][j]` multiplies τ^j, axis 0..4 = x, y, z, yaw).
    pub fn new(durations_s: Vec<f64>, coeffs: Vec<SegmentCoeffs>) -> Result<Self, PiecewiseError> {
        if coeffs.is_empty() {
            return Err(PiecewiseError::NoSegments);
        }
        if durations_s.len() != coeffs.len() {
            return Err(PiecewiseError::LengthMismatch {
                durations: durations_s.len(),
                segments: coeffs.len(),
            });
        }
        for (segment, &d) in durations_s.iter().enumerate() {
            if !(d.is_finite() && d > 0.0) {
                return Err(PiecewiseError::BadDuration {
                    segment,
                    duration_s: d,
                });
            }
        }
        for (segment, seg) in coeffs.iter().enumerate() {
            for (axis, poly) in seg.iter().enumerate() {
                for (j, &value) in poly.iter().enumerate() {
                    if !value.is_finite() {
                        return Err(PiecewiseError::NonFiniteCoefficient {
                            segment,
                            column: csv_column_name(1 + axis * NUM_COEFFS + j),
                            value,
                        });
                    }
                }
            }
        }
        let mut knot_times_s = Vec::with_capacity(durations_s.len() + 1);
        let mut t = 0.0;
        knot_times_s.push(t);
        for &d in &durations_s {
            t += d;
            knot_times_s.push(t);
        }
        let mut p = Self {
            durations_s,
            knot_times_s,
            coeffs,
            start: FlatOutput::default(),
            end: FlatOutput::default(),
        };
        let last = p.coeffs.len() - 1;
        p.start = hold(&p.eval_segment(0, 0.0));
        p.end = hold(&p.eval_segment(last, p.durations_s[last]));
        Ok(p)
    }

    /// Splits at `t_s` ∈ (0, T) into the part before (`None` when `t_s` is 0) and the part
    /// after, each in its own time from 0: `head` is flown on [0, t_s], `tail.eval(τ)` equals
    /// `self.eval(t_s + τ)`. The segment containing `t_s` is cut; its tail coefficients are the
    /// Taylor coefficients at the cut, c′_k = p⁽ᵏ⁾(τ₀)/k!. Used for receding-horizon
    /// trajectory adaptation: the tail is reshaped, `head.concat(&tail)` is flown on.
    pub fn split_at(&self, t_s: f64) -> Result<(Option<Self>, Self), PiecewiseError> {
        let duration_s = self.total_duration_s();
        if !(t_s.is_finite() && t_s > -SPLIT_SNAP_S && t_s < duration_s - SPLIT_SNAP_S) {
            return Err(PiecewiseError::SplitOutside { t_s, duration_s });
        }
        let i = self.segment_index(t_s);
        let mut tau0 = t_s - self.knot_times_s[i];
        let mut first = i;
        if tau0 < SPLIT_SNAP_S {
            tau0 = 0.0;
        } else if self.durations_s[i] - tau0 < SPLIT_SNAP_S {
            first = i + 1;
            tau0 = 0.0;
        }
        let mut head_d = self.durations_s[..first].to_vec();
        let mut head_c = self.coeffs[..first].to_vec();
        let mut tail_d = Vec::new();
        let mut tail_c = Vec::new();
        if tau0 > 0.0 {
            head_d.push(tau0);
            head_c.push(self.coeffs[first]);
            tail_d.push(self.durations_s[first] - tau0);
            let shifted: SegmentCoeffs = self.coeffs[first].map(|c| {
                let mut out = [0.0; NUM_COEFFS];
                let mut fact = 1.0;
                for (k, o) in out.iter_mut().enumerate() {
                    if k > 0 {
                        fact *= k as f64;
                    }
                    *o = poly_derivative(&c, k, tau0) / fact;
                }
                out
            });
            tail_c.push(shifted);
            first += 1;
        }
        tail_d.extend_from_slice(&self.durations_s[first..]);
        tail_c.extend_from_slice(&self.coeffs[first..]);
        let head = if head_d.is_empty() {
            None
        } else {
            Some(Self::new(head_d, head_c)?)
        };
        Ok((head, Self::new(tail_d, tail_c)?))
    }

    /// `self` followed by `next` (its time starts where `self` ends).
    pub fn concat(&self, next: &Self) -> Self {
        let mut d = self.durations_s.clone();
        d.extend_from_slice(&next.durations_s);
        let mut c = self.coeffs.clone();
        c.extend_from_slice(&next.coeffs);
        Self::new(d, c).expect("both parts are valid")
    }

    /// p'(t) = p(t / s) + offset: the trajectory moved by `offset_world_m` (x, y, z; yaw kept)
    /// and stretched in time by `time_scale` s (coefficient j of every piece divided by s^j,
    /// durations times s). uav_trajectories / Crazyswarm files start at the origin; this is
    /// how a user places and slows them.
    pub fn shifted_scaled(
        &self,
        offset_world_m: [f64; 3],
        time_scale: f64,
    ) -> Result<Self, PiecewiseError> {
        if !(time_scale.is_finite() && TIME_SCALE_RANGE.contains(&time_scale)) {
            return Err(PiecewiseError::BadTimeScale { time_scale });
        }
        if !offset_world_m.iter().all(|v| v.is_finite()) {
            return Err(PiecewiseError::BadOffset { offset_world_m });
        }
        let coeffs = self
            .coeffs
            .iter()
            .map(|seg| {
                let mut c = *seg;
                for (axis, poly) in c.iter_mut().enumerate() {
                    for (j, cj) in poly.iter_mut().enumerate() {
                        *cj /= time_scale.powi(j as i32);
                    }
                    if axis < 3 {
                        poly[0] += offset_world_m[axis];
                    }
                }
                c
            })
            .collect();
        let durations = self.durations_s.iter().map(|d| d * time_scale).collect();
        Self::new(durations, coeffs)
    }

    /// Number of polynomial pieces.
    pub fn num_segments(&self) -> usize {
        self.coeffs.len()
    }

    /// Segment durations Δt_i in seconds.
    pub fn durations_s(&self) -> &[f64] {
        &self.durations_s
    }

    /// Knot times t_0 = 0, t_1, …, t_m = T in seconds.
    pub fn knot_times_s(&self) -> &[f64] {
        &self.knot_times_s
    }

    /// Physical-time coefficients, `coeffs()[segment][axis][power]`.
    pub fn coeffs(&self) -> &[SegmentCoeffs] {
        &self.coeffs
    }

    /// Total duration T in seconds.
    pub fn total_duration_s(&self) -> f64 {
        self.knot_times_s[self.knot_times_s.len() - 1]
    }

    /// Index of the segment containing `t_s` (clamped to valid segments; interior knots belong
    /// to the later segment).
    #[inline]
    pub fn segment_index(&self, t_s: f64) -> usize {
        let m = self.coeffs.len();
        // Interior knots t_1..t_{m-1}: number of those ≤ t is the segment index.
        self.knot_times_s[1..m].partition_point(|&k| k <= t_s)
    }

    /// Evaluates segment `segment` at local time `tau_s` without clamping or holding (used for
    /// left/right limits at knots). Panics if `segment` is out of range.
    #[inline]
    pub fn eval_segment(&self, segment: usize, tau_s: f64) -> FlatOutput {
        let c = &self.coeffs[segment];
        let x = poly_derivatives_0_to_4(&c[0], tau_s);
        let y = poly_derivatives_0_to_4(&c[1], tau_s);
        let z = poly_derivatives_0_to_4(&c[2], tau_s);
        FlatOutput {
            pos_world_m: [x[0], y[0], z[0]],
            vel_world_m_s: [x[1], y[1], z[1]],
            acc_world_m_s2: [x[2], y[2], z[2]],
            jerk_world_m_s3: [x[3], y[3], z[3]],
            snap_world_m_s4: [x[4], y[4], z[4]],
            yaw_rad: poly_derivative(&c[3], 0, tau_s),
            yaw_rate_rad_s: poly_derivative(&c[3], 1, tau_s),
        }
    }

    /// Parses the Crazyswarm / `uav_trajectories` CSV format (header optional, blank lines
    /// ignored, cells may carry surrounding whitespace).
    pub fn from_csv_str(text: &str) -> Result<Self, CsvError> {
        let mut durations_s = Vec::new();
        let mut coeffs = Vec::new();
        let mut first = true;
        for (idx, raw) in text.lines().enumerate() {
            let line = idx + 1;
            if raw.trim().is_empty() {
                continue;
            }
            // A UTF-8 byte-order mark before the first cell is not part of it.
            let raw = if first {
                raw.trim_start_matches('\u{feff}')
            } else {
                raw
            };
            let mut cells: Vec<&str> = raw.split(',').map(str::trim).collect();
            // uav_trajectories (the Crazyswarm / Bitcraze examples) ends every line, the header
            // included, with a delimiter: one empty cell too many.
            if cells.len() == CSV_COLUMNS + 1 && cells.last() == Some(&"") {
                cells.pop();
            }
            let is_header = first && cells[0].eq_ignore_ascii_case("duration");
            first = false;
            if cells.len() != CSV_COLUMNS {
                return Err(CsvError::ColumnCount {
                    line,
                    found: cells.len(),
                });
            }
            if is_header {
                continue;
            }
            let mut row = [0.0; CSV_COLUMNS];
            for (column0, (cell, slot)) in cells.iter().zip(row.iter_mut()).enumerate() {
                let value: f64 = cell.parse().map_err(|_| CsvError::NotANumber {
                    line,
                    column: column0 + 1,
                    name: csv_column_name(column0),
                    text: (*cell).to_owned(),
                })?;
                if !value.is_finite() {
                    return Err(CsvError::NonFinite {
                        line,
                        column: column0 + 1,
                        name: csv_column_name(column0),
                        value,
                    });
                }
                *slot = value;
            }
            if row[0] <= 0.0 {
                return Err(CsvError::NonPositiveDuration {
                    line,
                    value: row[0],
                });
            }
            let mut seg = [[0.0; NUM_COEFFS]; NUM_AXES];
            for (axis, poly) in seg.iter_mut().enumerate() {
                poly.copy_from_slice(&row[1 + axis * NUM_COEFFS..1 + (axis + 1) * NUM_COEFFS]);
            }
            durations_s.push(row[0]);
            coeffs.push(seg);
        }
        if coeffs.is_empty() {
            return Err(CsvError::Empty);
        }
        // Every value was checked above, so construction cannot fail.
        Ok(Self::new(durations_s, coeffs).expect("validated CSV rows"))
    }

    /// Reads a Crazyswarm CSV file.
    pub fn from_csv_path(path: impl AsRef<Path>) -> Result<Self, CsvError> {
        let path = path.as_ref();
        let text = std::fs::read_to_string(path).map_err(|source| CsvError::Io {
            path: path.to_owned(),
            source,
        })?;
        Self::from_csv_str(&text)
    }

    /// Writes the Crazyswarm CSV format with header; numbers use Rust's shortest round-trip
    /// representation, so [`Self::from_csv_str`] reproduces the trajectory bit for bit.
    pub fn to_csv_string(&self) -> String {
        use std::fmt::Write;
        let mut out = String::new();
        let header: Vec<String> = (0..CSV_COLUMNS).map(csv_column_name).collect();
        out.push_str(&header.join(","));
        out.push('\n');
        for (d, seg) in self.durations_s.iter().zip(&self.coeffs) {
            write!(out, "{d:?}").expect("writing to a String");
            for v in seg.iter().flatten() {
                write!(out, ",{v:?}").expect("writing to a String");
            }
            out.push('\n');
        }
        out
    }

    /// Writes [`Self::to_csv_string`] to a file.
    pub fn write_csv(&self, path: impl AsRef<Path>) -> std::io::Result<()> {
        std::fs::write(path, self.to_csv_string())
    }
}

/// The held state: same position and yaw, all derivatives zero.
fn hold(f: &FlatOutput) -> FlatOutput {
    FlatOutput {
        pos_world_m: f.pos_world_m,
        yaw_rad: f.yaw_rad,
        ..FlatOutput::default()
    }
}

impl Trajectory for PiecewisePolynomial {
    #[inline]
    fn eval(&self, t_s: f64) -> FlatOutput {
        // NaN is sent to the start.
        if t_s.is_nan() || t_s < 0.0 {
            return self.start;
        }
        if t_s > self.total_duration_s() {
            return self.end;
        }
        let i = self.segment_index(t_s);
        self.eval_segment(i, t_s - self.knot_times_s[i])
    }

    fn duration_s(&self) -> Option<f64> {
        Some(self.total_duration_s())
    }

    #[inline]
    fn eval_control(&self, t_s: f64) -> ControlReference {
        match self.poly_piece(t_s) {
            Some(piece) => piece.control_reference(),
            None if t_s > self.total_duration_s() => ControlReference::from(&self.end),
            None => ControlReference::from(&self.start),
        }
    }

    #[inline]
    fn poly_piece(&self, t_s: f64) -> Option<PolyPiece<'_>> {
        // NaN and times outside [0, T] hold the end points (handled by `eval_control`).
        if !(t_s >= 0.0 && t_s <= self.total_duration_s()) {
            return None;
        }
        let i = self.segment_index(t_s);
        Some(PolyPiece {
            coeffs: &self.coeffs[i],
            tau_s: t_s - self.knot_times_s[i],
        })
    }
}

#[cfg(test)]
#[allow(clippy::needless_range_loop)] // per-axis indexing reads more clearly in tests
mod tests {
    #[test]
    fn shifted_scaled_moves_and_slows() {
        let p = PiecewisePolynomial::new(
            vec![1.0, 2.0],
            vec![
                {
                    let mut c = [[0.0; 8]; 4];
                    c[0] = [0.1, 0.5, 0.2, 0.0, 0.0, 0.0, 0.0, 0.3];
                    c[2][2] = 0.7;
                    c[3][1] = 0.2;
                    c
                },
                [[0.4, -0.1, 0.05, 0.0, 0.0, 0.0, 0.0, 0.0]; 4],
            ],
        )
        .unwrap();
        let off = [0.5, -0.5, 1.0];
        let q = p.shifted_scaled(off, 2.0).unwrap();
        assert_eq!(q.durations_s(), &[2.0, 4.0]);
        for t in [0.0, 0.3, 0.99, 1.5, 2.9] {
            let (a, b) = (p.eval(t), q.eval(2.0 * t));
            for k in 0..3 {
                assert!((b.pos_world_m[k] - a.pos_world_m[k] - off[k]).abs() < 1e-12);
                assert!((b.vel_world_m_s[k] - 0.5 * a.vel_world_m_s[k]).abs() < 1e-12);
            }
            assert!((b.yaw_rad - a.yaw_rad).abs() < 1e-12);
        }
        assert_eq!(p.shifted_scaled([0.0; 3], 1.0).unwrap(), p);
        for s in [0.1, 11.0, f64::NAN] {
            let e = p.shifted_scaled(off, s).unwrap_err();
            assert!(matches!(e, PiecewiseError::BadTimeScale { .. }), "{e}");
        }
        let e = p
            .shifted_scaled([0.0, f64::INFINITY, 0.0], 1.0)
            .unwrap_err();
        assert!(e.to_string().contains("not finite"), "{e}");
    }

    use super::*;
    use proptest::prelude::*;

    /// Straightforward Σ_j c_j · j!/(j−k)! · τ^(j−k) with `powi`, independent of Horner;
    /// also returns Σ |terms| as the scale for rounding-error tolerances.
    fn direct_poly(c: &Poly7, k: usize, tau: f64) -> (f64, f64) {
        let terms = (k..NUM_COEFFS).map(|j| {
            let f: f64 = (0..k).map(|q| (j - q) as f64).product();
            c[j] * f * tau.powi((j - k) as i32)
        });
        terms.fold((0.0, 0.0), |(s, a), v| (s + v, a + v.abs()))
    }

    fn sample_poly() -> PiecewisePolynomial {
        let mut a = [[0.0; 8]; 4];
        let mut b = [[0.0; 8]; 4];
        for axis in 0..4 {
            for j in 0..8 {
                a[axis][j] = (axis as f64 + 1.0) * 0.1 * (j as f64 - 3.5);
                b[axis][j] = -(axis as f64) * 0.05 * j as f64 + 0.3;
            }
        }
        PiecewisePolynomial::new(vec![1.5, 0.75], vec![a, b]).unwrap()
    }

    fn close(a: &FlatOutput, b: &FlatOutput, tol: f64) -> bool {
        let v = |f: &FlatOutput| {
            let mut v = Vec::new();
            for x in [
                f.pos_world_m,
                f.vel_world_m_s,
                f.acc_world_m_s2,
                f.jerk_world_m_s3,
            ] {
                v.extend(x);
            }
            v.push(f.yaw_rad);
            v
        };
        v(a).iter()
            .zip(v(b))
            .all(|(x, y)| (x - y).abs() <= tol * (1.0 + y.abs()))
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(64))]
        /// Splitting anywhere and concatenating again is the same trajectory; the tail is the
        /// original shifted by the split time.
        #[test]
        fn split_then_concat_is_the_identity(t in 0.0f64..2.2499) {
            let p = sample_poly();
            let (head, tail) = p.split_at(t).unwrap();
            prop_assert!((tail.total_duration_s() - (2.25 - t)).abs() < 1e-12);
            // Up to just before the end (the end itself is held: derivatives zero).
            for k in 0..50 {
                let tau = tail.total_duration_s() * k as f64 / 50.0;
                prop_assert!(close(&tail.eval(tau), &p.eval(t + tau), 1e-9), "tail at {tau}");
            }
            let whole = match &head {
                Some(h) => {
                    prop_assert!((h.total_duration_s() - t).abs() < 1e-12);
                    h.concat(&tail)
                }
                None => tail.clone(),
            };
            for k in 0..90 {
                let s = k as f64 * 0.025;
                prop_assert!(close(&whole.eval(s), &p.eval(s), 1e-9), "whole at {s}");
            }
        }
    }

    #[test]
    fn split_at_knots_adds_no_sliver_and_rejects_the_outside() {
        let p = sample_poly();
        let (h, t) = p.split_at(1.5).unwrap();
        assert_eq!(h.unwrap().num_segments(), 1);
        assert_eq!(t.num_segments(), 1);
        assert_eq!(t.coeffs()[0], p.coeffs()[1]);
        let (h, t) = p.split_at(0.0).unwrap();
        assert!(h.is_none());
        assert_eq!(t, p);
        for bad in [-0.1, 2.25, 3.0, f64::NAN] {
            assert!(matches!(
                p.split_at(bad),
                Err(PiecewiseError::SplitOutside { .. })
            ));
        }
    }

    #[test]
    fn eval_control_matches_eval() {
        let p = sample_poly();
        for k in -10..=240 {
            let t = k as f64 * 0.01;
            let (f, c) = (p.eval(t), p.eval_control(t));
            let close = |a: f64, b: f64| (a - b).abs() <= 1e-12 * (1.0 + a.abs());
            for a in 0..3 {
                assert!(close(f.pos_world_m[a], c.pos_world_m[a]), "t {t} pos");
                assert!(close(f.vel_world_m_s[a], c.vel_world_m_s[a]), "t {t} vel");
                assert!(close(f.acc_world_m_s2[a], c.acc_world_m_s2[a]), "t {t} acc");
            }
            assert!(close(f.yaw_rad, c.yaw_rad) && close(f.yaw_rate_rad_s, c.yaw_rate_rad_s));
            assert_eq!(
                p.poly_piece(t).is_some(),
                (0.0..=p.total_duration_s()).contains(&t)
            );
        }
        assert!(p.poly_piece(f64::NAN).is_none());
    }

    #[test]
    fn falling_factorials() {
        assert_eq!(FALLING[0], [1.0; 8]);
        assert_eq!(FALLING[4][4], 24.0);
        assert_eq!(FALLING[4][7], 840.0);
        assert_eq!(FALLING[3][2], 0.0);
        assert_eq!(FALLING[7][7], 5040.0);
    }

    #[test]
    fn holds_start_and_end() {
        let p = sample_poly();
        let s = p.eval(-1.0);
        assert_eq!(s.pos_world_m, p.eval_segment(0, 0.0).pos_world_m);
        assert_eq!(s.vel_world_m_s, [0.0; 3]);
        assert_eq!(p.eval(f64::NAN), s);
        let e = p.eval(10.0);
        assert_eq!(e.pos_world_m, p.eval_segment(1, 0.75).pos_world_m);
        assert_eq!(e.yaw_rad, p.eval_segment(1, 0.75).yaw_rad);
        assert_eq!(e.snap_world_m_s4, [0.0; 3]);
        assert_eq!(e.yaw_rate_rad_s, 0.0);
        assert_eq!(p.duration_s(), Some(2.25));
        // At the final instant the polynomial itself is evaluated.
        assert_eq!(p.eval(2.25), p.eval_segment(1, 0.75));
        // Interior knot → later segment.
        assert_eq!(p.segment_index(1.5), 1);
        assert_eq!(p.segment_index(1.4999), 0);
        assert_eq!(p.eval(1.5), p.eval_segment(1, 0.0));
    }

    #[test]
    fn csv_round_trip_and_header_optional() {
        let p = sample_poly();
        let text = p.to_csv_string();
        assert!(text.starts_with("Duration,x^0,x^1,"));
        assert!(text.lines().next().unwrap().ends_with("yaw^6,yaw^7"));
        assert_eq!(PiecewisePolynomial::from_csv_str(&text).unwrap(), p);
        let no_header: String = text.lines().skip(1).map(|l| format!("{l}\r\n")).collect();
        assert_eq!(PiecewisePolynomial::from_csv_str(&no_header).unwrap(), p);
        // serde_json (without `float_roundtrip`) may differ in the last bit.
        let json = serde_json::to_string(&p).unwrap();
        let back: PiecewisePolynomial = serde_json::from_str(&json).unwrap();
        assert_eq!(back.durations_s(), p.durations_s());
        for (a, b) in back
            .coeffs()
            .iter()
            .flatten()
            .flatten()
            .zip(p.coeffs().iter().flatten().flatten())
        {
            assert!((a - b).abs() <= 1e-15 * b.abs());
        }
        assert!(
            serde_json::from_str::<PiecewisePolynomial>(r#"{"durations_s":[],"coeffs":[]}"#)
                .is_err()
        );
    }

    /// The shapes the format's producers write: uav_trajectories' trailing delimiter on every
    /// line (header included), `duration` in lower case, CRLF, a byte-order mark, blank lines,
    /// spaces around cells.
    #[test]
    fn csv_shapes_of_other_producers() {
        let p = sample_poly();
        let text = p.to_csv_string();
        let trailing: String = text.lines().map(|l| format!("{l},\n")).collect();
        assert_eq!(PiecewisePolynomial::from_csv_str(&trailing).unwrap(), p);
        let lower_crlf: String = text
            .replacen("Duration", "duration", 1)
            .lines()
            .map(|l| format!("{l}\r\n\r\n"))
            .collect();
        assert_eq!(PiecewisePolynomial::from_csv_str(&lower_crlf).unwrap(), p);
        let bom_spaced: String = format!("\u{feff}{}", text.replace(',', " , "));
        assert_eq!(PiecewisePolynomial::from_csv_str(&bom_spaced).unwrap(), p);
        // Only one empty trailing cell is a delimiter; two, or a trailing value, are refused.
        let two: String = text.lines().map(|l| format!("{l},,\n")).collect();
        assert!(matches!(
            PiecewisePolynomial::from_csv_str(&two),
            Err(CsvError::ColumnCount { line: 1, found: 35 })
        ));
    }

    #[test]
    fn csv_file_io() {
        let p = sample_poly();
        let path = std::env::temp_dir().join(format!("taco_traj_test_{}.csv", std::process::id()));
        p.write_csv(&path).unwrap();
        assert_eq!(PiecewisePolynomial::from_csv_path(&path).unwrap(), p);
        std::fs::remove_file(&path).unwrap();
        assert!(matches!(
            PiecewisePolynomial::from_csv_path(&path),
            Err(CsvError::Io { .. })
        ));
    }

    #[test]
    fn csv_errors_name_line_and_column() {
        let row = |d: &str, x3: &str| {
            let mut cells = vec![d.to_owned()];
            cells.extend((1..CSV_COLUMNS).map(|i| {
                if i == 4 {
                    x3.to_owned()
                } else {
                    "0.5".to_owned()
                }
            }));
            cells.join(",")
        };
        let good = row("1.0", "2.0");
        assert!(matches!(
            PiecewisePolynomial::from_csv_str(""),
            Err(CsvError::Empty)
        ));
        let header = (0..CSV_COLUMNS)
            .map(csv_column_name)
            .collect::<Vec<_>>()
            .join(",");
        assert!(matches!(
            PiecewisePolynomial::from_csv_str(&format!("{header}\n\n")),
            Err(CsvError::Empty)
        ));
        let text = format!("{header}\n{good}\n{}\n", row("1.0", "abc"));
        match PiecewisePolynomial::from_csv_str(&text) {
            Err(CsvError::NotANumber {
                line, column, name, ..
            }) => assert_eq!((line, column, name.as_str()), (3, 5, "x^3")),
            other => panic!("{other:?}"),
        }
        let msg = PiecewisePolynomial::from_csv_str(&text)
            .unwrap_err()
            .to_string();
        assert!(
            msg.contains("line 3") && msg.contains("column 5") && msg.contains("x^3"),
            "{msg}"
        );
        match PiecewisePolynomial::from_csv_str(&format!("{good}\n{}", row("1.0", "inf"))) {
            Err(CsvError::NonFinite { line, column, .. }) => assert_eq!((line, column), (2, 5)),
            other => panic!("{other:?}"),
        }
        match PiecewisePolynomial::from_csv_str(&row("0", "1")) {
            Err(CsvError::NonPositiveDuration { line, .. }) => assert_eq!(line, 1),
            other => panic!("{other:?}"),
        }
        match PiecewisePolynomial::from_csv_str(&format!("{good}\n1,2,3")) {
            Err(CsvError::ColumnCount { line, found }) => assert_eq!((line, found), (2, 3)),
            other => panic!("{other:?}"),
        }
        match PiecewisePolynomial::from_csv_str(&format!("{good},7")) {
            Err(CsvError::ColumnCount { line, found }) => assert_eq!((line, found), (1, 34)),
            other => panic!("{other:?}"),
        }
    }

    #[test]
    fn constructor_validation() {
        assert_eq!(
            PiecewisePolynomial::new(vec![], vec![]),
            Err(PiecewiseError::NoSegments)
        );
        let c = [[0.0; 8]; 4];
        assert!(matches!(
            PiecewisePolynomial::new(vec![1.0, 2.0], vec![c]),
            Err(PiecewiseError::LengthMismatch { .. })
        ));
        assert!(matches!(
            PiecewisePolynomial::new(vec![-1.0], vec![c]),
            Err(PiecewiseError::BadDuration { .. })
        ));
        let mut bad = c;
        bad[2][5] = f64::NAN;
        match PiecewisePolynomial::new(vec![1.0], vec![bad]) {
            Err(PiecewiseError::NonFiniteCoefficient { column, .. }) => assert_eq!(column, "z^5"),
            other => panic!("{other:?}"),
        }
    }

    fn coeff_strategy() -> impl Strategy<Value = SegmentCoeffs> {
        prop::array::uniform4(prop::array::uniform8(-5.0f64..5.0))
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(48))]

        /// A CSV-imported trajectory evaluates to the polynomials its rows encode.
        #[test]
        fn csv_evaluates_to_encoded_polynomial(
            segs in prop::collection::vec((0.05f64..2.0, coeff_strategy()), 1..6),
            u in 0.0f64..1.0,
        ) {
            let mut text = String::new();
            for (d, c) in &segs {
                text.push_str(&format!("{d}"));
                for v in c.iter().flatten() {
                    text.push_str(&format!(",{v}"));
                }
                text.push('\n');
            }
            let p = PiecewisePolynomial::from_csv_str(&text).unwrap();
            prop_assert_eq!(p.num_segments(), segs.len());
            let total: f64 = segs.iter().map(|s| s.0).sum();
            let t = u * total;
            let i = p.segment_index(t);
            let start: f64 = segs[..i].iter().map(|s| s.0).sum();
            let tau = t - start;
            prop_assert!(tau >= -1e-12 && tau <= segs[i].0 + 1e-12);
            let f = p.eval(t);
            let c = &segs[i].1;
            let close = |got: f64, (exp, scale): (f64, f64)| (got - exp).abs() <= 1e-13 * (1.0 + scale);
            for axis in 0..3 {
                let want = [
                    (f.pos_world_m[axis], 0),
                    (f.vel_world_m_s[axis], 1),
                    (f.acc_world_m_s2[axis], 2),
                    (f.jerk_world_m_s3[axis], 3),
                    (f.snap_world_m_s4[axis], 4),
                ];
                for (got, k) in want {
                    let exp = direct_poly(&c[axis], k, tau);
                    prop_assert!(close(got, exp), "axis {} k {}: {} vs {:?}", axis, k, got, exp);
                }
            }
            prop_assert!(close(f.yaw_rad, direct_poly(&c[3], 0, tau)));
            prop_assert!(close(f.yaw_rate_rad_s, direct_poly(&c[3], 1, tau)));
            // Writing and re-reading is exact.
            let back = PiecewisePolynomial::from_csv_str(&p.to_csv_string()).unwrap();
            prop_assert_eq!(back, p);
        }
    }
}
