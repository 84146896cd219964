//! SIMD lanes: every hot loop steps [`LANES`] vehicles at once in `f64x4` registers
//! (structure of arrays inside a chunk). A single vehicle is a chunk with one active lane, so
//! single and batched rollouts run the very same instructions and agree bit for bit.

pub use wide::f64x4 as V;

/// Vehicles per SIMD chunk.
pub const LANES: usize = 4;

#[inline(always)]
pub fn splat(x: f64) -> V {
    V::splat(x)
}

/// a·b + c with a single rounding (FMA on x86-64-v3). Lane-wise, hence deterministic.
#[inline(always)]
pub fn fma(a: V, b: V, c: V) -> V {
    a.mul_add(b, c)
}

#[inline(always)]
pub fn dot3(a: &[V; 3], b: &[V; 3]) -> V {
    fma(a[2], b[2], fma(a[1], b[1], a[0] * b[0]))
}

#[inline(always)]
pub fn cross3(a: &[V; 3], b: &[V; 3]) -> [V; 3] {
    [
        a[1].mul_sub(b[2], a[2] * b[1]),
        a[2].mul_sub(b[0], a[0] * b[2]),
        a[0].mul_sub(b[1], a[1] * b[0]),
    ]
}

#[inline(always)]
pub fn norm3(a: &[V; 3]) -> V {
    dot3(a, a).sqrt()
}

/// Gathers lane values: `out[i] = f(lane)[i]`.
#[inline(always)]
pub fn gather<const N: usize>(f: impl Fn(usize) -> [f64; N]) -> [V; N] {
    let rows: [[f64; N]; LANES] = std::array::from_fn(&f);
    std::array::from_fn(|i| V::new(std::array::from_fn(|l| rows[l][i])))
}

/// Extracts one lane of a small vector of lanes.
#[inline(always)]
pub fn lane<const N: usize>(v: &[V; N], l: usize) -> [f64; N] {
    std::array::from_fn(|i| v[i].to_array()[l])
}

/// Writes `value` into lane `l` of `v`.
#[inline]
pub fn set_lane<const N: usize>(v: &mut [V; N], l: usize, value: [f64; N]) {
    for i in 0..N {
        let mut a = v[i].to_array();
        a[l] = value[i];
        v[i] = V::new(a);
    }
}

/// Lane mask (all bits set where `m[l]`), for `select`.
#[inline(always)]
pub fn mask(m: [bool; LANES]) -> V {
    V::new(m.map(|b| if b { f64::from_bits(u64::MAX) } else { 0.0 }))
}

#[inline(always)]
pub fn blend3<const N: usize>(m: V, t: &[V; N], f: &[V; N]) -> [V; N] {
    std::array::from_fn(|i| m.select(t[i], f[i]))
}
