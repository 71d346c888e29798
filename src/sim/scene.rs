//! The room: an axis-aligned box seen from inside plus analytic objects, with ray casting and
//! a signed clearance (distance to the nearest surface).
//!
//! World frame: x right, **y down**, z forward (the camera convention at the identity pose),
//! metres. The room is `|x| ≤ 2`, `|y| ≤ 1.5`, `|z| ≤ 3` ([`ROOM_HALF_EXTENTS_M`]): the floor
//! is the plane `y = +1.5`, the ceiling `y = −1.5`, the back wall `z = +3`.
//!
//! Rays are `o + t d` with `d` *not* normalised: the renderer passes `d = R (x, y, 1)` for the
//! normalised image point `(x, y)`, so the hit parameter `t` is the z-depth in the camera.
//!
//! The layout is fixed (it does not depend on the seed), so the camera paths' clearance is
//! guaranteed for every seed; the seed drives the materials ([`build_materials`]).
//!
//! | surface | material | notes |
//! |---|---|---|
//! | floor | fBm | |
//! | ceiling | uniform | low texture |
//! | left wall (x = −2) | stripes | vertical soft stripes |
//! | right wall (x = +2) | blobs | |
//! | back wall (z = +3) | fBm | uniform panel [`PANEL_MIN_M`]..[`PANEL_MAX_M`] (low texture) |
//! | front wall (z = −3) | fBm | |
//! | objects | fBm / stripes / blobs | crates, low box, pedestal + sphere, floating sphere, shelf |

use super::texture::{Inset, Material, Pattern};
use glam::{DVec2, DVec3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// Half extents of the room box (metres): 4 m wide (x), 3 m high (y), 6 m deep (z).
pub const ROOM_HALF_EXTENTS_M: [f64; 3] = [2.0, 1.5, 3.0];
/// Minimum corner of the uniform low-texture panel on the back wall (metres).
pub const PANEL_MIN_M: [f64; 3] = [0.45, -1.15, 2.9];
/// Maximum corner of the uniform low-texture panel on the back wall (metres).
pub const PANEL_MAX_M: [f64; 3] = [1.45, -0.4, 3.1];
/// Smallest ray parameter accepted as a hit (avoids self-hits at the origin).
pub const T_MIN: f64 = 1e-6;
/// Range of the base (darker) colour channels drawn from the seed.
const BASE_COLOUR_RANGE: (f64, f64) = (0.12, 0.45);
/// Range of the alternate (brighter) colour channels drawn from the seed.
const ALT_COLOUR_RANGE: (f64, f64) = (0.55, 0.92);
/// Range of the tint colour channels.
const TINT_COLOUR_RANGE: (f64, f64) = (0.1, 0.9);
/// Range of the base noise wavelength of textured room faces (metres).
const WALL_WAVELENGTH_RANGE_M: (f64, f64) = (0.35, 0.8);
/// Range of the base noise wavelength of objects (metres): shorter than on the walls so that
/// even the smallest object (0.5 m) spans a few noise cycles.
const OBJECT_WAVELENGTH_RANGE_M: (f64, f64) = (0.16, 0.3);
/// Maximum fBm octaves of a textured material.
const MAX_OCTAVES: u32 = 4;
/// Range of the stripe period (metres).
const STRIPE_PERIOD_RANGE_M: (f64, f64) = (0.18, 0.35);
/// Range of the per-material noise domain offset (lattice units).
const OFFSET_RANGE: f64 = 1000.0;
/// Bias of object stripe directions towards y (vertical variation: mostly horizontal stripes).
const STRIPE_VERTICAL_BIAS: f64 = 1.5;
/// Range of the ceiling / panel grey levels (low-texture surfaces).
const UNIFORM_GREY_RANGE: (f64, f64) = (0.55, 0.8);

/// Index of each room face in [`Room::materials`] order: floor, ceiling, left, right, back,
/// front.
pub const ROOM_FACES: usize = 6;

/// An analytic shape.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Shape {
    /// A sphere.
    Sphere {
        /// Centre, metres.
        centre: DVec3,
        /// Radius, metres.
        radius: f64,
    },
    /// A box rotated by the yaw angle `ψ` about the (vertical) y axis (build it with
    /// [`Shape::cuboid`]).
    Cuboid {
        /// Centre, metres.
        centre: DVec3,
        /// Half extents along the box's own axes, metres.
        half: DVec3,
        /// `(cos ψ, sin ψ)`: box axes = `Ry(ψ)` · world axes.
        yaw_cos_sin: DVec2,
    },
    /// A capped vertical cylinder (axis parallel to y).
    Cylinder {
        /// Axis position in the xz-plane, metres.
        axis_xz: DVec2,
        /// Top (smaller y) of the cylinder, metres.
        y_min: f64,
        /// Bottom (larger y) of the cylinder, metres.
        y_max: f64,
        /// Radius, metres.
        radius: f64,
    },
}

/// A ray hit.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Hit {
    /// Ray parameter (z-depth for the renderer's rays).
    pub t: f64,
    /// Unit outward normal of the surface (towards the ray origin's side).
    pub normal: DVec3,
    /// Index into the scene's materials.
    pub material: usize,
}

/// An object: a shape with a material index and a bounding sphere (for cheap ray rejection).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Object {
    /// Geometry.
    pub shape: Shape,
    /// Index into the scene's materials.
    pub material: usize,
    /// Centre of the bounding sphere, metres.
    bound_centre: DVec3,
    /// Squared radius of the bounding sphere, m².
    bound_radius_sq: f64,
}

impl Object {
    /// An object with its bounding sphere computed from the shape.
    pub fn new(shape: Shape, material: usize) -> Self {
        let (bound_centre, bound_radius) = match shape {
            Shape::Sphere { centre, radius } => (centre, radius),
            Shape::Cuboid { centre, half, .. } => (centre, half.length()),
            Shape::Cylinder {
                axis_xz,
                y_min,
                y_max,
                radius,
            } => {
                let half_h = 0.5 * (y_max - y_min);
                (
                    DVec3::new(axis_xz.x, 0.5 * (y_min + y_max), axis_xz.y),
                    (radius * radius + half_h * half_h).sqrt(),
                )
            }
        };
        Self {
            shape,
            material,
            bound_centre,
            bound_radius_sq: bound_radius * bound_radius,
        }
    }

    /// False when the line `o + t d` certainly misses the bounding sphere
    /// (`inv_dd = 1 / |d|²`): squared distance of the centre to the line above `r²`.
    #[inline]
    pub(crate) fn may_hit(&self, o: DVec3, d: DVec3, inv_dd: f64) -> bool {
        let oc = self.bound_centre - o;
        let tca = oc.dot(d);
        oc.length_squared() - tca * tca * inv_dd <= self.bound_radius_sq
    }
}

/// Rotation about y by `(cos, sin)` applied to `v`: `Ry v`.
#[inline]
fn rot_y(v: DVec3, c: f64, s: f64) -> DVec3 {
    DVec3::new(c * v.x + s * v.z, v.y, -s * v.x + c * v.z)
}

/// Nearest positive root of `a t² + 2 b t + c = 0` (`a > 0`).
#[inline]
fn nearest_root(a: f64, b: f64, c: f64) -> Option<f64> {
    let disc = b * b - a * c;
    if disc < 0.0 {
        return None;
    }
    let sq = disc.sqrt();
    let t0 = (-b - sq) / a;
    if t0 > T_MIN {
        return Some(t0);
    }
    let t1 = (-b + sq) / a;
    (t1 > T_MIN).then_some(t1)
}

impl Shape {
    /// A box with centre, half extents and yaw `ψ` (radians) about the y axis.
    pub fn cuboid(centre: DVec3, half: DVec3, yaw_rad: f64) -> Self {
        let (s, c) = yaw_rad.sin_cos();
        Shape::Cuboid {
            centre,
            half,
            yaw_cos_sin: DVec2::new(c, s),
        }
    }

    /// Nearest hit of the ray `o + t d` (`t > T_MIN`) with its outward normal.
    pub fn intersect(&self, o: DVec3, d: DVec3) -> Option<(f64, DVec3)> {
        match *self {
            Shape::Sphere { centre, radius } => {
                let oc = o - centre;
                let t = nearest_root(d.dot(d), oc.dot(d), oc.dot(oc) - radius * radius)?;
                Some((t, (oc + d * t) / radius))
            }
            Shape::Cuboid {
                centre,
                half,
                yaw_cos_sin,
            } => {
                let (c, s) = (yaw_cos_sin.x, yaw_cos_sin.y);
                // Into box coordinates: Ry(yaw)ᵀ.
                let lo = rot_y(o - centre, c, -s);
                let ld = rot_y(d, c, -s);
                let mut t_near = f64::NEG_INFINITY;
                let mut t_far = f64::INFINITY;
                let mut axis = 0;
                for k in 0..3 {
                    let inv = 1.0 / ld[k];
                    let t1 = (-half[k] - lo[k]) * inv;
                    let t2 = (half[k] - lo[k]) * inv;
                    let (ta, tb) = if t1 < t2 { (t1, t2) } else { (t2, t1) };
                    if ta > t_near {
                        t_near = ta;
                        axis = k;
                    }
                    t_far = t_far.min(tb);
                }
                if t_near > t_far || t_far <= T_MIN || t_near <= T_MIN {
                    return None;
                }
                let mut n = DVec3::ZERO;
                n[axis] = -ld[axis].signum();
                Some((t_near, rot_y(n, c, s)))
            }
            Shape::Cylinder {
                axis_xz,
                y_min,
                y_max,
                radius,
            } => {
                let mut best: Option<(f64, DVec3)> = None;
                let ox = o.x - axis_xz.x;
                let oz = o.z - axis_xz.y;
                let a = d.x * d.x + d.z * d.z;
                if a > 0.0
                    && let Some(t) =
                        nearest_root(a, ox * d.x + oz * d.z, ox * ox + oz * oz - radius * radius)
                {
                    let y = o.y + t * d.y;
                    if (y_min..=y_max).contains(&y) {
                        let n = DVec3::new(ox + t * d.x, 0.0, oz + t * d.z) / radius;
                        best = Some((t, n));
                    }
                }
                if d.y != 0.0 {
                    for (y_cap, ny) in [(y_min, -1.0), (y_max, 1.0)] {
                        let t = (y_cap - o.y) / d.y;
                        if t <= T_MIN || best.is_some_and(|(tb, _)| tb <= t) {
                            continue;
                        }
                        let px = ox + t * d.x;
                        let pz = oz + t * d.z;
                        if px * px + pz * pz <= radius * radius {
                            best = Some((t, DVec3::new(0.0, ny, 0.0)));
                        }
                    }
                }
                best
            }
        }
    }

    /// Signed distance from `p` to the shape (negative inside).
    pub fn signed_distance(&self, p: DVec3) -> f64 {
        match *self {
            Shape::Sphere { centre, radius } => (p - centre).length() - radius,
            Shape::Cuboid {
                centre,
                half,
                yaw_cos_sin,
            } => {
                let (c, s) = (yaw_cos_sin.x, yaw_cos_sin.y);
                let q = rot_y(p - centre, c, -s).abs() - half;
                q.max(DVec3::ZERO).length() + q.max_element().min(0.0)
            }
            Shape::Cylinder {
                axis_xz,
                y_min,
                y_max,
                radius,
            } => {
                let r = DVec2::new(p.x, p.z).distance(axis_xz) - radius;
                let y_mid = 0.5 * (y_min + y_max);
                let h = (p.y - y_mid).abs() - 0.5 * (y_max - y_min);
                let q = DVec2::new(r, h);
                q.max(DVec2::ZERO).length() + q.max_element().min(0.0)
            }
        }
    }
}

/// The room with its objects and materials.
#[derive(Clone, Debug, PartialEq)]
pub struct Room {
    /// Half extents of the room box (metres), centred at the origin.
    pub half_m: DVec3,
    /// Objects inside the room.
    pub objects: Vec<Object>,
    /// Materials: the [`ROOM_FACES`] faces first (floor, ceiling, left, right, back, front),
    /// then one per object.
    pub materials: Vec<Material>,
}

/// The fixed object layout (metres, world frame, y down; the floor is `y = 1.5`).
fn layout() -> Vec<Shape> {
    vec![
        // Crate on the floor, left.
        Shape::cuboid(DVec3::new(-0.9, 1.1, 1.4), DVec3::new(0.35, 0.4, 0.35), 0.4),
        // Low wide box on the floor, right, further back.
        Shape::cuboid(DVec3::new(0.9, 1.2, 2.3), DVec3::new(0.5, 0.3, 0.3), -0.25),
        // Pedestal.
        Shape::Cylinder {
            axis_xz: DVec2::new(0.2, 1.2),
            y_min: 0.6,
            y_max: 1.5,
            radius: 0.18,
        },
        // Sphere on the pedestal.
        Shape::Sphere {
            centre: DVec3::new(0.2, 0.27, 1.2),
            radius: 0.33,
        },
        // Floating sphere, left, high.
        Shape::Sphere {
            centre: DVec3::new(-1.2, -0.45, 2.3),
            radius: 0.28,
        },
        // Shelf against the back wall.
        Shape::cuboid(
            DVec3::new(-0.35, 0.35, 2.85),
            DVec3::new(0.6, 0.12, 0.15),
            0.0,
        ),
        // Small crate on the right, near the right wall.
        Shape::cuboid(
            DVec3::new(1.55, 1.25, 0.9),
            DVec3::new(0.25, 0.25, 0.25),
            0.7,
        ),
    ]
}

/// Uniform draw in `[range.0, range.1)` per channel.
fn colour(rng: &mut ChaCha8Rng, range: (f64, f64)) -> DVec3 {
    DVec3::new(
        rng.random_range(range.0..range.1),
        rng.random_range(range.0..range.1),
        rng.random_range(range.0..range.1),
    )
}

/// A textured material of the given pattern drawn from `rng`.
fn textured(
    rng: &mut ChaCha8Rng,
    pattern: Pattern,
    stripe_dir: DVec3,
    wavelength_range_m: (f64, f64),
) -> Material {
    let wavelength_m = rng.random_range(wavelength_range_m.0..wavelength_range_m.1);
    Material {
        pattern,
        base: colour(rng, BASE_COLOUR_RANGE),
        alt: colour(rng, ALT_COLOUR_RANGE),
        tint: colour(rng, TINT_COLOUR_RANGE),
        wavelength_m,
        octaves: Material::octaves_for(wavelength_m, MAX_OCTAVES),
        offset: DVec3::new(
            rng.random_range(-OFFSET_RANGE..OFFSET_RANGE),
            rng.random_range(-OFFSET_RANGE..OFFSET_RANGE),
            rng.random_range(-OFFSET_RANGE..OFFSET_RANGE),
        ),
        stripe_dir: stripe_dir.normalize(),
        stripe_period_m: rng.random_range(STRIPE_PERIOD_RANGE_M.0..STRIPE_PERIOD_RANGE_M.1),
        noise_seed: rng.random(),
        inset: None,
    }
}

/// A low-texture material of grey level drawn from `rng`.
fn uniform(rng: &mut ChaCha8Rng) -> Material {
    let mut m = textured(rng, Pattern::Uniform, DVec3::X, WALL_WAVELENGTH_RANGE_M);
    let grey = rng.random_range(UNIFORM_GREY_RANGE.0..UNIFORM_GREY_RANGE.1);
    m.base = DVec3::splat(grey);
    m
}

/// Materials for the room faces and the objects, drawn from `seed` (deterministic).
pub fn build_materials(seed: u64, objects: usize) -> Vec<Material> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let wall =
        |rng: &mut ChaCha8Rng, pattern, dir| textured(rng, pattern, dir, WALL_WAVELENGTH_RANGE_M);
    let mut out = Vec::with_capacity(ROOM_FACES + objects);
    // Order: floor, ceiling, left (vertical stripes: they vary along z), right, back, front.
    out.push(wall(&mut rng, Pattern::Fbm, DVec3::X));
    out.push(uniform(&mut rng));
    out.push(wall(&mut rng, Pattern::Stripes, DVec3::Z));
    out.push(wall(&mut rng, Pattern::Blobs, DVec3::X));
    let mut back = wall(&mut rng, Pattern::Fbm, DVec3::X);
    let panel = uniform(&mut rng);
    back.inset = Some(Inset {
        min_m: DVec3::from_array(PANEL_MIN_M),
        max_m: DVec3::from_array(PANEL_MAX_M),
        colour: panel.base,
    });
    out.push(back);
    out.push(wall(&mut rng, Pattern::Fbm, DVec3::X));
    const OBJECT_PATTERNS: [Pattern; 3] = [Pattern::Fbm, Pattern::Stripes, Pattern::Blobs];
    for i in 0..objects {
        let dir = DVec3::new(
            rng.random_range(-1.0..1.0),
            rng.random_range(-1.0..1.0),
            rng.random_range(-1.0..1.0),
        ) + DVec3::new(0.0, STRIPE_VERTICAL_BIAS, 0.0);
        out.push(textured(
            &mut rng,
            OBJECT_PATTERNS[i % OBJECT_PATTERNS.len()],
            dir,
            OBJECT_WAVELENGTH_RANGE_M,
        ));
    }
    out
}

impl Room {
    /// The fixed layout with materials drawn from `seed`.
    pub fn new(seed: u64) -> Self {
        let shapes = layout();
        let materials = build_materials(seed, shapes.len());
        let objects = shapes
            .into_iter()
            .enumerate()
            .map(|(i, shape)| Object::new(shape, ROOM_FACES + i))
            .collect();
        Self {
            half_m: DVec3::from_array(ROOM_HALF_EXTENTS_M),
            objects,
            materials,
        }
    }

    /// Nearest hit of the ray `o + t d`; `None` only if `o` is outside the room box and the
    /// ray misses everything.
    pub fn intersect(&self, o: DVec3, d: DVec3) -> Option<Hit> {
        // Exit of the room box from inside.
        let mut best: Option<Hit> = None;
        let mut t_exit = f64::INFINITY;
        for k in 0..3 {
            let (bound, face) = if d[k] > 0.0 {
                (self.half_m[k], 2 * k + 1)
            } else if d[k] < 0.0 {
                (-self.half_m[k], 2 * k)
            } else {
                continue;
            };
            let t = (bound - o[k]) / d[k];
            if t > T_MIN && t < t_exit {
                t_exit = t;
                let mut n = DVec3::ZERO;
                n[k] = -d[k].signum();
                best = Some(Hit {
                    t,
                    normal: n,
                    material: room_face_material(face),
                });
            }
        }
        let inv_dd = 1.0 / d.length_squared();
        for obj in &self.objects {
            if !obj.may_hit(o, d, inv_dd) {
                continue;
            }
            if let Some((t, normal)) = obj.shape.intersect(o, d)
                && best.is_none_or(|b| t < b.t)
            {
                best = Some(Hit {
                    t,
                    normal,
                    material: obj.material,
                });
            }
        }
        best
    }

    /// Signed clearance of `p`: distance to the nearest wall or object, positive in free space.
    pub fn clearance_m(&self, p: DVec3) -> f64 {
        let walls = (self.half_m - p.abs()).min_element();
        self.objects
            .iter()
            .map(|o| o.shape.signed_distance(p))
            .fold(walls, f64::min)
    }
}

/// The geometry and materials a [`super::SimScene`] renders: the room (the handheld, orbit and
/// static paths) or the street (the vehicle path).
#[derive(Clone, Debug, PartialEq)]
pub enum World {
    /// The textured room seen from inside.
    Room(Room),
    /// The street loop ([`super::street`]).
    Street(Box<super::street::Street>),
}

impl World {
    /// Nearest hit of the ray `o + t d`; `None` where nothing is hit (the street's sky).
    pub fn intersect(&self, o: DVec3, d: DVec3) -> Option<Hit> {
        match self {
            World::Room(room) => room.intersect(o, d),
            World::Street(street) => street.intersect(o, d),
        }
    }

    /// Signed clearance of `p`: distance to the nearest surface, positive in free space.
    pub fn clearance_m(&self, p: DVec3) -> f64 {
        match self {
            World::Room(room) => room.clearance_m(p),
            World::Street(street) => street.clearance_m(p),
        }
    }
}

/// Maps the box-face code `2k` (negative side of axis `k`) / `2k + 1` (positive side) to the
/// material order floor, ceiling, left, right, back, front.
fn room_face_material(face: usize) -> usize {
    match face {
        0 => 2, // x = −2: left wall
        1 => 3, // x = +2: right wall
        2 => 1, // y = −1.5: ceiling (y is down)
        3 => 0, // y = +1.5: floor
        4 => 5, // z = −3: front wall
        _ => 4, // z = +3: back wall
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ray_hits_back_wall_at_expected_depth() {
        let room = Room {
            half_m: DVec3::from_array(ROOM_HALF_EXTENTS_M),
            objects: vec![],
            materials: build_materials(1, 0),
        };
        let hit = room.intersect(DVec3::ZERO, DVec3::Z).unwrap();
        assert!((hit.t - 3.0).abs() < 1e-12);
        assert_eq!(hit.material, 4);
        assert_eq!(hit.normal, DVec3::NEG_Z);
        let up = room.intersect(DVec3::ZERO, DVec3::NEG_Y).unwrap();
        assert_eq!(up.material, 1, "ceiling is y = -1.5");
    }

    #[test]
    fn shapes_hit_where_signed_distance_vanishes() {
        let shapes = layout();
        let o = DVec3::new(0.05, -0.1, -1.5);
        for (i, s) in shapes.iter().enumerate() {
            assert!(
                s.signed_distance(o) > 0.5,
                "shape {i} too close to the test origin"
            );
            // Aim at a point near the shape's centre.
            let target = match *s {
                Shape::Sphere { centre, .. } | Shape::Cuboid { centre, .. } => centre,
                Shape::Cylinder {
                    axis_xz,
                    y_min,
                    y_max,
                    ..
                } => DVec3::new(axis_xz.x, 0.5 * (y_min + y_max), axis_xz.y),
            };
            let d = (target - o) * 0.37; // unnormalised on purpose
            let (t, n) = s
                .intersect(o, d)
                .unwrap_or_else(|| panic!("shape {i} missed"));
            let p = o + d * t;
            assert!(s.signed_distance(p).abs() < 1e-9, "shape {i}");
            assert!((n.length() - 1.0).abs() < 1e-9);
            assert!(
                n.dot(d) < 0.0,
                "normal of shape {i} faces away from the ray"
            );
            // The point slightly along the normal is outside.
            assert!(s.signed_distance(p + n * 1e-3) > 0.0);
        }
    }

    #[test]
    fn ray_that_misses_returns_none() {
        let s = Shape::Cylinder {
            axis_xz: DVec2::new(0.0, 2.0),
            y_min: -0.5,
            y_max: 0.5,
            radius: 0.2,
        };
        assert!(
            s.intersect(DVec3::ZERO, DVec3::new(1.0, 0.0, 1.0))
                .is_none()
        );
        assert!(s.intersect(DVec3::ZERO, DVec3::Z).is_some());
        // From above, onto the top cap.
        let (t, n) = s
            .intersect(DVec3::new(0.0, -2.0, 2.0), DVec3::new(0.0, 1.0, 0.0))
            .unwrap();
        assert!((t - 1.5).abs() < 1e-12);
        assert_eq!(n, DVec3::NEG_Y);
    }

    #[test]
    fn materials_are_seeded() {
        assert_eq!(build_materials(3, 7), build_materials(3, 7));
        assert_ne!(build_materials(3, 7), build_materials(4, 7));
        assert_eq!(build_materials(3, 7)[1].pattern, Pattern::Uniform);
    }
}
