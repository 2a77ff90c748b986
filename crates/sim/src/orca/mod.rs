//! Optimal Reciprocal Collision Avoidance (van den Berg et al. 2011), ported from the RVO2 C++
//! library (Apache-2.0), static obstacles included ([`obstacles`]). The paper's closed arena
//! has none: its wall is handled by reflection in [`super::world`].
//!
//! The port keeps RVO2's structure on purpose — the same k-d tree for neighbours (so the same
//! neighbours are found in the same order, which matters because the linear programs are
//! order-sensitive), the same half-plane construction and the same linear programs 1–3 — so that
//! a velocity computed here can be compared line by line with RVO2's. It computes
//! in `f32`, as RVO2 does: the infeasible case (linear program 3) is ill-conditioned, and in `f64`
//! about one dense case in three hundred differed from RVO2 by more than 1e-4 m/s; in `f32` the two
//! agree to rounding. Inputs and outputs are `f64` like the rest of the simulator. The agreement is
//! pinned by `tests/orca_rvo2.rs` against RVO2 itself.

use serde::{Deserialize, Serialize};

use super::geom::Vec2;

mod examples;
mod obstacles;
pub use examples::Rvo2Example;
pub use obstacles::Obstacles;

/// RVO2's tolerance for "parallel" lines in the linear programs.
const RVO_EPSILON: f32 = 1e-5;
/// RVO2's k-d tree leaf size: a node of at most this many agents is scanned linearly.
const MAX_LEAF_SIZE: usize = 10;

/// The ORCA parameters as CrowdNav passes them to RVO2 (`crowd_nav/policy/orca.py`).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct OrcaParams {
    /// Agents farther than this are ignored (m). CrowdNav: 10.
    pub neighbor_dist_m: f64,
    /// At most this many nearest neighbours shape an agent's velocity. CrowdNav: 10.
    pub max_neighbors: usize,
    /// How far ahead (s) collisions with other agents are avoided. CrowdNav: 5.
    pub time_horizon_s: f64,
    /// How far ahead (s) collisions with static obstacles are avoided. CrowdNav: 5.
    pub time_horizon_obst_s: f64,
    /// Added to the body radius to give ORCA's radius (m). CrowdNav: 0.01 (plus a safety space of 0).
    pub radius_margin_m: f64,
}

impl Default for OrcaParams {
    fn default() -> Self {
        Self {
            neighbor_dist_m: 10.0,
            max_neighbors: 10,
            time_horizon_s: 5.0,
            time_horizon_obst_s: 5.0,
            radius_margin_m: 0.01,
        }
    }
}

/// One agent as ORCA sees it at the start of a step.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct OrcaAgent {
    /// Position (m).
    pub position: Vec2,
    /// Current velocity (m/s): what the neighbours assume this agent keeps doing.
    pub velocity: Vec2,
    /// The velocity this agent would take if alone (m/s).
    pub pref_velocity: Vec2,
    /// ORCA radius (m), margin included.
    pub radius_m: f64,
    /// Speed limit (m/s).
    pub max_speed_mps: f64,
}

/// ORCA's working precision (RVO2's).
type V = nalgebra::Vector2<f32>;

fn det(a: V, b: V) -> f32 {
    a.x * b.y - a.y * b.x
}

/// RVO2 divides a vector by multiplying with the reciprocal; rounding differs from a true
/// division, and near-degenerate cases branch on that rounding, so the port does the same.
fn div(v: V, s: f32) -> V {
    v * (1.0 / s)
}

fn normalize(v: V) -> V {
    div(v, v.norm())
}

/// RVO2's dot product, `x·x' + y·y'` in that order.
fn dot(a: V, b: V) -> f32 {
    a.x * b.x + a.y * b.y
}

/// RVO2's `absSq`: `v · v`.
fn abs_sq(v: V) -> f32 {
    dot(v, v)
}

/// An [`OrcaAgent`] in working precision.
#[derive(Clone, Copy, Debug)]
struct Agent32 {
    position: V,
    velocity: V,
    pref_velocity: V,
    radius_m: f32,
    max_speed_mps: f32,
}

#[derive(Clone, Copy, Debug)]
struct Line {
    point: V,
    direction: V,
}

#[derive(Clone, Copy, Debug, Default)]
struct Node {
    begin: usize,
    end: usize,
    left: usize,
    right: usize,
    min: [f32; 2],
    max: [f32; 2],
}

impl From<&OrcaAgent> for Agent32 {
    fn from(a: &OrcaAgent) -> Self {
        let narrow = |v: Vec2| V::new(v.x as f32, v.y as f32);
        Self {
            position: narrow(a.position),
            velocity: narrow(a.velocity),
            pref_velocity: narrow(a.pref_velocity),
            radius_m: a.radius_m as f32,
            max_speed_mps: a.max_speed_mps as f32,
        }
    }
}

/// Reciprocal time constants (1/s) the half-planes are built with.
struct Horizons {
    inv_agents: f32,
    inv_obstacles: f32,
    inv_dt: f32,
}

/// Reusable ORCA solver: the k-d tree, its agent order and line buffers, so one instance per
/// scene avoids allocation in the step loop. Its one state is the agent order the last step's
/// tree left (RVO2's, see [`Orca::new_velocities`]); after [`Orca::reset`] results depend on
/// the inputs alone.
#[derive(Debug, Default)]
pub struct Orca {
    agents: Vec<Agent32>,
    order: Vec<usize>,
    tree: Vec<Node>,
    neighbours: Vec<(f32, usize)>,
    obstacle_neighbours: Vec<(f32, usize)>,
    neighbour_scratch: obstacles::NeighbourScratch,
    lines: Vec<Line>,
    proj_lines: Vec<Line>,
}

impl Orca {
    pub fn new() -> Self {
        Self::default()
    }

    /// Starts a new scene: the next step orders agents `0..n` afresh, as a new RVO2 simulator
    /// does. Without it, steps continue one scene and the agent order of the last step's k-d
    /// tree is kept (see [`Orca::new_velocities`]).
    pub fn reset(&mut self) {
        self.order.clear();
    }

    /// Computes every agent's new velocity for a step of `dt_s` seconds, as one call of RVO2's
    /// `doStep` would (before it moves the agents). `out` is resized to `agents.len()`.
    ///
    /// Consecutive calls are consecutive steps of one scene, with the same agents at the same
    /// indices (agents may be added at the end): like RVO2's `KdTree`, the solver keeps the
    /// order its last tree partitioned the agents into and partitions that again. The order
    /// decides which of two neighbours at exactly the same distance comes first, and the
    /// linear programs depend on it, so a symmetric scene (RVO2's Circle example) stays equal
    /// to RVO2 over whole runs only this way. Call [`Orca::reset`] between scenes.
    pub fn new_velocities(
        &mut self,
        agents: &[OrcaAgent],
        obstacles: &Obstacles,
        params: &OrcaParams,
        dt_s: f64,
        out: &mut Vec<Vec2>,
    ) {
        out.clear();
        if agents.is_empty() {
            return;
        }
        let mut working = std::mem::take(&mut self.agents);
        working.clear();
        working.extend(agents.iter().map(Agent32::from));
        let horizon = Horizons {
            inv_agents: 1.0 / params.time_horizon_s as f32,
            inv_obstacles: 1.0 / params.time_horizon_obst_s as f32,
            inv_dt: 1.0 / dt_s as f32,
        };
        let horizon_obst = params.time_horizon_obst_s as f32;
        self.build_tree(&working);
        for i in 0..working.len() {
            let me = &working[i];
            let range = horizon_obst * me.max_speed_mps + me.radius_m;
            let (scratch, found) = (&mut self.neighbour_scratch, &mut self.obstacle_neighbours);
            obstacles.neighbours(me.position, range * range, scratch, found);
            self.neighbours.clear();
            if params.max_neighbors > 0 {
                let mut range_sq = (params.neighbor_dist_m as f32).powi(2);
                self.query(&working, i, params.max_neighbors, &mut range_sq, 0);
            }
            let v = self.velocity_for(&working, i, obstacles, &horizon);
            out.push(Vec2::new(f64::from(v.x), f64::from(v.y)));
        }
        self.agents = working;
    }

    fn build_tree(&mut self, agents: &[Agent32]) {
        // RVO2 appends new agents to the order it keeps; fewer agents means another scene.
        if self.order.len() > agents.len() {
            self.order.clear();
        }
        let known = self.order.len();
        self.order.extend(known..agents.len());
        self.tree.clear();
        self.tree.resize(2 * agents.len() - 1, Node::default());
        self.build_node(agents, 0, agents.len(), 0);
    }

    fn build_node(&mut self, agents: &[Agent32], begin: usize, end: usize, node: usize) {
        let p0 = agents[self.order[begin]].position;
        let (mut min, mut max) = ([p0.x, p0.y], [p0.x, p0.y]);
        for &a in &self.order[begin + 1..end] {
            let p = agents[a].position;
            min = [min[0].min(p.x), min[1].min(p.y)];
            max = [max[0].max(p.x), max[1].max(p.y)];
        }
        self.tree[node] = Node {
            begin,
            end,
            min,
            max,
            ..Node::default()
        };
        if end - begin <= MAX_LEAF_SIZE {
            return;
        }
        let axis = usize::from(max[0] - min[0] <= max[1] - min[1]);
        let split = 0.5 * (max[axis] + min[axis]);
        let coord = |a: usize| agents[a].position[axis];
        // Hoare-style partition exactly as RVO2's, so the tree (and neighbour order) match.
        let (mut left, mut right) = (begin, end);
        while left < right {
            while left < right && coord(self.order[left]) < split {
                left += 1;
            }
            while right > left && coord(self.order[right - 1]) >= split {
                right -= 1;
            }
            if left < right {
                self.order.swap(left, right - 1);
                left += 1;
                right -= 1;
            }
        }
        if left == begin {
            left += 1;
        }
        let (l, r) = (node + 1, node + 2 * (left - begin));
        self.tree[node].left = l;
        self.tree[node].right = r;
        self.build_node(agents, begin, left, l);
        self.build_node(agents, left, end, r);
    }

    fn query(&mut self, agents: &[Agent32], i: usize, k: usize, range_sq: &mut f32, node: usize) {
        let n = self.tree[node];
        if n.end - n.begin <= MAX_LEAF_SIZE {
            for idx in n.begin..n.end {
                self.insert_neighbour(agents, i, self.order[idx], k, range_sq);
            }
            return;
        }
        let p = agents[i].position;
        let box_dist_sq = |b: &Node| {
            let dx = (b.min[0] - p.x).max(0.0) + (p.x - b.max[0]).max(0.0);
            let dy = (b.min[1] - p.y).max(0.0) + (p.y - b.max[1]).max(0.0);
            dx * dx + dy * dy
        };
        let (dl, dr) = (
            box_dist_sq(&self.tree[n.left]),
            box_dist_sq(&self.tree[n.right]),
        );
        let (first, d_first, second, d_second) = if dl < dr {
            (n.left, dl, n.right, dr)
        } else {
            (n.right, dr, n.left, dl)
        };
        if d_first < *range_sq {
            self.query(agents, i, k, range_sq, first);
            if d_second < *range_sq {
                self.query(agents, i, k, range_sq, second);
            }
        }
    }

    fn insert_neighbour(
        &mut self,
        agents: &[Agent32],
        i: usize,
        j: usize,
        k: usize,
        range_sq: &mut f32,
    ) {
        if i == j {
            return;
        }
        let dist_sq = (agents[i].position - agents[j].position).norm_squared();
        if dist_sq >= *range_sq {
            return;
        }
        if self.neighbours.len() < k {
            self.neighbours.push((dist_sq, j));
        }
        let mut idx = self.neighbours.len() - 1;
        while idx != 0 && dist_sq < self.neighbours[idx - 1].0 {
            self.neighbours[idx] = self.neighbours[idx - 1];
            idx -= 1;
        }
        self.neighbours[idx] = (dist_sq, j);
        if self.neighbours.len() == k {
            *range_sq = self.neighbours[k - 1].0;
        }
    }

    fn velocity_for(
        &mut self,
        agents: &[Agent32],
        i: usize,
        obstacles: &Obstacles,
        horizon: &Horizons,
    ) -> V {
        let me = &agents[i];
        self.lines.clear();
        obstacles.lines(
            me,
            horizon.inv_obstacles,
            &self.obstacle_neighbours,
            &mut self.lines,
        );
        let obstacle_lines = self.lines.len();
        let inv_horizon = horizon.inv_agents;
        for &(_, j) in &self.neighbours {
            let other = &agents[j];
            let rel_pos = other.position - me.position;
            let rel_vel = me.velocity - other.velocity;
            let dist_sq = rel_pos.norm_squared();
            let r = me.radius_m + other.radius_m;
            let r_sq = r * r;
            let (direction, u);
            if dist_sq > r_sq {
                // Vector from the cut-off centre to the relative velocity.
                let w = rel_vel - inv_horizon * rel_pos;
                let w_len_sq = w.norm_squared();
                let dot = w.dot(&rel_pos);
                if dot < 0.0 && dot * dot > r_sq * w_len_sq {
                    // Project on the cut-off circle.
                    let w_len = w_len_sq.sqrt();
                    let unit_w = div(w, w_len);
                    direction = V::new(unit_w.y, -unit_w.x);
                    u = (r * inv_horizon - w_len) * unit_w;
                } else {
                    // Project on a leg of the velocity-obstacle cone.
                    let leg = (dist_sq - r_sq).sqrt();
                    direction = if det(rel_pos, w) > 0.0 {
                        div(
                            V::new(
                                rel_pos.x * leg - rel_pos.y * r,
                                rel_pos.x * r + rel_pos.y * leg,
                            ),
                            dist_sq,
                        )
                    } else {
                        -div(
                            V::new(
                                rel_pos.x * leg + rel_pos.y * r,
                                -rel_pos.x * r + rel_pos.y * leg,
                            ),
                            dist_sq,
                        )
                    };
                    u = rel_vel.dot(&direction) * direction - rel_vel;
                }
            } else {
                // Already overlapping: resolve within one time step.
                let inv_dt = horizon.inv_dt;
                let w = rel_vel - inv_dt * rel_pos;
                let w_len = w.norm();
                let unit_w = div(w, w_len);
                direction = V::new(unit_w.y, -unit_w.x);
                u = (r * inv_dt - w_len) * unit_w;
            }
            self.lines.push(Line {
                point: me.velocity + 0.5 * u,
                direction,
            });
        }
        let mut result = V::zeros();
        let fail = linear_program2(
            &self.lines,
            me.max_speed_mps,
            me.pref_velocity,
            false,
            &mut result,
        );
        if fail < self.lines.len() {
            linear_program3(
                &self.lines,
                obstacle_lines,
                &mut self.proj_lines,
                fail,
                me.max_speed_mps,
                &mut result,
            );
        }
        result
    }
}

/// Optimises along line `line_no` subject to the earlier lines and the speed circle.
fn linear_program1(
    lines: &[Line],
    line_no: usize,
    radius: f32,
    opt_velocity: V,
    direction_opt: bool,
    result: &mut V,
) -> bool {
    let line = lines[line_no];
    let dot = line.point.dot(&line.direction);
    let discriminant = dot * dot + radius * radius - line.point.norm_squared();
    if discriminant < 0.0 {
        // The speed circle fully invalidates this line.
        return false;
    }
    let sqrt_disc = discriminant.sqrt();
    let (mut t_left, mut t_right) = (-dot - sqrt_disc, -dot + sqrt_disc);
    for other in &lines[..line_no] {
        let denominator = det(line.direction, other.direction);
        let numerator = det(other.direction, line.point - other.point);
        if denominator.abs() <= RVO_EPSILON {
            // (Almost) parallel lines.
            if numerator < 0.0 {
                return false;
            }
            continue;
        }
        let t = numerator / denominator;
        if denominator >= 0.0 {
            t_right = t_right.min(t);
        } else {
            t_left = t_left.max(t);
        }
        if t_left > t_right {
            return false;
        }
    }
    let t = if direction_opt {
        if opt_velocity.dot(&line.direction) > 0.0 {
            t_right
        } else {
            t_left
        }
    } else {
        // Not `clamp`: it panics on NaN bounds, which degenerate (coincident) agents can produce.
        let t = line.direction.dot(&(opt_velocity - line.point));
        if t < t_left {
            t_left
        } else if t > t_right {
            t_right
        } else {
            t
        }
    };
    *result = line.point + t * line.direction;
    true
}

/// Returns the index of the line it fails on, or `lines.len()` on success.
fn linear_program2(
    lines: &[Line],
    radius: f32,
    opt_velocity: V,
    direction_opt: bool,
    result: &mut V,
) -> usize {
    *result = if direction_opt {
        // The optimisation velocity is a unit vector in this case.
        opt_velocity * radius
    } else if opt_velocity.norm_squared() > radius * radius {
        normalize(opt_velocity) * radius
    } else {
        opt_velocity
    };
    for (i, line) in lines.iter().enumerate() {
        if det(line.direction, line.point - *result) > 0.0 {
            let previous = *result;
            if !linear_program1(lines, i, radius, opt_velocity, direction_opt, result) {
                *result = previous;
                return i;
            }
        }
    }
    lines.len()
}

/// The infeasible case: minimise the largest violation of the agent lines, keeping the first
/// `obstacle_lines` (static obstacles) hard.
fn linear_program3(
    lines: &[Line],
    obstacle_lines: usize,
    proj_lines: &mut Vec<Line>,
    begin_line: usize,
    radius: f32,
    result: &mut V,
) {
    let mut distance = 0.0;
    for i in begin_line..lines.len() {
        let li = lines[i];
        if det(li.direction, li.point - *result) <= distance {
            continue;
        }
        proj_lines.clear();
        proj_lines.extend_from_slice(&lines[..obstacle_lines]);
        // As RVO2: every obstacle line stays, even where line i is one of them.
        for lj in &lines[obstacle_lines.min(i)..i] {
            let determinant = det(li.direction, lj.direction);
            let point = if determinant.abs() <= RVO_EPSILON {
                if li.direction.dot(&lj.direction) > 0.0 {
                    // Same direction: line j adds nothing.
                    continue;
                }
                0.5 * (li.point + lj.point)
            } else {
                li.point + (det(lj.direction, li.point - lj.point) / determinant) * li.direction
            };
            proj_lines.push(Line {
                point,
                direction: normalize(lj.direction - li.direction),
            });
        }
        let previous = *result;
        let opt = V::new(-li.direction.y, li.direction.x);
        if linear_program2(proj_lines, radius, opt, true, result) < proj_lines.len() {
            // In principle impossible: the result is already feasible here; a failure is float
            // round-off, so the previous result is kept (as RVO2 does).
            *result = previous;
        }
        distance = det(li.direction, li.point - *result);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn agent(p: (f64, f64), v: (f64, f64), pref: (f64, f64)) -> OrcaAgent {
        OrcaAgent {
            position: Vec2::new(p.0, p.1),
            velocity: Vec2::new(v.0, v.1),
            pref_velocity: Vec2::new(pref.0, pref.1),
            radius_m: 0.5,
            max_speed_mps: 1.0,
        }
    }

    fn solve(agents: &[OrcaAgent]) -> Vec<Vec2> {
        let mut out = Vec::new();
        Orca::new().new_velocities(
            agents,
            &Obstacles::none(),
            &OrcaParams::default(),
            0.25,
            &mut out,
        );
        out
    }

    #[test]
    fn a_lone_agent_takes_its_preferred_velocity_clipped_to_max_speed() {
        let v = solve(&[agent((0.0, 0.0), (0.0, 0.0), (0.3, 0.4))]);
        assert!((v[0] - Vec2::new(0.3, 0.4)).norm() < 1e-7);
        let v = solve(&[agent((0.0, 0.0), (0.0, 0.0), (3.0, 4.0))]);
        assert!((v[0] - Vec2::new(0.6, 0.8)).norm() < 1e-7);
    }

    #[test]
    fn distant_agents_do_not_interact() {
        let a = agent((0.0, 0.0), (1.0, 0.0), (1.0, 0.0));
        let b = agent((20.0, 0.0), (-1.0, 0.0), (-1.0, 0.0));
        let v = solve(&[a, b]);
        assert_eq!(v[0], Vec2::new(1.0, 0.0));
        assert_eq!(v[1], Vec2::new(-1.0, 0.0));
    }

    /// Hand-worked: two agents 4 m apart closing head-on at 1 m/s each. The relative velocity
    /// (2, 0) lies inside the truncated cone (τ = 5 s, r = 1 m); its closest exit is through a leg,
    /// so each agent takes half of the correction, symmetrically: their new velocities are
    /// mirror images, with equal and opposite sideways components.
    #[test]
    fn head_on_agents_share_the_avoidance_symmetrically() {
        let a = agent((-2.0, 0.0), (1.0, 0.0), (1.0, 0.0));
        let b = agent((2.0, 0.0), (-1.0, 0.0), (-1.0, 0.0));
        let v = solve(&[a, b]);
        assert!((v[0].x + v[1].x).abs() < 1e-7, "{v:?}");
        assert!((v[0].y + v[1].y).abs() < 1e-7, "{v:?}");
        assert!(v[0].y.abs() > 0.05, "they must sidestep: {v:?}");
        // The new relative velocity lies on the leg: the line through the origin at angle
        // asin(r/d) = asin(1/4) to the line joining them.
        let rel = v[0] - v[1];
        let angle = rel.y.abs().atan2(rel.x);
        assert!((angle - (0.25f64).asin()).abs() < 1e-6, "angle {angle}");
    }

    /// More agents than a leaf: the k-d tree must find the same nearest neighbours as a scan.
    #[test]
    fn tree_neighbours_match_brute_force() {
        let n = 57;
        let agents: Vec<OrcaAgent> = (0..n)
            .map(|i| {
                let t = i as f64 * 2.399_963;
                agent(
                    (
                        3.0 * t.cos() * (i as f64).sqrt(),
                        3.0 * t.sin() * (i as f64).sqrt(),
                    ),
                    (0.0, 0.0),
                    (0.0, 0.0),
                )
            })
            .collect();
        let agents: Vec<Agent32> = agents.iter().map(Agent32::from).collect();
        let mut orca = Orca::new();
        orca.build_tree(&agents);
        for i in 0..n {
            orca.neighbours.clear();
            let mut range_sq = 100.0;
            orca.query(&agents, i, 10, &mut range_sq, 0);
            let mut brute: Vec<(f32, usize)> = (0..n)
                .filter(|&j| j != i)
                .map(|j| ((agents[i].position - agents[j].position).norm_squared(), j))
                .filter(|&(d, _)| d < 100.0)
                .collect();
            brute.sort_by(|a, b| a.0.total_cmp(&b.0));
            brute.truncate(10);
            assert_eq!(orca.neighbours, brute, "agent {i}");
        }
    }
}
