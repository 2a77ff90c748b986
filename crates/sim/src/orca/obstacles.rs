//! RVO2's static obstacles: polygons as rings of directed edges (`addObstacle`), the binary
//! space partition over them (`processObstacles`, which splits the edges a partition line
//! crosses), the obstacle neighbours of an agent (`computeObstacleNeighbors`, found without
//! RVO2's walk of the partition in [`neighbours`]) and the half-planes they add to its linear
//! program (the first part of `computeNewVelocity`).
//!
//! Every operation is RVO2's, in `f32` and, but for the neighbours' walk, in its order, so
//! velocities equal RVO2's bit for bit (`tests/it/orca_rvo2.rs`, the Blocks example and random
//! cases with obstacles).

use super::{Agent32, Line, RVO_EPSILON, V, abs_sq, det, div, dot, normalize};
use crate::SimError;
use crate::geom::Vec2;

mod neighbours;
use neighbours::Columns;
pub(super) use neighbours::NeighbourScratch;

/// One directed edge of an obstacle: from `point` to the `next` vertex's point.
#[derive(Clone, Copy, Debug)]
struct Edge {
    point: V,
    /// Unit vector along the edge.
    direction: V,
    next: usize,
    previous: usize,
    /// Whether the obstacle is convex at `point` (an edge made by a split always is).
    convex: bool,
}

/// A node of the partition: the edge whose line splits the edges below it.
#[derive(Clone, Copy, Debug)]
struct Node {
    edge: usize,
    left: Option<usize>,
    right: Option<usize>,
}

/// A node as the queries read it: its edge's end points and length, copied out of the edges
/// once the partition is built (the same `f32` values RVO2 computes at each visit).
#[derive(Clone, Copy, Debug)]
struct Split {
    o1: V,
    o2: V,
    /// `absSq(o2 − o1)` and its reciprocal.
    length_sq: f32,
    inv_length_sq: f32,
    edge: usize,
    left: Option<usize>,
    right: Option<usize>,
    /// The bounding box of every edge at or below this node (m).
    lo: [f64; 2],
    hi: [f64; 2],
}

/// How much farther than the radius from a query's line a subtree's box must lie for the
/// visibility query to skip it: far more than the rounding of RVO2's `f32` distances (m).
const VISIBILITY_MARGIN_M: f64 = 1e-3;

/// A visibility query's line in `f64`: a point on it, its direction scaled to unit length,
/// and the radius plus margin; `None` for a query too short to have a direction.
struct Probe {
    line: Option<([f64; 2], [f64; 2], f64)>,
}

impl Probe {
    fn new(q1: V, q2: V, radius: f32) -> Self {
        let a = [f64::from(q1.x), f64::from(q1.y)];
        let d = [f64::from(q2.x) - a[0], f64::from(q2.y) - a[1]];
        let len = (d[0] * d[0] + d[1] * d[1]).sqrt();
        let reach = f64::from(radius) + VISIBILITY_MARGIN_M;
        Self {
            line: (len >= 1e-6).then(|| (a, [d[0] / len, d[1] / len], reach)),
        }
    }
}

/// Static obstacles, processed as RVO2's `processObstacles` leaves them. RVO2's convention
/// holds: a polygon's vertices go counterclockwise (agents stay outside); a clockwise ring
/// keeps agents inside it (a room's walls); two vertices make a two-sided segment.
#[derive(Clone, Debug, Default)]
pub struct Obstacles {
    edges: Vec<Edge>,
    /// The partition while [`Obstacles::build`] makes it; emptied into `splits` once built.
    nodes: Vec<Node>,
    /// The partition's nodes with their edges' points (the same indices).
    splits: Vec<Split>,
    /// The same nodes as columns, for the neighbour query.
    columns: Columns,
    root: Option<usize>,
    /// Edges as given, before the partition split any (for drawing and contact).
    polygons: Vec<Vec<Vec2>>,
}

/// RVO2's `leftOf`: positive when `c` lies left of the line from `a` to `b`.
fn left_of(a: V, b: V, c: V) -> f32 {
    det(a - c, b - a)
}

/// The (larger, smaller) side sizes a split leaves: RVO2 compares splits by this pair.
fn balance(left: usize, right: usize) -> (usize, usize) {
    (left.max(right), left.min(right))
}

impl Obstacles {
    /// No obstacles (the paper's open arena).
    pub fn none() -> Self {
        Self::default()
    }

    /// The polygons, each added as RVO2's `addObstacle` adds it, then partitioned as
    /// `processObstacles` does. A polygon needs two or more finite vertices.
    pub fn new(polygons: &[Vec<Vec2>]) -> Result<Self, SimError> {
        let mut obstacles = Self::default();
        for (k, polygon) in polygons.iter().enumerate() {
            let bad = |reason| SimError::Obstacle { polygon: k, reason };
            if polygon.len() < 2 {
                return Err(bad("needs at least two vertices"));
            }
            if polygon
                .iter()
                .any(|p| !(p.x.is_finite() && p.y.is_finite()))
            {
                return Err(bad("has a vertex that is not a finite number"));
            }
            let narrow = |p: &Vec2| V::new(p.x as f32, p.y as f32);
            let ring: Vec<V> = polygon.iter().map(narrow).collect();
            if ring
                .iter()
                .enumerate()
                .any(|(i, p)| *p == ring[(i + 1) % ring.len()])
            {
                return Err(bad("has two consecutive vertices at the same point"));
            }
            obstacles.add(&ring);
            obstacles.polygons.push(polygon.clone());
        }
        let all: Vec<usize> = (0..obstacles.edges.len()).collect();
        obstacles.root = obstacles.build(&all);
        let nodes = std::mem::take(&mut obstacles.nodes);
        obstacles.splits = nodes
            .iter()
            .map(|n| {
                let (o1, o2) = (obstacles.point(n.edge), obstacles.next_point(n.edge));
                let length_sq = abs_sq(o2 - o1);
                Split {
                    o1,
                    o2,
                    length_sq,
                    inv_length_sq: 1.0 / length_sq,
                    edge: n.edge,
                    left: n.left,
                    right: n.right,
                    lo: [f64::INFINITY; 2],
                    hi: [f64::NEG_INFINITY; 2],
                }
            })
            .collect();
        if let Some(root) = obstacles.root {
            obstacles.bound(root);
        }
        obstacles.columns = Columns::new(&obstacles.splits);
        Ok(obstacles)
    }

    /// Whether there are none.
    pub fn is_empty(&self) -> bool {
        self.edges.is_empty()
    }

    /// The polygons as given.
    pub fn polygons(&self) -> &[Vec<Vec2>] {
        &self.polygons
    }

    /// Sets the bounding box of `node`'s subtree (its edge's end points and its children's
    /// boxes) and returns it.
    fn bound(&mut self, node: usize) -> ([f64; 2], [f64; 2]) {
        let split = self.splits[node];
        let (mut lo, mut hi) = (split.lo, split.hi);
        let mut join = |(l, h): ([f64; 2], [f64; 2])| {
            for k in 0..2 {
                lo[k] = lo[k].min(l[k]);
                hi[k] = hi[k].max(h[k]);
            }
        };
        for p in [split.o1, split.o2] {
            let p = [f64::from(p.x), f64::from(p.y)];
            join((p, p));
        }
        for child in [split.left, split.right].into_iter().flatten() {
            join(self.bound(child));
        }
        (self.splits[node].lo, self.splits[node].hi) = (lo, hi);
        (lo, hi)
    }

    /// Whether every edge below `node` lies on one side of the probe's line, farther than its
    /// reach from it. RVO2's visibility recursion can only answer "hidden" at an edge whose end
    /// points straddle that line or come within the radius of it, so such a subtree answers
    /// "visible" whatever its structure, and is not walked.
    fn clear_of_line(split: &Split, probe: &Probe) -> bool {
        let Some((a, d, reach)) = probe.line else {
            return false;
        };
        let side = |x: f64, y: f64| d[0] * (y - a[1]) - d[1] * (x - a[0]);
        let corners = [
            side(split.lo[0], split.lo[1]),
            side(split.lo[0], split.hi[1]),
            side(split.hi[0], split.lo[1]),
            side(split.hi[0], split.hi[1]),
        ];
        corners.iter().all(|&c| c > reach) || corners.iter().all(|&c| c < -reach)
    }

    /// RVO2's `addObstacle`.
    fn add(&mut self, ring: &[V]) {
        let (first, n) = (self.edges.len(), ring.len());
        for (i, &point) in ring.iter().enumerate() {
            let (prev, next) = ((i + n - 1) % n, (i + 1) % n);
            let convex = n == 2 || left_of(ring[prev], point, ring[next]) >= 0.0;
            self.edges.push(Edge {
                point,
                direction: normalize(ring[next] - point),
                next: first + next,
                previous: first + prev,
                convex,
            });
        }
    }

    /// RVO2's `buildObstacleTreeRecursive`: the edge whose line splits the others most evenly
    /// (fewest on the larger side, then on the smaller) becomes the node; edges its line
    /// crosses are split in two.
    fn build(&mut self, edges: &[usize]) -> Option<usize> {
        if edges.is_empty() {
            return None;
        }
        let split = self.best_split(edges);
        let (i1, i2) = (self.point(split), self.next_point(split));
        let (mut left, mut right) = (Vec::new(), Vec::new());
        for &j in edges.iter().filter(|&&j| j != split) {
            let (j1, j2) = (self.point(j), self.next_point(j));
            let (a, b) = (left_of(i1, i2, j1), left_of(i1, i2, j2));
            if a >= -RVO_EPSILON && b >= -RVO_EPSILON {
                left.push(j);
            } else if a <= RVO_EPSILON && b <= RVO_EPSILON {
                right.push(j);
            } else {
                let t = det(i2 - i1, j1 - i1) / det(i2 - i1, j1 - j2);
                let new = self.split_edge(j, j1 + t * (j2 - j1));
                if a > 0.0 {
                    left.push(j);
                    right.push(new);
                } else {
                    right.push(j);
                    left.push(new);
                }
            }
        }
        let node = self.nodes.len();
        self.nodes.push(Node {
            edge: split,
            left: None,
            right: None,
        });
        self.nodes[node].left = self.build(&left);
        self.nodes[node].right = self.build(&right);
        Some(node)
    }

    /// The edge of `edges` RVO2 splits on (its first best, with RVO2's early exit).
    fn best_split(&self, edges: &[usize]) -> usize {
        let (mut best, mut min) = (0, (edges.len(), edges.len()));
        for (i, &ei) in edges.iter().enumerate() {
            let (i1, i2) = (self.point(ei), self.next_point(ei));
            let (mut left, mut right) = (0, 0);
            for (j, &ej) in edges.iter().enumerate() {
                if i == j {
                    continue;
                }
                let a = left_of(i1, i2, self.point(ej));
                let b = left_of(i1, i2, self.next_point(ej));
                if a >= -RVO_EPSILON && b >= -RVO_EPSILON {
                    left += 1;
                } else if a <= RVO_EPSILON && b <= RVO_EPSILON {
                    right += 1;
                } else {
                    left += 1;
                    right += 1;
                }
                if balance(left, right) >= balance(min.0, min.1) {
                    break;
                }
            }
            if balance(left, right) < balance(min.0, min.1) {
                min = (left, right);
                best = i;
            }
        }
        edges[best]
    }

    /// Splits edge `j` at `at`: the new edge runs from `at` to `j`'s old next vertex.
    fn split_edge(&mut self, j: usize, at: V) -> usize {
        let new = self.edges.len();
        let old = self.edges[j];
        self.edges.push(Edge {
            point: at,
            direction: old.direction,
            next: old.next,
            previous: j,
            convex: true,
        });
        self.edges[old.next].previous = new;
        self.edges[j].next = new;
        new
    }

    fn point(&self, e: usize) -> V {
        self.edges[e].point
    }

    fn next_point(&self, e: usize) -> V {
        self.edges[self.edges[e].next].point
    }

    /// RVO2's `queryVisibility` (in its `f32`): whether a disc of `radius_m` can move from
    /// `from` to `to` in a straight line without touching an obstacle (always, with none).
    pub fn visible(&self, from: Vec2, to: Vec2, radius_m: f64) -> bool {
        let narrow = |p: Vec2| V::new(p.x as f32, p.y as f32);
        let (q1, q2, radius) = (narrow(from), narrow(to), radius_m as f32);
        self.visible_below(q1, q2, radius, &Probe::new(q1, q2, radius), self.root)
    }

    fn visible_below(&self, q1: V, q2: V, radius: f32, probe: &Probe, node: Option<usize>) -> bool {
        let Some(node) = node.map(|n| &self.splits[n]) else {
            return true;
        };
        if Self::clear_of_line(node, probe) {
            return true;
        }
        let (o1, o2) = (node.o1, node.o2);
        let (q1_left, q2_left) = (left_of(o1, o2, q1), left_of(o1, o2, q2));
        let inv_length = node.inv_length_sq;
        let r_sq = radius * radius;
        let clear_of_line =
            q1_left * q1_left * inv_length >= r_sq && q2_left * q2_left * inv_length >= r_sq;
        if q1_left >= 0.0 && q2_left >= 0.0 {
            return self.visible_below(q1, q2, radius, probe, node.left)
                && (clear_of_line || self.visible_below(q1, q2, radius, probe, node.right));
        }
        if q1_left <= 0.0 && q2_left <= 0.0 {
            return self.visible_below(q1, q2, radius, probe, node.right)
                && (clear_of_line || self.visible_below(q1, q2, radius, probe, node.left));
        }
        if q1_left >= 0.0 && q2_left <= 0.0 {
            // Seen from the left to the right through the line: both sides must be clear.
            return self.visible_below(q1, q2, radius, probe, node.left)
                && self.visible_below(q1, q2, radius, probe, node.right);
        }
        let (p1_left, p2_left) = (left_of(q1, q2, o1), left_of(q1, q2, o2));
        let inv_length_q = 1.0 / abs_sq(q2 - q1);
        p1_left * p2_left >= 0.0
            && p1_left * p1_left * inv_length_q > r_sq
            && p2_left * p2_left * inv_length_q > r_sq
            && self.visible_below(q1, q2, radius, probe, node.left)
            && self.visible_below(q1, q2, radius, probe, node.right)
    }

    /// RVO2's `computeObstacleNeighbors` as RVO2 writes it, walking the partition: the
    /// reference [`Obstacles::neighbours`] is held to.
    #[cfg(test)]
    fn neighbours_by_walk(&self, p: V, range_sq: f32, out: &mut Vec<(f32, usize)>) {
        out.clear();
        self.query(p, range_sq, self.root, out);
    }

    #[cfg(test)]
    fn query(&self, p: V, range_sq: f32, node: Option<usize>, out: &mut Vec<(f32, usize)>) {
        let Some(node) = node.map(|n| &self.splits[n]) else {
            return;
        };
        let (o1, o2) = (node.o1, node.o2);
        let agent_left = left_of(o1, o2, p);
        let (near, far) = if agent_left >= 0.0 {
            (node.left, node.right)
        } else {
            (node.right, node.left)
        };
        self.query(p, range_sq, near, out);
        let dist_sq_line = agent_left * agent_left / node.length_sq;
        if dist_sq_line < range_sq {
            if agent_left < 0.0 {
                // The agent is on the edge's right (outer) side: it sees the edge.
                self.insert(p, (node.edge, o1, o2), range_sq, out);
            }
            self.query(p, range_sq, far, out);
        }
    }

    /// RVO2's `insertObstacleNeighbor`: distance to the segment, then insertion in order.
    #[cfg(test)]
    fn insert(&self, p: V, (e, a, b): (usize, V, V), range_sq: f32, out: &mut Vec<(f32, usize)>) {
        let r = dot(p - a, b - a) / abs_sq(b - a);
        let dist_sq = if r < 0.0 {
            abs_sq(p - a)
        } else if r > 1.0 {
            abs_sq(p - b)
        } else {
            abs_sq(p - (a + r * (b - a)))
        };
        if dist_sq < range_sq {
            out.push((dist_sq, e));
            let mut i = out.len() - 1;
            while i != 0 && dist_sq < out[i - 1].0 {
                out[i] = out[i - 1];
                i -= 1;
            }
            out[i] = (dist_sq, e);
        }
    }

    /// The half-planes of the obstacle edges `neighbours` for agent `me`, pushed onto `lines`
    /// (RVO2 builds them before the agents' and never lets the agents' relax them).
    pub(super) fn lines(
        &self,
        me: &Agent32,
        inv_horizon: f32,
        neighbours: &[(f32, usize)],
        lines: &mut Vec<Line>,
    ) {
        for &(_, e) in neighbours {
            if let Some(line) = self.line(me, inv_horizon, e, lines) {
                lines.push(line);
            }
        }
    }

    /// Whether an earlier line already keeps the agent off both ends of edge `e`.
    fn covered(&self, me: &Agent32, inv_horizon: f32, rel1: V, rel2: V, lines: &[Line]) -> bool {
        let clear = |rel: V, l: &Line| {
            det(inv_horizon * rel - l.point, l.direction) - inv_horizon * me.radius_m
                >= -RVO_EPSILON
        };
        lines.iter().any(|l| clear(rel1, l) && clear(rel2, l))
    }

    /// One edge's half-plane, as RVO2 constructs it (`None` where RVO2 adds none).
    fn line(&self, me: &Agent32, inv_horizon: f32, e: usize, lines: &[Line]) -> Option<Line> {
        let (mut o1, mut o2) = (e, self.edges[e].next);
        let rel1 = self.point(o1) - me.position;
        let rel2 = self.point(o2) - me.position;
        if self.covered(me, inv_horizon, rel1, rel2, lines) {
            return None;
        }
        let (dist_sq1, dist_sq2) = (abs_sq(rel1), abs_sq(rel2));
        let radius = me.radius_m;
        let radius_sq = radius * radius;
        let edge = self.point(o2) - self.point(o1);
        let s = dot(-rel1, edge) / abs_sq(edge);
        let dist_sq_line = abs_sq(-rel1 - s * edge);
        let at_origin = |direction| {
            Some(Line {
                point: V::zeros(),
                direction,
            })
        };
        let perp = |r: V| normalize(V::new(-r.y, r.x));
        if s < 0.0 && dist_sq1 <= radius_sq {
            // Colliding with the left vertex: ignored where it is not convex.
            return if self.edges[o1].convex {
                at_origin(perp(rel1))
            } else {
                None
            };
        }
        if s > 1.0 && dist_sq2 <= radius_sq {
            // Colliding with the right vertex: the next edge handles it unless this one must.
            let next = self.edges[o2];
            return if next.convex && det(rel2, next.direction) >= 0.0 {
                at_origin(perp(rel2))
            } else {
                None
            };
        }
        if (0.0..=1.0).contains(&s) && dist_sq_line <= radius_sq {
            // Colliding with the edge itself.
            return at_origin(-self.edges[o1].direction);
        }
        let leg = |rel: V, dist_sq: f32, sign: f32| {
            let l = (dist_sq - radius_sq).sqrt();
            div(
                V::new(
                    rel.x * l - sign * rel.y * radius,
                    sign * rel.x * radius + rel.y * l,
                ),
                dist_sq,
            )
        };
        // The legs of the velocity obstacle: from one vertex where the edge is seen obliquely.
        let (mut left_leg, mut right_leg);
        if s < 0.0 && dist_sq_line <= radius_sq {
            if !self.edges[o1].convex {
                return None;
            }
            o2 = o1;
            left_leg = leg(rel1, dist_sq1, 1.0);
            right_leg = leg(rel1, dist_sq1, -1.0);
        } else if s > 1.0 && dist_sq_line <= radius_sq {
            if !self.edges[o2].convex {
                return None;
            }
            o1 = o2;
            left_leg = leg(rel2, dist_sq2, 1.0);
            right_leg = leg(rel2, dist_sq2, -1.0);
        } else {
            left_leg = if self.edges[o1].convex {
                leg(rel1, dist_sq1, 1.0)
            } else {
                // A non-convex left vertex: the left leg extends the cut-off line.
                -self.edges[o1].direction
            };
            right_leg = if self.edges[o2].convex {
                leg(rel2, dist_sq2, -1.0)
            } else {
                self.edges[o1].direction
            };
        }
        // A leg that points into the neighbouring edge is replaced by that edge; a velocity
        // projected on such a "foreign" leg adds no constraint.
        let (v1, v2) = (self.edges[o1], self.edges[o2]);
        let left_neighbour = self.edges[v1.previous];
        let left_foreign = v1.convex && det(left_leg, -left_neighbour.direction) >= 0.0;
        if left_foreign {
            left_leg = -left_neighbour.direction;
        }
        let right_foreign = v2.convex && det(right_leg, v2.direction) <= 0.0;
        if right_foreign {
            right_leg = v2.direction;
        }
        self.project(
            me,
            inv_horizon,
            (o1, o2),
            (left_leg, right_leg),
            (left_foreign, right_foreign),
        )
    }

    /// Projects the agent's velocity on the nearest part of the edge's velocity obstacle: a
    /// cut-off circle, the cut-off line or a leg.
    fn project(
        &self,
        me: &Agent32,
        inv_horizon: f32,
        (o1, o2): (usize, usize),
        (left_leg, right_leg): (V, V),
        (left_foreign, right_foreign): (bool, bool),
    ) -> Option<Line> {
        let radius = me.radius_m;
        let left_cutoff = inv_horizon * (self.point(o1) - me.position);
        let right_cutoff = inv_horizon * (self.point(o2) - me.position);
        let cutoff = right_cutoff - left_cutoff;
        let one_vertex = o1 == o2;
        let t = if one_vertex {
            0.5
        } else {
            dot(me.velocity - left_cutoff, cutoff) / abs_sq(cutoff)
        };
        let t_left = dot(me.velocity - left_cutoff, left_leg);
        let t_right = dot(me.velocity - right_cutoff, right_leg);
        let on_circle = |centre: V| {
            let unit_w = normalize(me.velocity - centre);
            Some(Line {
                direction: V::new(unit_w.y, -unit_w.x),
                point: centre + radius * inv_horizon * unit_w,
            })
        };
        if (t < 0.0 && t_left < 0.0) || (one_vertex && t_left < 0.0 && t_right < 0.0) {
            return on_circle(left_cutoff);
        }
        if t > 1.0 && t_right < 0.0 {
            return on_circle(right_cutoff);
        }
        // Not `contains`: RVO2's comparisons are false for NaN, and so must these be.
        #[allow(clippy::manual_range_contains)]
        let dist_sq_cutoff = if t < 0.0 || t > 1.0 || one_vertex {
            f32::INFINITY
        } else {
            abs_sq(me.velocity - (left_cutoff + t * cutoff))
        };
        let dist_sq_left = if t_left < 0.0 {
            f32::INFINITY
        } else {
            abs_sq(me.velocity - (left_cutoff + t_left * left_leg))
        };
        let dist_sq_right = if t_right < 0.0 {
            f32::INFINITY
        } else {
            abs_sq(me.velocity - (right_cutoff + t_right * right_leg))
        };
        let along = |centre: V, direction: V| {
            Some(Line {
                direction,
                point: centre + radius * inv_horizon * V::new(-direction.y, direction.x),
            })
        };
        if dist_sq_cutoff <= dist_sq_left && dist_sq_cutoff <= dist_sq_right {
            return along(left_cutoff, -self.edges[o1].direction);
        }
        if dist_sq_left <= dist_sq_right {
            return if left_foreign {
                None
            } else {
                along(left_cutoff, left_leg)
            };
        }
        if right_foreign {
            None
        } else {
            along(right_cutoff, -right_leg)
        }
    }
}
