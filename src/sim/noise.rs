//! Seeded 3D gradient noise (Perlin's improved noise) and its fractal sum (fBm).
//!
//! - Lattice: integer points of `R³`; each corner gets one of 16 cube-edge gradients through
//!   an integer hash of `(seed, x, y, z)` (multiplicative lattice hash followed by one
//!   xor-shift-multiply round). No tables, no global state: the same `(seed, p)` gives the
//!   same bits.
//! - `noise(p) = Σ_corners w(f) · (g_c · (p − c))` with the quintic fade
//!   `w(t) = 6t⁵ − 15t⁴ + 10t³` (C² continuous). The value lies in about `[−1, 1]`, is 0 on the
//!   lattice and its spectrum is concentrated around one cycle per lattice unit, so it is
//!   band-limited once the lattice spacing covers a few pixels.
//! - `fbm(p) = Σ_k gain^k noise_k(lacunarity^k p) / Σ_k gain^k`, with a different seed per
//!   octave ([`OCTAVE_SEED_STEP`]) so that octaves do not share lattice artefacts.

use glam::DVec3;

/// The 12 edge-midpoint gradients of the cube, padded to 16 with four of them repeated so
/// that a gradient is picked with a bit mask (Perlin 2002).
const GRADIENTS: [[f64; 3]; 16] = [
    [1.0, 1.0, 0.0],
    [-1.0, 1.0, 0.0],
    [1.0, -1.0, 0.0],
    [-1.0, -1.0, 0.0],
    [1.0, 0.0, 1.0],
    [-1.0, 0.0, 1.0],
    [1.0, 0.0, -1.0],
    [-1.0, 0.0, -1.0],
    [0.0, 1.0, 1.0],
    [0.0, -1.0, 1.0],
    [0.0, 1.0, -1.0],
    [0.0, -1.0, -1.0],
    [1.0, 1.0, 0.0],
    [-1.0, 1.0, 0.0],
    [0.0, -1.0, 1.0],
    [0.0, -1.0, -1.0],
];

/// Lattice hash multiplier for x (large odd constants, Teschner et al. 2003 style).
const HASH_X: u32 = 0x8da6_b343;
/// Lattice hash multiplier for y.
const HASH_Y: u32 = 0xd816_3841;
/// Lattice hash multiplier for z.
const HASH_Z: u32 = 0xcb1a_b31f;
/// Shift that keeps the top 4 bits of the hash (an index into the 16 [`GRADIENTS`]).
const GRADIENT_SHIFT: u32 = 28;
/// Seed increment between fBm octaves (the golden-ratio constant of 32-bit hashing).
pub const OCTAVE_SEED_STEP: u32 = 0x9e37_79b9;
/// Frequency ratio between successive fBm octaves.
pub const LACUNARITY: f64 = 2.0;
/// Amplitude ratio between successive fBm octaves.
pub const GAIN: f64 = 0.5;

/// Multiplier of the hash finaliser (from MurmurHash3's `fmix32`).
const MIX_MUL: u32 = 0x85eb_ca6b;

/// A short xor-shift-multiply finaliser (one round of MurmurHash3's `fmix32`): enough
/// avalanche to pick one of 16 gradients from the high bits.
#[inline]
fn mix32(mut h: u32) -> u32 {
    h ^= h >> 16;
    h = h.wrapping_mul(MIX_MUL);
    h ^= h >> 13;
    h
}

/// Hash of a lattice corner.
#[inline]
fn hash3(seed: u32, x: i32, y: i32, z: i32) -> u32 {
    mix32(
        seed ^ (x as u32).wrapping_mul(HASH_X)
            ^ (y as u32).wrapping_mul(HASH_Y)
            ^ (z as u32).wrapping_mul(HASH_Z),
    )
}

/// `g_c · (dx, dy, dz)` for the gradient of corner `(x, y, z)`.
#[inline]
fn corner(seed: u32, x: i32, y: i32, z: i32, dx: f64, dy: f64, dz: f64) -> f64 {
    let g = GRADIENTS[(hash3(seed, x, y, z) >> GRADIENT_SHIFT) as usize];
    g[0] * dx + g[1] * dy + g[2] * dz
}

/// Quintic fade `6t⁵ − 15t⁴ + 10t³`.
#[inline]
fn fade(t: f64) -> f64 {
    t * t * t * (t * (t * 6.0 - 15.0) + 10.0)
}

/// Linear interpolation.
#[inline]
fn lerp(a: f64, b: f64, t: f64) -> f64 {
    a + (b - a) * t
}

/// `floor(x)` as an integer and the fractional part `x − floor(x)`, without a libm call
/// (inputs stay far inside the i32 range at scene scale; `as` saturates beyond it).
#[inline]
fn floor_frac(x: f64) -> (i32, f64) {
    let t = x as i32; // truncates towards zero
    let i = if f64::from(t) > x { t - 1 } else { t };
    (i, x - f64::from(i))
}

/// Gradient noise at `p` (lattice units), in about `[−1, 1]`.
pub fn gradient_noise(seed: u32, p: DVec3) -> f64 {
    let (x0, fx) = floor_frac(p.x);
    let (y0, fy) = floor_frac(p.y);
    let (z0, fz) = floor_frac(p.z);
    let f = DVec3::new(fx, fy, fz);
    let (x1, y1, z1) = (x0.wrapping_add(1), y0.wrapping_add(1), z0.wrapping_add(1));
    let (u, v, w) = (fade(f.x), fade(f.y), fade(f.z));
    let (fx1, fy1, fz1) = (f.x - 1.0, f.y - 1.0, f.z - 1.0);

    let c000 = corner(seed, x0, y0, z0, f.x, f.y, f.z);
    let c100 = corner(seed, x1, y0, z0, fx1, f.y, f.z);
    let c010 = corner(seed, x0, y1, z0, f.x, fy1, f.z);
    let c110 = corner(seed, x1, y1, z0, fx1, fy1, f.z);
    let c001 = corner(seed, x0, y0, z1, f.x, f.y, fz1);
    let c101 = corner(seed, x1, y0, z1, fx1, f.y, fz1);
    let c011 = corner(seed, x0, y1, z1, f.x, fy1, fz1);
    let c111 = corner(seed, x1, y1, z1, fx1, fy1, fz1);

    let x00 = lerp(c000, c100, u);
    let x10 = lerp(c010, c110, u);
    let x01 = lerp(c001, c101, u);
    let x11 = lerp(c011, c111, u);
    lerp(lerp(x00, x10, v), lerp(x01, x11, v), w)
}

/// Fractal sum of `octaves` gradient-noise octaves at `p` (lattice units of the first
/// octave), normalised by the total amplitude; `octaves = 0` gives 0.
pub fn fbm(seed: u32, p: DVec3, octaves: u32) -> f64 {
    let mut sum = 0.0;
    let mut norm = 0.0;
    let mut amp = 1.0;
    let mut freq = 1.0;
    let mut s = seed;
    for _ in 0..octaves {
        sum += amp * gradient_noise(s, p * freq);
        norm += amp;
        amp *= GAIN;
        freq *= LACUNARITY;
        s = s.wrapping_add(OCTAVE_SEED_STEP);
    }
    if norm > 0.0 { sum / norm } else { 0.0 }
}

/// Hermite smoothstep: 0 below `e0`, 1 above `e1`, `t²(3 − 2t)` between.
#[inline]
pub fn smoothstep(e0: f64, e1: f64, x: f64) -> f64 {
    let t = ((x - e0) / (e1 - e0)).clamp(0.0, 1.0);
    t * t * (3.0 - 2.0 * t)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn noise_is_zero_on_lattice_and_bounded() {
        assert_eq!(gradient_noise(7, DVec3::new(3.0, -2.0, 5.0)), 0.0);
        let mut max_abs: f64 = 0.0;
        let mut sum_sq = 0.0;
        let n = 4000;
        for i in 0..n {
            let t = i as f64 * 0.137;
            let v = gradient_noise(11, DVec3::new(t, t * 0.71 + 0.3, t * 0.29 - 1.7));
            max_abs = max_abs.max(v.abs());
            sum_sq += v * v;
        }
        assert!(max_abs <= 1.1, "max |noise| = {max_abs}");
        let rms = (sum_sq / n as f64).sqrt();
        assert!(rms > 0.1, "noise is nearly flat: rms {rms}");
    }

    #[test]
    fn noise_depends_on_seed_and_is_continuous() {
        let p = DVec3::new(0.37, 1.21, -0.55);
        assert_ne!(gradient_noise(1, p), gradient_noise(2, p));
        let eps = 1e-6;
        let d = gradient_noise(1, p + DVec3::splat(eps)) - gradient_noise(1, p);
        assert!(d.abs() < 1e-4, "jump of {d} over {eps}");
    }

    #[test]
    fn fbm_is_normalised() {
        let mut max_abs: f64 = 0.0;
        for i in 0..2000 {
            let t = i as f64 * 0.0731;
            max_abs = max_abs.max(fbm(5, DVec3::new(t, -t * 0.5, 2.0 * t), 4).abs());
        }
        assert!(max_abs <= 1.1 && max_abs > 0.05, "max |fbm| = {max_abs}");
        assert_eq!(fbm(5, DVec3::ONE, 0), 0.0);
    }
}
