//! Procedural solid textures (albedo as a function of the world point) and the shading model.
//!
//! Every surface has a [`Material`]. Its albedo at a world point `p` (metres) is built from
//! seeded gradient-noise fBm `n(p) = fbm(p / λ + o)` (see [`super::noise`]), `λ` the base
//! wavelength and `o` a per-material offset:
//!
//! | pattern | albedo |
//! |---|---|
//! | [`Pattern::Fbm`] | `mix(base, alt, S(n))`, `S` a smoothstep over `±`[`FBM_EDGE`] |
//! | [`Pattern::Stripes`] | soft stripes across `dir` (period `λ_s`), warped by `n`, + detail |
//! | [`Pattern::Blobs`] | soft-edged blobs `S(n)` over ±[`BLOB_EDGE`] plus fine fBm detail |
//! | [`Pattern::Uniform`] | `base` plus a faint `±`[`UNIFORM_RIPPLE`] ripple (low texture) |
//!
//! A low-frequency noise then shifts the colour towards `tint` ([`TINT_STRENGTH`]), and an
//! optional [`Inset`] (an axis-aligned region of the surface) overrides the albedo with a
//! uniform colour: the deliberate low-texture panel.
//!
//! All wavelengths are at least [`MIN_WAVELENGTH_M`] (the finest octave), i.e. several pixels
//! at the default resolution and room size, so the images are smooth at the rendered scale.
//!
//! Shading is view independent (brightness constancy holds exactly across views):
//! `colour = albedo · (AMBIENT + DIFFUSE · max(0, n · l))` with `l` = [`LIGHT_DIR`] towards
//! a fixed directional light.

use super::noise::{fbm, smoothstep};
use glam::DVec3;

/// Shortest noise wavelength used by any texture (metres): the finest fBm octave.
pub const MIN_WAVELENGTH_M: f64 = 0.08;
/// Half-width of the smoothstep that maps fBm to the base/alt mix in [`Pattern::Fbm`]
/// (fBm has a standard deviation of about 0.2, so this gives strong but smooth contrast).
pub const FBM_EDGE: f64 = 0.4;
/// Half-width of the smoothstep that turns fBm into soft blob edges in [`Pattern::Blobs`].
pub const BLOB_EDGE: f64 = 0.12;
/// Amplitude of the fine detail added on top of stripes and blobs (albedo units).
pub const DETAIL_AMPLITUDE: f64 = 0.12;
/// Phase warp of the stripes by fBm (radians per unit of noise).
pub const STRIPE_WARP_RAD: f64 = 4.0;
/// Amplitude of the residual ripple on [`Pattern::Uniform`] surfaces (albedo units): small
/// enough to be "low texture" (well under one grey level per pixel of gradient).
pub const UNIFORM_RIPPLE: f64 = 0.01;
/// Wavelength multiplier of the low-frequency tint noise relative to the base wavelength.
pub const TINT_WAVELENGTH_FACTOR: f64 = 3.0;
/// Strength of the colour shift towards the tint colour.
pub const TINT_STRENGTH: f64 = 0.35;
/// Octaves of the tint noise.
pub const TINT_OCTAVES: u32 = 1;
/// Seed offset of the tint noise relative to the material's noise seed.
pub const TINT_SEED_OFFSET: u32 = 0x5bd1_e995;
/// Seed offset of the detail noise relative to the material's noise seed.
pub const DETAIL_SEED_OFFSET: u32 = 0x27d4_eb2f;
/// Ambient term of the shading.
pub const AMBIENT: f64 = 0.6;
/// Diffuse (Lambert) term of the shading.
pub const DIFFUSE: f64 = 0.4;
/// Direction towards the light in the world frame (y is down, so the light is above, in front
/// and slightly left). Normalised at use.
pub const LIGHT_DIR: [f64; 3] = [-0.3, -1.0, -0.5];

/// The albedo pattern of a material.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Pattern {
    /// Multi-octave noise mixing two colours (marble / stone-like).
    Fbm,
    /// Soft stripes across a direction, phase-warped by noise.
    Stripes,
    /// Soft-edged blobs with fine detail.
    Blobs,
    /// Almost constant colour: a deliberately low-texture surface.
    Uniform,
}

/// A uniform-colour region of a surface, in world coordinates (an axis-aligned box; points
/// inside take `colour`).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Inset {
    /// Minimum corner, metres.
    pub min_m: DVec3,
    /// Maximum corner, metres.
    pub max_m: DVec3,
    /// Albedo inside the region, linear `[0, 1]`.
    pub colour: DVec3,
}

/// A procedural material.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Material {
    /// Pattern kind.
    pub pattern: Pattern,
    /// First colour (darker), linear `[0, 1]`.
    pub base: DVec3,
    /// Second colour (brighter), linear `[0, 1]`.
    pub alt: DVec3,
    /// Colour the low-frequency tint shifts towards.
    pub tint: DVec3,
    /// Base wavelength `λ` of the noise (metres).
    pub wavelength_m: f64,
    /// fBm octaves; the finest has wavelength `λ / 2^(octaves−1)` ≥ [`MIN_WAVELENGTH_M`].
    pub octaves: u32,
    /// Noise domain offset (lattice units), decorrelates surfaces.
    pub offset: DVec3,
    /// Unit direction across which stripes vary ([`Pattern::Stripes`]).
    pub stripe_dir: DVec3,
    /// Stripe period (metres).
    pub stripe_period_m: f64,
    /// Seed of the material's noise.
    pub noise_seed: u32,
    /// Optional uniform region.
    pub inset: Option<Inset>,
}

impl Material {
    /// Number of octaves such that the finest wavelength stays ≥ [`MIN_WAVELENGTH_M`], capped
    /// at `max_octaves`.
    pub fn octaves_for(wavelength_m: f64, max_octaves: u32) -> u32 {
        let mut n = 1;
        let mut w = wavelength_m;
        while n < max_octaves && w * 0.5 >= MIN_WAVELENGTH_M {
            w *= 0.5;
            n += 1;
        }
        n
    }

    /// Albedo at world point `p` (metres), linear `[0, 1]` per channel.
    pub fn albedo(&self, p: DVec3) -> DVec3 {
        if let Some(inset) = &self.inset
            && p.cmpge(inset.min_m).all()
            && p.cmple(inset.max_m).all()
        {
            return inset.colour;
        }
        let q = p / self.wavelength_m + self.offset;
        let colour = match self.pattern {
            Pattern::Fbm => {
                let n = fbm(self.noise_seed, q, self.octaves);
                self.base.lerp(self.alt, smoothstep(-FBM_EDGE, FBM_EDGE, n))
            }
            Pattern::Stripes => {
                let n = fbm(self.noise_seed, q, self.octaves);
                let phase = std::f64::consts::TAU * p.dot(self.stripe_dir) / self.stripe_period_m
                    + STRIPE_WARP_RAD * n;
                let s = 0.5 + 0.5 * phase.sin();
                self.base.lerp(self.alt, s) + DVec3::splat(DETAIL_AMPLITUDE * 2.0 * n)
            }
            Pattern::Blobs => {
                let n = fbm(self.noise_seed, q, self.octaves.min(2));
                let d = fbm(
                    self.noise_seed.wrapping_add(DETAIL_SEED_OFFSET),
                    q * 4.0,
                    self.octaves.saturating_sub(2).max(1),
                );
                self.base
                    .lerp(self.alt, smoothstep(-BLOB_EDGE, BLOB_EDGE, n))
                    + DVec3::splat(DETAIL_AMPLITUDE * 2.0 * d)
            }
            Pattern::Uniform => {
                let n = fbm(self.noise_seed, q, 1);
                self.base + DVec3::splat(UNIFORM_RIPPLE * n)
            }
        };
        let colour = if self.pattern == Pattern::Uniform {
            colour
        } else {
            let t = fbm(
                self.noise_seed.wrapping_add(TINT_SEED_OFFSET),
                q / TINT_WAVELENGTH_FACTOR,
                TINT_OCTAVES,
            );
            colour.lerp(
                self.tint,
                TINT_STRENGTH * smoothstep(-FBM_EDGE, FBM_EDGE, t),
            )
        };
        colour.clamp(DVec3::ZERO, DVec3::ONE)
    }
}

/// The view-independent shading factor for a surface with unit normal `normal`.
pub fn shading(normal: DVec3, light_dir: DVec3) -> f64 {
    AMBIENT + DIFFUSE * normal.dot(light_dir).max(0.0)
}

/// [`LIGHT_DIR`], normalised.
pub fn light_dir() -> DVec3 {
    DVec3::from_array(LIGHT_DIR).normalize()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn material(pattern: Pattern) -> Material {
        Material {
            pattern,
            base: DVec3::splat(0.2),
            alt: DVec3::splat(0.8),
            tint: DVec3::new(0.9, 0.3, 0.2),
            wavelength_m: 0.5,
            octaves: Material::octaves_for(0.5, 4),
            offset: DVec3::new(1.3, 2.7, -0.4),
            stripe_dir: DVec3::X,
            stripe_period_m: 0.3,
            noise_seed: 42,
            inset: None,
        }
    }

    #[test]
    fn octaves_respect_min_wavelength() {
        assert_eq!(Material::octaves_for(0.64, 10), 4);
        assert_eq!(Material::octaves_for(0.64, 2), 2);
        assert_eq!(Material::octaves_for(0.05, 4), 1);
    }

    #[test]
    fn textured_patterns_vary_and_uniform_does_not() {
        for (pattern, textured) in [
            (Pattern::Fbm, true),
            (Pattern::Stripes, true),
            (Pattern::Blobs, true),
            (Pattern::Uniform, false),
        ] {
            let m = material(pattern);
            let (mut lo, mut hi) = (f64::MAX, f64::MIN);
            for i in 0..400 {
                let p = DVec3::new(i as f64 * 0.013, 0.2 + i as f64 * 0.007, 1.0);
                let a = m.albedo(p);
                assert!(a.cmpge(DVec3::ZERO).all() && a.cmple(DVec3::ONE).all());
                lo = lo.min(a.x);
                hi = hi.max(a.x);
            }
            if textured {
                assert!(hi - lo > 0.2, "{pattern:?}: range {}", hi - lo);
            } else {
                assert!(hi - lo < 0.03, "{pattern:?}: range {}", hi - lo);
            }
        }
    }

    #[test]
    fn inset_overrides_albedo() {
        let mut m = material(Pattern::Fbm);
        let colour = DVec3::new(0.5, 0.4, 0.3);
        m.inset = Some(Inset {
            min_m: DVec3::ZERO,
            max_m: DVec3::ONE,
            colour,
        });
        assert_eq!(m.albedo(DVec3::splat(0.5)), colour);
        assert_ne!(m.albedo(DVec3::splat(1.5)), colour);
    }
}
