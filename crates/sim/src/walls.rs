//! Static geometry: the arena's boundary (closed forms: a circle and a square) and polygonal
//! obstacles (parry2d's shape casts for the swept contact, where closed forms stop), behind
//! one trait. The world asks it two things: how far a point is from the nearest wall (spawning,
//! rendering, the end-of-step overlap check) and when a moving disc first touches one (the
//! robot's swept contact, so a fast robot cannot step through a thin wall).

use parry2d_f64::math::{Isometry, Point, Vector};
use parry2d_f64::query::{ShapeCastOptions, cast_shapes};
use parry2d_f64::shape::{Ball, Polyline};
use serde::{Deserialize, Serialize};

use super::SimError;
use super::geom::{Arena, Vec2, det, first_contact_s};

/// Something static a disc can touch.
pub trait StaticGeometry {
    /// Signed distance from `p` to the nearest wall (m): positive in free space.
    fn clearance_m(&self, p: Vec2) -> f64;

    /// The earliest `t ∈ [0, horizon_s]` at which a disc of `radius_m` centred at `centre` and
    /// moving at `velocity` touches a wall (0 if it already does).
    fn first_contact_s(
        &self,
        centre: Vec2,
        velocity: Vec2,
        radius_m: f64,
        horizon_s: f64,
    ) -> Option<f64>;
}

impl StaticGeometry for Arena {
    fn clearance_m(&self, p: Vec2) -> f64 {
        Arena::clearance_m(self, p)
    }

    /// The centre reaching the wall's inset by `radius_m`: a quadratic for the circle, the
    /// first axis to reach its limit for the square.
    fn first_contact_s(
        &self,
        centre: Vec2,
        velocity: Vec2,
        radius_m: f64,
        horizon_s: f64,
    ) -> Option<f64> {
        if Arena::clearance_m(self, centre) <= radius_m {
            return Some(0.0);
        }
        let t = match *self {
            Arena::Circle { radius_m: r } => {
                let limit = r - radius_m;
                let a = velocity.norm_squared();
                if a == 0.0 {
                    return None;
                }
                let (b, c) = (centre.dot(&velocity), centre.norm_squared() - limit * limit);
                // c < 0 inside: the positive root of a·t² + 2b·t + c = 0.
                (-b + (b * b - a * c).sqrt()) / a
            }
            Arena::Square { half_side_m } => {
                let limit = half_side_m - radius_m;
                (0..2)
                    .filter(|&k| velocity[k] != 0.0)
                    .map(|k| (limit * velocity[k].signum() - centre[k]) / velocity[k])
                    .fold(f64::INFINITY, f64::min)
            }
        };
        (t <= horizon_s).then_some(t)
    }
}

/// A solid polygonal obstacle: a simple polygon, stored counterclockwise (RVO2's convention
/// for a solid obstacle), whatever order it was given in.
#[derive(Clone, Debug)]
pub struct Polygon {
    vertices: Vec<Vec2>,
    boundary: Polyline,
    /// Bounding box (min, max): a point or a swept disc that stays outside it, by the margin
    /// asked, skips the exact tests.
    bounds: (Vec2, Vec2),
}

/// Obstacle polygons at most (a scenario's), vertices per polygon at most, and vertices in
/// all: the self-intersection check is quadratic per polygon and every rendered pixel near a
/// polygon visits its edges, so these bound what one scenario costs.
pub const MAX_POLYGONS: usize = 256;
pub const MAX_VERTICES: usize = 256;
pub const MAX_TOTAL_VERTICES: usize = 1024;

/// Twice the signed area: positive for a counterclockwise ring.
fn doubled_area(ring: &[Vec2]) -> f64 {
    (0..ring.len())
        .map(|i| det(ring[i], ring[(i + 1) % ring.len()]))
        .sum()
}

/// Whether segments `a0–a1` and `b0–b1` cross or touch.
fn segments_meet(a0: Vec2, a1: Vec2, b0: Vec2, b1: Vec2) -> bool {
    let side = |p: Vec2, q: Vec2, r: Vec2| det(q - p, r - p);
    let (d1, d2) = (side(b0, b1, a0), side(b0, b1, a1));
    let (d3, d4) = (side(a0, a1, b0), side(a0, a1, b1));
    let within = |p: Vec2, q: Vec2, r: Vec2| {
        r.x >= p.x.min(q.x) && r.x <= p.x.max(q.x) && r.y >= p.y.min(q.y) && r.y <= p.y.max(q.y)
    };
    (d1 * d2 < 0.0 && d3 * d4 < 0.0)
        || (d1 == 0.0 && within(b0, b1, a0))
        || (d2 == 0.0 && within(b0, b1, a1))
        || (d3 == 0.0 && within(a0, a1, b0))
        || (d4 == 0.0 && within(a0, a1, b1))
}

/// Distance from `p` to the segment `a–b`.
fn segment_distance(p: Vec2, a: Vec2, b: Vec2) -> f64 {
    let ab = b - a;
    if ab.norm_squared() == 0.0 {
        return (p - a).norm();
    }
    let t = ((p - a).dot(&ab) / ab.norm_squared()).clamp(0.0, 1.0);
    (p - (a + t * ab)).norm()
}

impl Polygon {
    /// `vertices` as a polygon: 3 to [`MAX_VERTICES`] finite points, not all on a line, its
    /// edges meeting only at shared corners. `index` names it in the error.
    pub fn new(index: usize, vertices: &[Vec2]) -> Result<Self, SimError> {
        let bad = |reason| SimError::Obstacle {
            polygon: index,
            reason,
        };
        if vertices.len() < 3 || vertices.len() > MAX_VERTICES {
            return Err(bad("needs 3 to 256 vertices"));
        }
        if vertices
            .iter()
            .any(|p| !(p.x.is_finite() && p.y.is_finite()))
        {
            return Err(bad("has a vertex that is not a finite number"));
        }
        let area = doubled_area(vertices);
        if area.abs() < 1e-12 {
            return Err(bad("has no area"));
        }
        let mut ring = vertices.to_vec();
        if area < 0.0 {
            ring.reverse();
        }
        let n = ring.len();
        for i in 0..n {
            for j in i + 1..n {
                let adjacent = j == i + 1 || (i == 0 && j == n - 1);
                let (a0, a1) = (ring[i], ring[(i + 1) % n]);
                let (b0, b1) = (ring[j], ring[(j + 1) % n]);
                if !adjacent && segments_meet(a0, a1, b0, b1) {
                    return Err(bad("crosses itself"));
                }
            }
        }
        let points = ring.iter().map(|p| Point::new(p.x, p.y)).collect();
        let indices = (0..n as u32).map(|i| [i, (i + 1) % n as u32]).collect();
        let bounds = ring
            .iter()
            .fold((ring[0], ring[0]), |(lo, hi), p| (lo.inf(p), hi.sup(p)));
        Ok(Self {
            boundary: Polyline::new(points, Some(indices)),
            vertices: ring,
            bounds,
        })
    }

    /// The squared distance from `p` to the bounding box (0 inside): never more than the
    /// clearance squared.
    fn box_distance_sq(&self, p: Vec2) -> f64 {
        let (lo, hi) = self.bounds;
        let dx = (lo.x - p.x).max(p.x - hi.x).max(0.0);
        let dy = (lo.y - p.y).max(p.y - hi.y).max(0.0);
        dx * dx + dy * dy
    }

    /// The vertices, counterclockwise.
    pub fn vertices(&self) -> &[Vec2] {
        &self.vertices
    }

    /// Whether `p` is inside (even–odd rule).
    pub fn contains(&self, p: Vec2) -> bool {
        let n = self.vertices.len();
        let mut inside = false;
        for i in 0..n {
            let (a, b) = (self.vertices[i], self.vertices[(i + 1) % n]);
            if (a.y > p.y) != (b.y > p.y) && p.x < a.x + (p.y - a.y) * (b.x - a.x) / (b.y - a.y) {
                inside = !inside;
            }
        }
        inside
    }

    /// The enclosed area (m²).
    pub fn area_m2(&self) -> f64 {
        0.5 * doubled_area(&self.vertices)
    }

    /// The distance between the polygon's boundary and the circle of `radius_m` about the
    /// origin (0 where they cross): per edge, the circle against the edge's nearest and
    /// farthest points from the origin.
    pub fn circle_distance_m(&self, radius_m: f64) -> f64 {
        let n = self.vertices.len();
        (0..n)
            .map(|i| {
                let (a, b) = (self.vertices[i], self.vertices[(i + 1) % n]);
                let (near, far) = (
                    segment_distance(Vec2::zeros(), a, b),
                    a.norm().max(b.norm()),
                );
                if radius_m < near {
                    near - radius_m
                } else if radius_m > far {
                    radius_m - far
                } else {
                    0.0
                }
            })
            .fold(f64::INFINITY, f64::min)
    }

    /// The distance between the segment `a`–`b` and the polygon (0 where they touch or the
    /// segment lies inside). Segments that do not cross are nearest at an end of one of them.
    pub fn segment_distance_m(&self, a: Vec2, b: Vec2) -> f64 {
        if self.contains(a) || self.contains(b) {
            return 0.0;
        }
        let n = self.vertices.len();
        (0..n)
            .map(|i| {
                let (p, q) = (self.vertices[i], self.vertices[(i + 1) % n]);
                let cross = det(b - a, p - a) * det(b - a, q - a) < 0.0
                    && det(q - p, a - p) * det(q - p, b - p) < 0.0;
                if cross {
                    0.0
                } else {
                    segment_distance(a, p, q)
                        .min(segment_distance(b, p, q))
                        .min(segment_distance(p, a, b))
                        .min(segment_distance(q, a, b))
                }
            })
            .fold(f64::INFINITY, f64::min)
    }

    /// The distance from `p` to the polygon's boundary.
    pub fn boundary_distance_m(&self, p: Vec2) -> f64 {
        (0..self.vertices.len())
            .map(|i| self.edge_distance_m(i, p))
            .fold(f64::INFINITY, f64::min)
    }

    /// The distance from `p` to edge `i` (from vertex `i` to the next). The boundary distance
    /// is the least of these, so a minimum over any set of edges that holds the nearest one is
    /// the boundary distance bit for bit.
    pub fn edge_distance_m(&self, i: usize, p: Vec2) -> f64 {
        let n = self.vertices.len();
        segment_distance(p, self.vertices[i], self.vertices[(i + 1) % n])
    }
}

impl StaticGeometry for Polygon {
    fn clearance_m(&self, p: Vec2) -> f64 {
        let d = self.boundary_distance_m(p);
        if self.contains(p) { -d } else { d }
    }

    /// parry2d's shape cast of a ball against the polygon's boundary.
    fn first_contact_s(
        &self,
        centre: Vec2,
        velocity: Vec2,
        radius_m: f64,
        horizon_s: f64,
    ) -> Option<f64> {
        // A disc whose whole sweep stays clear of the bounding box cannot touch the polygon.
        let reach = radius_m + velocity.norm() * horizon_s;
        if self.box_distance_sq(centre) > reach * reach {
            return None;
        }
        if self.clearance_m(centre) <= radius_m {
            return Some(0.0);
        }
        let options = ShapeCastOptions {
            max_time_of_impact: horizon_s,
            target_distance: 0.0,
            stop_at_penetration: true,
            compute_impact_geometry_on_penetration: false,
        };
        let ball = Ball::new(radius_m);
        let hit = cast_shapes(
            &Isometry::translation(centre.x, centre.y),
            &Vector::new(velocity.x, velocity.y),
            &ball,
            &Isometry::identity(),
            &Vector::zeros(),
            &self.boundary,
            options,
        )
        .ok()
        .flatten()?;
        Some(hit.time_of_impact)
    }
}

/// The obstacles of a scenario, as the world meets them: the nearest and the first.
#[derive(Clone, Debug, Default)]
pub struct Walls {
    polygons: Vec<Polygon>,
}

/// How a scenario names its obstacles: polygons of `[x, y]` vertices (m), any orientation.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(transparent)]
pub struct ObstacleSpec(pub Vec<Vec<[f64; 2]>>);

impl ObstacleSpec {
    pub fn is_empty(&self) -> bool {
        self.0.is_empty()
    }

    /// The polygons as points.
    pub fn polygons(&self) -> Vec<Vec<Vec2>> {
        self.0
            .iter()
            .map(|ring| ring.iter().map(|&[x, y]| Vec2::new(x, y)).collect())
            .collect()
    }
}

impl Walls {
    /// Checks and builds every polygon of `spec`.
    pub fn new(spec: &ObstacleSpec) -> Result<Self, SimError> {
        if spec.0.len() > MAX_POLYGONS {
            return Err(SimError::Config(format!(
                "obstacles: at most {MAX_POLYGONS} polygons, got {}",
                spec.0.len()
            )));
        }
        let total: usize = spec.0.iter().map(Vec::len).sum();
        if total > MAX_TOTAL_VERTICES {
            return Err(SimError::Config(format!(
                "obstacles: at most {MAX_TOTAL_VERTICES} vertices in all, got {total}"
            )));
        }
        let polygons = spec
            .polygons()
            .iter()
            .enumerate()
            .map(|(k, ring)| Polygon::new(k, ring))
            .collect::<Result<_, _>>()?;
        Ok(Self { polygons })
    }

    pub fn is_empty(&self) -> bool {
        self.polygons.is_empty()
    }

    pub fn polygons(&self) -> &[Polygon] {
        &self.polygons
    }

    /// The polygons' vertex rings, counterclockwise, for ORCA.
    pub fn rings(&self) -> Vec<Vec<Vec2>> {
        self.polygons.iter().map(|p| p.vertices.clone()).collect()
    }
}

impl StaticGeometry for Walls {
    /// Infinite with no obstacles.
    fn clearance_m(&self, p: Vec2) -> f64 {
        self.polygons
            .iter()
            .map(|poly| poly.clearance_m(p))
            .fold(f64::INFINITY, f64::min)
    }

    fn first_contact_s(
        &self,
        centre: Vec2,
        velocity: Vec2,
        radius_m: f64,
        horizon_s: f64,
    ) -> Option<f64> {
        self.polygons
            .iter()
            .filter_map(|poly| poly.first_contact_s(centre, velocity, radius_m, horizon_s))
            .min_by(f64::total_cmp)
    }
}

/// The closed-form contact of a disc with one segment, for checking parry2d's: the earlier of
/// the centre reaching the segment's line at `radius_m` within the segment, and the disc
/// reaching either end point.
pub fn segment_contact_s(
    a: Vec2,
    b: Vec2,
    centre: Vec2,
    velocity: Vec2,
    radius_m: f64,
    horizon_s: f64,
) -> Option<f64> {
    let ends = [a, b]
        .into_iter()
        .filter_map(|e| first_contact_s(centre - e, velocity, radius_m, horizon_s));
    let ab = b - a;
    let normal = Vec2::new(-ab.y, ab.x).normalize();
    let (side, approach) = (normal.dot(&(centre - a)), normal.dot(&velocity));
    let face = (approach != 0.0)
        .then(|| (side - radius_m * side.signum()) / -approach)
        .filter(|&t| (0.0..=horizon_s).contains(&t))
        .filter(|&t| {
            let s = (centre + t * velocity - a).dot(&ab) / ab.norm_squared();
            (0.0..=1.0).contains(&s)
        });
    ends.chain(face).min_by(f64::total_cmp)
}

#[cfg(test)]
mod tests {
    /// By hand, the unit square against segments: one a metre to its right (1 m), one
    /// crossing it with both ends outside (0), one inside it (0), and one diagonal past a
    /// corner, nearest at the corner (1, 1): its line x + y = 3 is √2/2 m away.
    #[test]
    fn segment_distances_to_the_unit_square() {
        let square = Polygon::new(
            0,
            &[
                Vec2::new(0.0, 0.0),
                Vec2::new(1.0, 0.0),
                Vec2::new(1.0, 1.0),
                Vec2::new(0.0, 1.0),
            ],
        )
        .unwrap();
        let d = |a: (f64, f64), b: (f64, f64)| {
            square.segment_distance_m(Vec2::new(a.0, a.1), Vec2::new(b.0, b.1))
        };
        assert_eq!(d((2.0, 0.5), (3.0, 0.5)), 1.0);
        assert_eq!(d((-1.0, 0.5), (2.0, 0.5)), 0.0);
        assert_eq!(d((0.2, 0.2), (0.8, 0.7)), 0.0);
        assert!((d((3.0, 0.0), (0.0, 3.0)) - 0.5f64.sqrt()).abs() < 1e-12);
        assert_eq!(d((1.5, 2.0), (1.5, 2.0)), 0.5f64.hypot(1.0));
    }

    use super::*;
    use proptest::prelude::*;

    fn square(c: Vec2, h: f64) -> Vec<Vec2> {
        [(-1.0, -1.0), (1.0, -1.0), (1.0, 1.0), (-1.0, 1.0)]
            .map(|(x, y)| c + h * Vec2::new(x, y))
            .to_vec()
    }

    #[test]
    fn polygons_are_stored_counterclockwise_and_bad_ones_refused() {
        let mut cw = square(Vec2::zeros(), 1.0);
        cw.reverse();
        let p = Polygon::new(0, &cw).unwrap();
        assert!(doubled_area(p.vertices()) > 0.0);
        let bowtie = [(0.0, 0.0), (2.0, 2.0), (2.0, 0.0), (0.0, 1.0)].map(|(x, y)| Vec2::new(x, y));
        assert!(matches!(
            Polygon::new(3, &bowtie),
            Err(SimError::Obstacle {
                polygon: 3,
                reason: "crosses itself"
            })
        ));
        let line = [(0.0, 0.0), (1.0, 1.0), (2.0, 2.0)].map(|(x, y)| Vec2::new(x, y));
        assert!(Polygon::new(0, &line).is_err());
        assert!(Polygon::new(0, &[Vec2::zeros(), Vec2::new(1.0, 0.0)]).is_err());
    }

    /// Hand-worked: the unit square's clearance is the distance to the nearest side outside
    /// and minus it inside; at a corner diagonal it is the corner distance.
    #[test]
    fn clearance_is_the_signed_distance() {
        let p = Polygon::new(0, &square(Vec2::zeros(), 1.0)).unwrap();
        assert!((p.clearance_m(Vec2::new(3.0, 0.0)) - 2.0).abs() < 1e-12);
        assert!((p.clearance_m(Vec2::new(0.5, 0.0)) + 0.5).abs() < 1e-12);
        assert!((p.clearance_m(Vec2::new(2.0, 2.0)) - 2f64.sqrt()).abs() < 1e-12);
    }

    /// A robot at 20 m/s (5 m per 0.25 s step) toward a wall 5 cm thick: the end point is past
    /// the wall, the swept contact still finds it, when the disc's edge reaches the face.
    #[test]
    fn a_fast_disc_cannot_pass_through_a_thin_wall() {
        let wall =
            [(1.0, -2.0), (1.05, -2.0), (1.05, 2.0), (1.0, 2.0)].map(|(x, y)| Vec2::new(x, y));
        let p = Polygon::new(0, &wall).unwrap();
        let t = p
            .first_contact_s(Vec2::zeros(), Vec2::new(20.0, 0.0), 0.3, 0.25)
            .unwrap();
        assert!((t - 0.7 / 20.0).abs() < 1e-9, "{t}");
        assert!(p.clearance_m(Vec2::new(5.0, 0.0)) > 0.3);
    }

    /// The closed-form arena contacts, hand-worked: from the centre of a 6 m circle at 2 m/s a
    /// 0.3 m disc touches after 5.7 / 2 s; in a square of half side 6 it first reaches the
    /// axis it moves fastest along.
    #[test]
    fn arena_contact_times_are_the_closed_forms() {
        let circle = Arena::Circle { radius_m: 6.0 };
        let t =
            StaticGeometry::first_contact_s(&circle, Vec2::zeros(), Vec2::new(0.0, 2.0), 0.3, 10.0);
        assert!((t.unwrap() - 2.85).abs() < 1e-12);
        let sq = Arena::Square { half_side_m: 6.0 };
        let t = StaticGeometry::first_contact_s(
            &sq,
            Vec2::new(1.0, 0.0),
            Vec2::new(1.0, -2.0),
            0.3,
            10.0,
        );
        assert!((t.unwrap() - 2.85).abs() < 1e-12);
        assert_eq!(
            StaticGeometry::first_contact_s(&sq, Vec2::zeros(), Vec2::new(1.0, 0.0), 0.3, 1.0),
            None
        );
    }

    proptest! {
        /// parry2d's shape cast against a triangle equals the closed form over its three edges.
        #[test]
        fn parry_contact_matches_the_closed_form(
            ax in -3.0..3.0f64, ay in -3.0..3.0f64, bx in -3.0..3.0f64, by in -3.0..3.0f64,
            cx in -3.0..3.0f64, cy in -3.0..3.0f64,
            px in -8.0..8.0f64, py in -8.0..8.0f64, vx in -10.0..10.0f64, vy in -10.0..10.0f64,
            r in 0.05..1.0f64,
        ) {
            let tri = [Vec2::new(ax, ay), Vec2::new(bx, by), Vec2::new(cx, cy)];
            prop_assume!(doubled_area(&tri).abs() > 0.5);
            let p = Polygon::new(0, &tri).unwrap();
            let (centre, v) = (Vec2::new(px, py), Vec2::new(vx, vy));
            prop_assume!(p.clearance_m(centre) > r + 1e-6);
            let want = (0..3)
                .filter_map(|i| segment_contact_s(tri[i], tri[(i + 1) % 3], centre, v, r, 1.0))
                .min_by(f64::total_cmp);
            let got = p.first_contact_s(centre, v, r, 1.0);
            match (got, want) {
                (Some(g), Some(w)) => prop_assert!((g - w).abs() < 1e-6, "parry {g} vs {w}"),
                (None, None) => {}
                // Grazing contacts at the horizon may fall either side of it.
                (g, w) => prop_assert!(
                    g.or(w).is_some_and(|t| t > 1.0 - 1e-6),
                    "parry {g:?} vs closed form {w:?}"
                ),
            }
        }

        /// The square arena's closed form equals parry2d's cast against the same square (as an
        /// inward-facing polygon boundary).
        #[test]
        fn square_arena_contact_matches_parry(
            px in -5.0..5.0f64, py in -5.0..5.0f64, vx in -10.0..10.0f64, vy in -10.0..10.0f64,
        ) {
            let sq = Arena::Square { half_side_m: 6.0 };
            let boundary = Polygon::new(0, &square(Vec2::zeros(), 6.0)).unwrap();
            let (centre, v) = (Vec2::new(px, py), Vec2::new(vx, vy));
            let want = StaticGeometry::first_contact_s(&sq, centre, v, 0.3, 10.0);
            let options = ShapeCastOptions::with_max_time_of_impact(10.0);
            let got = cast_shapes(
                &Isometry::translation(px, py), &Vector::new(vx, vy), &Ball::new(0.3),
                &Isometry::identity(), &Vector::zeros(), &boundary.boundary, options,
            ).unwrap().map(|h| h.time_of_impact);
            match (got, want) {
                (Some(g), Some(w)) => prop_assert!((g - w).abs() < 1e-6, "parry {g} vs {w}"),
                (g, w) => prop_assert_eq!(g.is_some(), w.is_some()),
            }
        }
    }
}
