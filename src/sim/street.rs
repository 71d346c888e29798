//! The street: a closed road loop around a block of buildings, for the vehicle path
//! ([`super::vehicle`]).
//!
//! World frame: the sim's y-down frame (x right, y down, z forward at the start); the road is
//! the plane `y = 0`, buildings stand on it (`y ≤ 0`). Layout coordinates are given in the
//! planar frame of [`super::vehicle`] (x forward, y left at the start, metres) relative to the
//! loop's centre, and mapped with [`super::vehicle::planar_to_world`].
//!
//! # Layout (fixed; the seed drives materials only)
//! - Road: centre line = the loop's [`RoadOutline`] (≈ 55 m x 37 m, corner radius ≈ 10 m);
//!   asphalt within [`ROAD_HALF_WIDTH_M`] of it, with a dashed centre line and solid edge
//!   lines; a kerb up to [`KERB_OUTER_M`]; paving beyond.
//! - Buildings: six blocks inside the loop and twelve outside, their faces at least
//!   [`BUILDING_SETBACK_M`] from the centre line, 6–18 m tall; a 20 m perimeter wall about
//!   60 m out closes the view through the gaps.
//! - Landmarks on the pavements (at least [`LANDMARK_SETBACK_M`] from the centre line):
//!   coloured boxes, a sphere on a pole, striped poles.
//! - Sky: every ray that hits nothing (above the roofs and the wall) gets a smooth gradient
//!   colour and **depth 0** (the [`super::DepthMap`] "no surface" value).
//!
//! Camera clearance: the vehicle path stays within 0.11 m of the centre line and the camera
//! within 0.1 m more of the path (its lever arm in the corners), so the left and right cameras
//! keep at least [`STREET_MIN_CLEARANCE_M`] from every building and landmark.
//!
//! # Textures
//! Facades are a [`Material`] (fBm, blobs or stripes) with windows (a 3.2 m x 3 m grid,
//! each window its own glass brightness) or stone blocks (0.6 m x 0.3 m with mortar joints);
//! the road is asphalt fBm plus markings, the kerb alternating stones, the pavement tiles.
//! Every pattern is **prefiltered by the pixel footprint** `f = range · (1/fx) / max(cos i,
//! 0.1)` (`i` the incidence angle): detail of scale `λ` fades to its mean as `f` grows from
//! `λ/4` to `λ/2`, so distant and grazing surfaces do not alias. A surface's colour thus
//! depends slightly on the viewing distance for its finest detail (brightness constancy holds
//! for detail well above the footprint). Shading is the room's ([`super::texture::shading`]).

use super::noise::{gradient_noise, smoothstep};
use super::scene::{Hit, Object, Shape, T_MIN};
use super::texture::{Material, Pattern, TINT_STRENGTH, shading};
use super::vehicle::{RoadOutline, planar_to_world, road_outline};
use glam::{DVec2, DVec3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// Half width of the asphalt (metres from the centre line).
pub const ROAD_HALF_WIDTH_M: f64 = 4.0;
/// Outer edge of the kerb (metres from the centre line); paving beyond.
pub const KERB_OUTER_M: f64 = 4.35;
/// Smallest distance from the centre line to a building face (metres).
pub const BUILDING_SETBACK_M: f64 = 6.5;
/// Smallest distance from the centre line to a landmark or pole (metres).
pub const LANDMARK_SETBACK_M: f64 = 5.0;
/// Lower bound of the distance from the camera (left and right, baseline ≤
/// [`super::MAX_STREET_BASELINE_M`]) to every building and landmark on the vehicle path
/// (metres); checked in the tests.
pub const STREET_MIN_CLEARANCE_M: f64 = 4.0;
/// Sky colour at the horizon (linear RGB).
pub const SKY_HORIZON: [f64; 3] = [0.78, 0.84, 0.9];
/// Sky colour towards the zenith (linear RGB).
pub const SKY_ZENITH: [f64; 3] = [0.45, 0.6, 0.85];
/// Smallest incidence cosine used in the footprint (caps the grazing blur at 10x).
const MIN_INCIDENCE_COS: f64 = 0.1;
/// Width of the lane markings (metres).
const MARKING_WIDTH_M: f64 = 0.2;
/// Distance of the edge lines from the centre line (metres).
const EDGE_LINE_M: f64 = 3.6;
/// Nominal period of the centre-line dashes (metres; adjusted to fit the loop).
const DASH_PERIOD_M: f64 = 6.0;
/// Soft edge of markings and zone borders (metres).
const EDGE_SOFT_M: f64 = 0.03;
/// Window grid: horizontal period, floor height, window half width, half height (metres).
const WINDOW_GRID_M: [f64; 4] = [3.2, 3.0, 0.7, 0.8];
/// Stone blocks: length, course height, joint half width (metres).
const BLOCK_GRID_M: [f64; 3] = [0.6, 0.3, 0.02];
/// Paving tile size (metres) and joint half width.
const TILE_M: [f64; 2] = [0.5, 0.015];
/// Kerb stone length (metres).
const KERB_STONE_M: f64 = 1.0;
/// Salt of the street's random stream relative to the seed.
const STREET_SEED_SALT: u64 = 0x5743_4545_5452_5453;

/// What is drawn over a building's base material.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Facade {
    /// The base material only (landmarks, poles, the perimeter wall).
    Plain,
    /// A grid of windows.
    Windows,
    /// Stone blocks with mortar joints.
    Blocks,
}

/// The material of a street object.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct StreetMaterial {
    /// Base albedo pattern.
    pub base: Material,
    /// Overlay.
    pub facade: Facade,
    /// Glass (windows) or mortar (blocks) colour.
    pub accent: DVec3,
    /// Height of the object's top above the road (metres): windows stop below it.
    pub top_m: f64,
    /// Seed of the per-window brightness.
    pub seed: u32,
}

/// The street scene.
#[derive(Clone, Debug, PartialEq)]
pub struct Street {
    /// The road outline (planar frame).
    pub outline: RoadOutline,
    /// Buildings, landmarks and poles.
    pub objects: Vec<Object>,
    /// One material per object (same order).
    pub materials: Vec<StreetMaterial>,
    /// Asphalt, kerb and pavement base materials.
    pub ground: [Material; 3],
    /// Period of the centre-line dashes (metres): the quadrant length over a whole number of
    /// half periods, so the dashes are continuous all round.
    dash_period_m: f64,
}

/// Kinds of layout entries.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Kind {
    Building,
    Wall,
    Landmark(usize),
    Pole,
}

/// A planar axis-aligned box `[x0, x1] x [y0, y1]` (relative to the loop centre) of height `h`.
fn planar_box(outline: &RoadOutline, x: [f64; 2], y: [f64; 2], z: [f64; 2]) -> Shape {
    let c = DVec3::new(
        0.5 * (x[0] + x[1]) + outline.centre.x,
        0.5 * (y[0] + y[1]) + outline.centre.y,
        0.5 * (z[0] + z[1]),
    );
    let half = DVec3::new(
        0.5 * (y[1] - y[0]),
        0.5 * (z[1] - z[0]),
        0.5 * (x[1] - x[0]),
    );
    Shape::cuboid(planar_to_world(c), half, 0.0)
}

/// A vertical pole at planar `(x, y)` (relative to the loop centre) from the road to `h`.
fn pole(outline: &RoadOutline, x: f64, y: f64, h: f64, radius: f64) -> Shape {
    let p = planar_to_world(DVec3::new(x + outline.centre.x, y + outline.centre.y, 0.0));
    Shape::Cylinder {
        axis_xz: DVec2::new(p.x, p.z),
        y_min: -h,
        y_max: 0.0,
        radius,
    }
}

/// The fixed layout, relative to the loop's centre (planar x along the start heading).
fn layout(o: &RoadOutline) -> Vec<(Shape, Kind)> {
    let (hx, hy) = (o.half_m.x, o.half_m.y);
    let s = BUILDING_SETBACK_M;
    let (ix, iy) = (hx - s, hy - s);
    let mut out = Vec::new();
    let mut b = |x: [f64; 2], y: [f64; 2], h: f64| {
        out.push((planar_box(o, x, y, [0.0, h]), Kind::Building));
    };
    // Inner block: three columns; the corner ones are cut back to clear the rounded corners.
    let cx = ix - 1.6;
    let cy = iy - 1.6;
    b([-cx, -8.0], [-cy, -1.0], 9.0);
    b([-cx, -8.0], [1.0, cy], 14.0);
    b([-6.5, 6.5], [-iy, -0.8], 7.0);
    b([-6.5, 6.5], [0.8, iy], 12.0);
    b([8.0, cx], [-cy, -1.0], 16.0);
    b([8.0, cx], [1.0, cy], 8.0);
    // Outer facades along the straights.
    let (ox, oy) = (hx + s, hy + s);
    b([-20.0, -9.0], [oy, oy + 10.0], 11.0);
    b([-7.5, 3.0], [oy, oy + 12.0], 17.0);
    b([4.5, 20.0], [oy, oy + 9.0], 8.0);
    b([-20.0, -10.0], [-oy - 10.0, -oy], 13.0);
    b([-8.5, 1.5], [-oy - 9.0, -oy], 6.0);
    b([3.0, 20.0], [-oy - 11.0, -oy], 15.0);
    b([ox, ox + 10.0], [-11.0, -1.0], 10.0);
    b([ox, ox + 9.0], [0.5, 11.0], 18.0);
    b([-ox - 10.0, -ox], [-11.0, 11.0], 12.0);
    // Outer corners, on the diagonals.
    let (dx, dy) = (hx - o.corner_radius_m + 13.0, hy - o.corner_radius_m + 13.0);
    b([dx, dx + 11.0], [dy, dy + 11.0], 14.0);
    b([-dx - 12.0, -dx], [dy, dy + 10.0], 9.0);
    b([dx, dx + 10.0], [-dy - 12.0, -dy], 7.0);
    b([-dx - 11.0, -dx], [-dy - 11.0, -dy], 16.0);
    // Perimeter wall.
    let (wx, wy) = (hx + 32.0, hy + 32.0);
    for (x, y) in [
        ([wx, wx + 2.0], [-wy, wy]),
        ([-wx - 2.0, -wx], [-wy, wy]),
        ([-wx, wx], [wy, wy + 2.0]),
        ([-wx, wx], [-wy - 2.0, -wy]),
    ] {
        out.push((planar_box(o, x, y, [0.0, 20.0]), Kind::Wall));
    }
    // Landmarks on the pavements, centred LANDMARK_SETBACK_M + 0.8 m from the centre line.
    let l = LANDMARK_SETBACK_M + 0.8;
    let lm = |x: f64, y: f64, half: [f64; 3]| {
        [
            [x - half[0], x + half[0]],
            [y - half[1], y + half[1]],
            [0.0, 2.0 * half[2]],
        ]
    };
    for (i, [x, y, z]) in [
        lm(-12.0, -hy - l, [0.8, 0.8, 1.2]),
        lm(hx + l, 3.0, [0.8, 0.8, 0.8]),
        lm(8.0, hy + l, [0.5, 0.5, 2.0]),
        lm(-hx + l, -4.0, [0.8, 0.8, 1.0]),
    ]
    .into_iter()
    .enumerate()
    {
        out.push((planar_box(o, x, y, z), Kind::Landmark(i)));
    }
    // A sphere on a pole beyond the first corner, on the diagonal.
    let r = o.corner_radius_m + l;
    let diag = std::f64::consts::FRAC_1_SQRT_2 * r;
    let (px, py) = (hx - o.corner_radius_m + diag, hy - o.corner_radius_m + diag);
    out.push((pole(o, px, py, 3.4, 0.12), Kind::Pole));
    let centre = planar_to_world(DVec3::new(px + o.centre.x, py + o.centre.y, 4.0));
    out.push((
        Shape::Sphere {
            centre,
            radius: 0.7,
        },
        Kind::Landmark(4),
    ));
    // Striped poles.
    let p = LANDMARK_SETBACK_M + 0.5;
    for (x, y) in [
        (-15.0, hy + p),
        (-3.0, hy + p),
        (15.0, hy + p),
        (-4.0, -hy - p),
        (14.0, -hy - p),
        (-14.0, hy - p),
        (14.0, hy - p),
        (-14.0, -hy + p),
        (5.0, -hy + p),
        (hx + p, -6.0),
    ] {
        out.push((pole(o, x, y, 5.0, 0.15), Kind::Pole));
    }
    out
}

/// Uniform draw in `[lo, hi)` per channel.
fn colour(rng: &mut ChaCha8Rng, lo: f64, hi: f64) -> DVec3 {
    DVec3::new(
        rng.random_range(lo..hi),
        rng.random_range(lo..hi),
        rng.random_range(lo..hi),
    )
}

/// A base material of the given pattern, colours and wavelength range (metres).
fn material(
    rng: &mut ChaCha8Rng,
    pattern: Pattern,
    base: DVec3,
    alt: DVec3,
    wavelength_m: (f64, f64),
    stripe_dir: DVec3,
) -> Material {
    let wavelength_m = rng.random_range(wavelength_m.0..wavelength_m.1);
    Material {
        pattern,
        base,
        alt,
        tint: colour(rng, 0.2, 0.8),
        wavelength_m,
        octaves: Material::octaves_for(wavelength_m, 3),
        offset: DVec3::new(
            rng.random_range(-1000.0..1000.0),
            rng.random_range(-1000.0..1000.0),
            rng.random_range(-1000.0..1000.0),
        ),
        stripe_dir,
        stripe_period_m: rng.random_range(0.5..0.5 + wavelength_m),
        noise_seed: rng.random(),
        inset: None,
    }
}

/// Saturated landmark colours (linear RGB): red, yellow, blue, green, magenta.
const LANDMARK_COLOURS: [[f64; 3]; 5] = [
    [0.85, 0.12, 0.1],
    [0.92, 0.8, 0.1],
    [0.1, 0.25, 0.85],
    [0.1, 0.7, 0.2],
    [0.85, 0.15, 0.75],
];

impl Street {
    /// The fixed layout with materials drawn from `seed`.
    pub fn new(seed: u64) -> Self {
        let outline = road_outline();
        let mut rng = ChaCha8Rng::seed_from_u64(seed ^ STREET_SEED_SALT);
        let grey = |rng: &mut ChaCha8Rng, lo: f64, hi: f64| {
            let g = rng.random_range(lo..hi);
            DVec3::new(g, g, g * rng.random_range(0.95..1.08))
        };
        let asphalt = {
            let (b, a) = (grey(&mut rng, 0.14, 0.2), grey(&mut rng, 0.3, 0.38));
            let mut m = material(&mut rng, Pattern::Fbm, b, a, (0.3, 0.5), DVec3::X);
            m.tint = grey(&mut rng, 0.2, 0.3);
            m
        };
        let kerb = {
            let (b, a) = (grey(&mut rng, 0.5, 0.6), grey(&mut rng, 0.7, 0.8));
            let mut m = material(&mut rng, Pattern::Fbm, b, a, (0.3, 0.4), DVec3::X);
            m.tint = grey(&mut rng, 0.6, 0.7);
            m
        };
        let paving = {
            let (b, a) = (colour(&mut rng, 0.35, 0.5), colour(&mut rng, 0.55, 0.7));
            material(&mut rng, Pattern::Blobs, b, a, (0.6, 1.0), DVec3::X)
        };
        let mut objects = Vec::new();
        let mut materials = Vec::new();
        const FACADE_PATTERNS: [Pattern; 3] = [Pattern::Fbm, Pattern::Blobs, Pattern::Stripes];
        for (i, (shape, kind)) in layout(&outline).into_iter().enumerate() {
            let top_m = match shape {
                Shape::Cuboid { centre, half, .. } => half.y - centre.y,
                Shape::Cylinder { y_min, .. } => -y_min,
                Shape::Sphere { centre, radius } => radius - centre.y,
            };
            let m = match kind {
                Kind::Building => {
                    let base = colour(&mut rng, 0.25, 0.5);
                    let alt = colour(&mut rng, 0.55, 0.85);
                    let pattern = FACADE_PATTERNS[i % FACADE_PATTERNS.len()];
                    let facade = if i % 2 == 0 {
                        Facade::Windows
                    } else {
                        Facade::Blocks
                    };
                    let accent = if facade == Facade::Windows {
                        colour(&mut rng, 0.05, 0.2) + DVec3::new(0.0, 0.03, 0.1)
                    } else {
                        colour(&mut rng, 0.75, 0.9)
                    };
                    StreetMaterial {
                        base: material(&mut rng, pattern, base, alt, (0.8, 1.6), DVec3::Y),
                        facade,
                        accent,
                        top_m,
                        seed: rng.random(),
                    }
                }
                Kind::Wall => {
                    let (b, a) = (colour(&mut rng, 0.3, 0.45), colour(&mut rng, 0.55, 0.7));
                    StreetMaterial {
                        base: material(&mut rng, Pattern::Fbm, b, a, (2.5, 4.0), DVec3::X),
                        facade: Facade::Plain,
                        accent: DVec3::ZERO,
                        top_m,
                        seed: 0,
                    }
                }
                Kind::Landmark(k) => {
                    let c = DVec3::from_array(LANDMARK_COLOURS[k % LANDMARK_COLOURS.len()]);
                    StreetMaterial {
                        base: material(&mut rng, Pattern::Fbm, c * 0.6, c, (0.3, 0.5), DVec3::Y),
                        facade: Facade::Plain,
                        accent: DVec3::ZERO,
                        top_m,
                        seed: 0,
                    }
                }
                Kind::Pole => {
                    let (b, a) = (DVec3::splat(0.15), DVec3::splat(0.85));
                    StreetMaterial {
                        base: material(&mut rng, Pattern::Stripes, b, a, (0.4, 0.6), DVec3::Y),
                        facade: Facade::Plain,
                        accent: DVec3::ZERO,
                        top_m,
                        seed: 0,
                    }
                }
            };
            objects.push(Object::new(shape, i));
            materials.push(m);
        }
        let quadrant = outline.quadrant_length_m();
        let half_periods = (2.0 * quadrant / DASH_PERIOD_M).round().max(1.0);
        Self {
            outline,
            objects,
            materials,
            ground: [asphalt, kerb, paving],
            dash_period_m: 2.0 * quadrant / half_periods,
        }
    }

    /// Nearest hit of the ray `o + t d` (`t > T_MIN`); material `usize::MAX` is the road.
    /// `None` means sky.
    pub fn intersect(&self, o: DVec3, d: DVec3) -> Option<Hit> {
        let mut best = (d.y > 0.0 && o.y < 0.0).then(|| Hit {
            t: -o.y / d.y,
            normal: DVec3::NEG_Y,
            material: usize::MAX,
        });
        let inv_dd = 1.0 / d.length_squared();
        for obj in &self.objects {
            if !obj.may_hit(o, d, inv_dd) {
                continue;
            }
            if let Some((t, normal)) = obj.shape.intersect(o, d)
                && t > T_MIN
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

    /// Distance from `p` to the nearest building, landmark or pole (metres, negative inside).
    pub fn object_clearance_m(&self, p: DVec3) -> f64 {
        self.objects
            .iter()
            .map(|o| o.shape.signed_distance(p))
            .fold(f64::INFINITY, f64::min)
    }

    /// Signed clearance of `p`: distance to the nearest surface (road included), positive in
    /// free space above the road.
    pub fn clearance_m(&self, p: DVec3) -> f64 {
        self.object_clearance_m(p).min(-p.y)
    }

    /// Sky colour of the direction `d` (a smooth gradient with elevation).
    pub fn sky(d: DVec3) -> DVec3 {
        let elevation = -d.y / d.length();
        DVec3::from_array(SKY_HORIZON).lerp(
            DVec3::from_array(SKY_ZENITH),
            smoothstep(0.0, 0.6, elevation),
        )
    }

    /// Colour (linear `[0, 1]`) and z-depth of the ray `o + t d` (`d` with unit camera z) for
    /// pixels of angular size `pixel_rad`; sky gives depth 0.
    pub fn cast(&self, o: DVec3, d: DVec3, light: DVec3, pixel_rad: f64) -> (DVec3, f64) {
        match self.intersect(o, d) {
            Some(hit) => {
                let p = o + d * hit.t;
                let len = d.length();
                let cos_i = (hit.normal.dot(d).abs() / len).max(MIN_INCIDENCE_COS);
                let footprint = hit.t * len * pixel_rad / cos_i;
                let albedo = self.albedo(&hit, p, footprint);
                (albedo * shading(hit.normal, light), hit.t)
            }
            None => (Self::sky(d), 0.0),
        }
    }

    /// Albedo at the hit point `p` for a pixel footprint (metres).
    fn albedo(&self, hit: &Hit, p: DVec3, footprint: f64) -> DVec3 {
        if hit.material == usize::MAX {
            return self.ground_albedo(p, footprint);
        }
        let m = &self.materials[hit.material];
        let wall = filtered(&m.base, p, footprint);
        let n = hit.normal;
        if m.facade == Facade::Plain || n.y.abs() > 0.5 {
            return wall;
        }
        // Facade coordinates: along the face and height above the road.
        let h = if n.x.abs() > 0.5 { p.z } else { p.x };
        let v = -p.y;
        match m.facade {
            Facade::Windows => {
                let [ph, pv, wh, wv] = WINDOW_GRID_M;
                let (ih, fh) = cell(h, ph);
                let (iv, fv) = cell(v - 0.5 * pv, pv);
                let inside = box_mask(fh * ph, wh) * box_mask(fv * pv, wv);
                let below_roof = 1.0 - smoothstep(m.top_m - 0.9, m.top_m - 0.8, v);
                let above_ground = smoothstep(0.6, 0.7, v);
                let lit = 0.6 + 0.9 * hash01(m.seed, ih, iv);
                let w = detail_weight(1.0, footprint);
                let coverage = (4.0 * wh * wv) / (ph * pv);
                let mask = (coverage + (inside - coverage) * w) * below_roof * above_ground;
                let glass = m.accent * (1.05 + (lit - 1.05) * w);
                wall.lerp(glass.min(DVec3::ONE), mask)
            }
            Facade::Blocks => {
                let [bl, bh, j] = BLOCK_GRID_M;
                let (row, fv) = cell(v, bh);
                let shift = if row.rem_euclid(2) == 0 {
                    0.0
                } else {
                    0.5 * bl
                };
                let (_, fh) = cell(h + shift, bl);
                let joint = (1.0 - box_mask(fh * bl, 0.5 * bl - j))
                    .max(1.0 - box_mask(fv * bh, 0.5 * bh - j));
                let w = detail_weight(4.0 * j, footprint);
                let coverage = 2.0 * j / bl + 2.0 * j / bh;
                wall.lerp(m.accent, coverage + (joint - coverage) * w)
            }
            Facade::Plain => wall,
        }
    }

    /// Road, kerb and pavement albedo at the ground point `p`.
    fn ground_albedo(&self, p: DVec3, footprint: f64) -> DVec3 {
        let planar = DVec2::new(p.z, -p.x);
        let a = self.outline.signed_distance(planar).abs();
        let [asphalt, kerb, paving] = &self.ground;
        let along = self.outline.along_m(planar);
        let road = {
            let base = filtered(asphalt, p, footprint);
            // Markings are kept up to a footprint of 1.5 widths (supersampling smooths them).
            let w = detail_weight(MARKING_WIDTH_M * 3.0, footprint);
            let edge = box_mask(a - EDGE_LINE_M, 0.5 * MARKING_WIDTH_M);
            let dash = smoothstep(
                -0.05,
                0.05,
                (std::f64::consts::TAU * along / self.dash_period_m).cos(),
            );
            let centre = box_mask(a, 0.5 * MARKING_WIDTH_M) * dash;
            let mark = edge.max(centre) * w;
            base.lerp(DVec3::splat(0.85), mark)
        };
        let w_kerb = smoothstep(
            ROAD_HALF_WIDTH_M - EDGE_SOFT_M,
            ROAD_HALF_WIDTH_M + EDGE_SOFT_M,
            a,
        );
        if w_kerb == 0.0 {
            return road;
        }
        let kerb_col = {
            let base = filtered(kerb, p, footprint);
            let (i, _) = cell(along, KERB_STONE_M);
            let stripe = if i.rem_euclid(2) == 0 { 1.0 } else { 0.75 };
            let w = detail_weight(KERB_STONE_M, footprint);
            base * (0.875 + (stripe - 0.875) * w)
        };
        let w_pave = smoothstep(KERB_OUTER_M - EDGE_SOFT_M, KERB_OUTER_M + EDGE_SOFT_M, a);
        let outer = if w_pave == 0.0 {
            kerb_col
        } else {
            let base = filtered(paving, p, footprint);
            let [tile, j] = TILE_M;
            let (_, fx) = cell(p.x, tile);
            let (_, fz) = cell(p.z, tile);
            let joint = (1.0 - box_mask(fx * tile, 0.5 * tile - j))
                .max(1.0 - box_mask(fz * tile, 0.5 * tile - j));
            let w = detail_weight(4.0 * j, footprint);
            let coverage = 4.0 * j / tile;
            let col = base * (1.0 - 0.35 * (coverage + (joint - coverage) * w));
            kerb_col.lerp(col, w_pave)
        };
        road.lerp(outer, w_kerb)
    }
}

/// Cell index of `x` in a grid of period `p`, and the position in the cell in `[−½, ½)`.
fn cell(x: f64, p: f64) -> (i64, f64) {
    let q = x / p;
    let i = q.floor();
    (i as i64, q - i - 0.5)
}

/// Soft indicator of `|x| < half` (edges [`EDGE_SOFT_M`] wide).
fn box_mask(x: f64, half: f64) -> f64 {
    1.0 - smoothstep(half - EDGE_SOFT_M, half + EDGE_SOFT_M, x.abs())
}

/// Weight of detail of scale `scale_m` at a pixel footprint: 1 up to `scale/4`, 0 from
/// `scale/2`.
fn detail_weight(scale_m: f64, footprint_m: f64) -> f64 {
    1.0 - smoothstep(0.25 * scale_m, 0.5 * scale_m, footprint_m)
}

/// A deterministic value in `[0, 1)` per (seed, i, j) (gradient noise at a non-lattice point).
fn hash01(seed: u32, i: i64, j: i64) -> f64 {
    let p = DVec3::new(i as f64 + 0.37, j as f64 + 0.61, 0.29);
    (gradient_noise(seed, p) * 2.0 + 0.5).clamp(0.0, 1.0)
}

/// A material's albedo prefiltered by the pixel footprint: the finest octave fades into the
/// one-octave pattern, which fades into the mean colour.
fn filtered(m: &Material, p: DVec3, footprint: f64) -> DVec3 {
    let finest = m.wavelength_m / f64::from(1u32 << (m.octaves.max(1) - 1));
    let w_base = detail_weight(m.wavelength_m, footprint);
    let mean = m
        .base
        .lerp(m.alt, 0.5)
        .lerp(m.tint, 0.5 * TINT_STRENGTH)
        .clamp(DVec3::ZERO, DVec3::ONE);
    if w_base == 0.0 {
        return mean;
    }
    let w_fine = detail_weight(finest, footprint);
    let col = if w_fine == 1.0 || m.octaves <= 1 {
        m.albedo(p)
    } else {
        let coarse = Material { octaves: 1, ..*m }.albedo(p);
        if w_fine == 0.0 {
            coarse
        } else {
            coarse.lerp(m.albedo(p), w_fine)
        }
    };
    mean.lerp(col, w_base)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sim::vehicle::{vehicle_lap_secs, world_from_cam};

    #[test]
    fn buildings_clear_the_road() {
        let street = Street::new(0);
        let n = 3000;
        for i in 0..n {
            let t = vehicle_lap_secs() * i as f64 / n as f64;
            let cam = world_from_cam(t);
            for x in [0.0, crate::sim::MAX_STREET_BASELINE_M] {
                let c = cam.act(DVec3::new(x, 0.0, 0.0));
                let d = street.object_clearance_m(c);
                assert!(d >= STREET_MIN_CLEARANCE_M, "t {t}: clearance {d}");
                assert!((street.clearance_m(c) - d.min(-c.y)).abs() < 1e-12);
            }
        }
    }

    #[test]
    fn sky_has_no_depth_and_road_is_hit_below_the_horizon() {
        let street = Street::new(1);
        let light = crate::sim::texture::light_dir();
        let o = DVec3::new(0.0, -1.5, 0.0);
        let (_, z) = street.cast(o, DVec3::new(0.0, -1.0, 1.0), light, 1e-3);
        assert_eq!(z, 0.0);
        let (_, z) = street.cast(o, DVec3::new(0.0, 0.5, 1.0), light, 1e-3);
        assert!((z - 3.0).abs() < 1e-12, "{z}");
    }
}
