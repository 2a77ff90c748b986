//! The pedestrians' way around obstacles, as RVO2's Roadmap example finds it: waypoints just
//! outside every convex obstacle corner, each waypoint's shortest visible path to a goal
//! (Dijkstra over the waypoints), and at each step the visible waypoint — or the goal itself —
//! that minimises the distance to it plus the rest of the path. ORCA alone only slides along a
//! wall, so a pedestrian whose goal lies straight behind a pillar would stand there.
//!
//! Visibility is RVO2's `queryVisibility` ([`Obstacles::visible`]). With no obstacles there are
//! no waypoints and every goal is visible: the open arena walks straight to its goals, as before.

use std::cmp::Reverse;
use std::collections::BinaryHeap;

use super::geom::{Arena, Vec2, det};
use super::orca::Obstacles;
use super::walls::{StaticGeometry, Walls};

/// How far outside the corner's edges a waypoint sits, beyond the pedestrian's radius (m).
const WAYPOINT_MARGIN_M: f64 = 0.15;

/// The waypoints of one scenario and which of them see each other.
#[derive(Clone, Debug, Default)]
pub struct Roadmap {
    nodes: Vec<Vec2>,
    /// The waypoints each one sees, with the length to each (m): those of waypoint i are
    /// `links[starts[i]..starts[i + 1]]`, in index order. A quarter of the pillars' pairs see
    /// each other, so a route relaxes a quarter of what a dense matrix would.
    links: Vec<(usize, f64)>,
    starts: Vec<usize>,
    radius_m: f64,
}

/// A waypoint's length of path, ordered by length (`total_cmp`), then index: the order in
/// which routes settle waypoints.
#[derive(Clone, Copy, Debug, PartialEq)]
struct Settle(f64, usize);

impl Eq for Settle {}

impl PartialOrd for Settle {
    fn partial_cmp(&self, other: &Self) -> Option<std::cmp::Ordering> {
        Some(self.cmp(other))
    }
}

impl Ord for Settle {
    fn cmp(&self, other: &Self) -> std::cmp::Ordering {
        self.0.total_cmp(&other.0).then(self.1.cmp(&other.1))
    }
}

/// Each waypoint's length of path to one goal (∞ where the goal cannot be reached).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Route {
    to_goal_m: Vec<f64>,
}

impl Roadmap {
    /// The waypoints for pedestrians of `radius_m` among `walls` (the same polygons as
    /// `obstacles`, which answer visibility): one outside each convex corner, where a disc of
    /// that radius fits inside the arena.
    pub fn new(walls: &Walls, obstacles: &Obstacles, arena: &Arena, radius_m: f64) -> Self {
        let mut nodes = Vec::new();
        for poly in walls.polygons() {
            let v = poly.vertices();
            let n = v.len();
            for i in 0..n {
                let (a, p, b) = (v[(i + n - 1) % n], v[i], v[(i + 1) % n]);
                let (e1, e2) = (p - a, b - p);
                if det(e1, e2) <= 0.0 {
                    continue; // A reflex corner: nothing to walk around.
                }
                // Outward normals of a counterclockwise ring point to the edges' right.
                let (n1, n2) = (
                    Vec2::new(e1.y, -e1.x).normalize(),
                    Vec2::new(e2.y, -e2.x).normalize(),
                );
                let bisector = (n1 + n2).normalize();
                let reach = (radius_m + WAYPOINT_MARGIN_M) / bisector.dot(&n1).max(0.2);
                let node = p + bisector * reach;
                if walls.clearance_m(node) >= radius_m + 0.5 * WAYPOINT_MARGIN_M
                    && arena.clearance_m(node) >= radius_m
                {
                    nodes.push(node);
                }
            }
        }
        let count = nodes.len();
        let mut sees = vec![false; count * count];
        for i in 0..count {
            for j in i + 1..count {
                let seen = obstacles.visible(nodes[i], nodes[j], radius_m);
                (sees[i * count + j], sees[j * count + i]) = (seen, seen);
            }
        }
        let (mut links, mut starts) = (Vec::new(), vec![0]);
        for i in 0..count {
            links.extend(
                (0..count)
                    .filter(|&j| sees[i * count + j])
                    .map(|j| (j, (nodes[i] - nodes[j]).norm())),
            );
            starts.push(links.len());
        }
        Self {
            nodes,
            links,
            starts,
            radius_m,
        }
    }

    pub fn is_empty(&self) -> bool {
        self.nodes.is_empty()
    }

    /// The waypoints (m).
    pub fn waypoints(&self) -> &[Vec2] {
        &self.nodes
    }

    /// Every waypoint's shortest path to `goal` over the roadmap (Dijkstra from the goal).
    pub fn route_to(&self, goal: Vec2, obstacles: &Obstacles) -> Route {
        let n = self.nodes.len();
        let mut to_goal_m: Vec<f64> = self
            .nodes
            .iter()
            .map(|&w| {
                if obstacles.visible(w, goal, self.radius_m) {
                    (w - goal).norm()
                } else {
                    f64::INFINITY
                }
            })
            .collect();
        // Waypoints settle nearest first, ties to the lower index; an entry whose length is no
        // longer the waypoint's is stale (lengths only fall) and skipped.
        let mut queue: BinaryHeap<Reverse<Settle>> = to_goal_m
            .iter()
            .enumerate()
            .filter(|(_, d)| d.is_finite())
            .map(|(i, &d)| Reverse(Settle(d, i)))
            .collect();
        let mut done = vec![false; n];
        while let Some(Reverse(Settle(d, i))) = queue.pop() {
            if done[i] || d != to_goal_m[i] {
                continue;
            }
            done[i] = true;
            for &(j, length_m) in &self.links[self.starts[i]..self.starts[i + 1]] {
                let via = to_goal_m[i] + length_m;
                if via < to_goal_m[j] {
                    to_goal_m[j] = via;
                    queue.push(Reverse(Settle(via, j)));
                }
            }
        }
        Route { to_goal_m }
    }

    /// Where a pedestrian at `p` following `route` to `goal` heads now: the goal when it can
    /// see it, else the visible waypoint with the shortest way on (ties to the lower index;
    /// candidates are tried shortest first), else the goal. `route` is planned here if it is
    /// `None` and the goal is hidden; `scratch` holds the candidates' scores between calls, so
    /// none allocates.
    pub fn heading(
        &self,
        (p, goal): (Vec2, Vec2),
        route: &mut Option<Route>,
        obstacles: &Obstacles,
        scratch: &mut Vec<f64>,
    ) -> Vec2 {
        if self.nodes.is_empty() || obstacles.visible(p, goal, self.radius_m) {
            return goal;
        }
        let route = route.get_or_insert_with(|| self.route_to(goal, obstacles));
        // Each candidate's score once (∞ for a waypoint with no way on, and for one tried and
        // hidden); then the best untried one, one at a time. A score is a sum of lengths, never
        // NaN or −0, so the first strict minimum in index order is the (score, index) minimum.
        scratch.clear();
        scratch.extend(
            self.nodes
                .iter()
                .zip(&route.to_goal_m)
                .map(|(&node, &rest)| rest + (node - p).norm()),
        );
        loop {
            let (mut best, mut best_score) = (0, f64::INFINITY);
            for (i, &score) in scratch.iter().enumerate() {
                if score < best_score {
                    (best, best_score) = (i, score);
                }
            }
            if best_score == f64::INFINITY {
                return goal;
            }
            if obstacles.visible(p, self.nodes[best], self.radius_m) {
                return self.nodes[best];
            }
            scratch[best] = f64::INFINITY;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::ScenarioConfig;
    use crate::walls::ObstacleSpec;
    use rand::{Rng, SeedableRng};

    /// The first implementation, kept as the reference the faster one must equal bit for bit:
    /// a dense matrix of links (visibility asked once per pair, lower index first), Dijkstra
    /// over every entry of a row, and a heading that scans for the best untried candidate.
    struct Dense<'a> {
        map: &'a Roadmap,
        obstacles: &'a Obstacles,
        links: Vec<f64>,
    }

    impl<'a> Dense<'a> {
        fn new(map: &'a Roadmap, obstacles: &'a Obstacles) -> Self {
            let (nodes, n) = (&map.nodes, map.nodes.len());
            let mut links = vec![f64::INFINITY; n * n];
            for i in 0..n {
                for j in i + 1..n {
                    if obstacles.visible(nodes[i], nodes[j], map.radius_m) {
                        let d = (nodes[i] - nodes[j]).norm();
                        (links[i * n + j], links[j * n + i]) = (d, d);
                    }
                }
            }
            Self {
                map,
                obstacles,
                links,
            }
        }

        fn route(&self, goal: Vec2) -> Vec<f64> {
            let (nodes, n) = (&self.map.nodes, self.map.nodes.len());
            let mut to_goal: Vec<f64> = nodes
                .iter()
                .map(
                    |&w| match self.obstacles.visible(w, goal, self.map.radius_m) {
                        true => (w - goal).norm(),
                        false => f64::INFINITY,
                    },
                )
                .collect();
            let mut queue: BinaryHeap<Reverse<Settle>> = (to_goal.iter().enumerate())
                .filter(|(_, d)| d.is_finite())
                .map(|(i, &d)| Reverse(Settle(d, i)))
                .collect();
            let mut done = vec![false; n];
            while let Some(Reverse(Settle(d, i))) = queue.pop() {
                if done[i] || d != to_goal[i] {
                    continue;
                }
                done[i] = true;
                for j in 0..n {
                    let via = to_goal[i] + self.links[i * n + j];
                    if via < to_goal[j] {
                        to_goal[j] = via;
                        queue.push(Reverse(Settle(via, j)));
                    }
                }
            }
            to_goal
        }

        fn heading(&self, p: Vec2, goal: Vec2) -> Vec2 {
            let (nodes, radius) = (&self.map.nodes, self.map.radius_m);
            if nodes.is_empty() || self.obstacles.visible(p, goal, radius) {
                return goal;
            }
            let mut candidates: Vec<Settle> = (nodes.iter().zip(self.route(goal)).enumerate())
                .filter(|(_, (_, rest))| rest.is_finite())
                .map(|(i, (&node, rest))| Settle((node - p).norm() + rest, i))
                .collect();
            while let Some((k, &Settle(_, best))) =
                candidates.iter().enumerate().min_by_key(|c| c.1)
            {
                if self.obstacles.visible(p, nodes[best], radius) {
                    return nodes[best];
                }
                candidates.swap_remove(k);
            }
            goal
        }
    }

    fn preset(name: &str) -> (ScenarioConfig, Walls, Obstacles) {
        let cfg = crate::config::preset(name);
        let walls = Walls::new(&cfg.obstacles).unwrap();
        let obstacles = Obstacles::new(&walls.rings()).unwrap();
        (cfg, walls, obstacles)
    }

    /// Among the pillars and the random polygons, routes and headings from random places to
    /// random goals are the reference's, bit for bit — with the route planned by the heading
    /// (as the world does) or beforehand.
    #[test]
    fn routes_and_headings_equal_the_dense_reference() {
        for name in ["pillars", "random-convex", "doorway"] {
            let (cfg, walls, obstacles) = preset(name);
            let map = Roadmap::new(&walls, &obstacles, &cfg.arena, cfg.ped_radius_m);
            let dense = Dense::new(&map, &obstacles);
            let reach = cfg.arena.inner_radius_m();
            let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
            let mut point = || {
                Vec2::new(
                    rng.random_range(-reach..reach),
                    rng.random_range(-reach..reach),
                )
            };
            let (mut hidden, mut scratch) = (0, Vec::new());
            for _ in 0..400 {
                let (p, goal) = (point(), point());
                let route = map.route_to(goal, &obstacles);
                assert_eq!(
                    route.to_goal_m,
                    dense.route(goal),
                    "{name}: route to {goal:?}"
                );
                let want = dense.heading(p, goal);
                let mut lazy = None;
                assert_eq!(
                    map.heading((p, goal), &mut lazy, &obstacles, &mut scratch),
                    want
                );
                assert_eq!(
                    lazy.is_some(),
                    !obstacles.visible(p, goal, cfg.ped_radius_m)
                );
                hidden += usize::from(lazy.is_some());
                let planned = map.heading((p, goal), &mut Some(route), &obstacles, &mut scratch);
                assert_eq!(planned, want, "{name}: from {p:?} to {goal:?}");
            }
            assert!(hidden > 40, "{name}: only {hidden} of 400 goals hidden");
        }
    }

    fn wall_between() -> (Walls, Obstacles) {
        // A wall 4 m long across the x axis at x = 0, 0.2 m thick.
        let spec = ObstacleSpec(vec![vec![
            [-0.1, -2.0],
            [0.1, -2.0],
            [0.1, 2.0],
            [-0.1, 2.0],
        ]]);
        let walls = Walls::new(&spec).unwrap();
        let obstacles = Obstacles::new(&walls.rings()).unwrap();
        (walls, obstacles)
    }

    /// Hand-worked: behind a wall, the way from (−3, 0) to (3, 0) goes round one of its ends;
    /// both ends are equally long, so the tie goes to the lower index, and the path length is
    /// what the geometry says.
    #[test]
    fn the_way_round_a_wall_goes_by_its_end() {
        let (walls, obstacles) = wall_between();
        let map = Roadmap::new(&walls, &obstacles, &Arena::default(), 0.3);
        assert_eq!(map.waypoints().len(), 4, "{:?}", map.waypoints());
        let (p, goal) = (Vec2::new(-3.0, 0.0), Vec2::new(3.0, 0.0));
        let route = map.route_to(goal, &obstacles);
        let head = map.heading(
            (p, goal),
            &mut Some(route.clone()),
            &obstacles,
            &mut Vec::new(),
        );
        assert!(head.x < 0.0 && head.y.abs() > 2.0, "{head:?}");
        // From the waypoint by the near end, past the far-side waypoint of the same end, to the goal.
        let i = map.waypoints().iter().position(|w| *w == head).unwrap();
        let twin = map
            .waypoints()
            .iter()
            .position(|w| w.x > 0.0 && (w.y - head.y).abs() < 1e-12)
            .unwrap();
        let want = (map.waypoints()[twin] - head).norm() + (goal - map.waypoints()[twin]).norm();
        assert!((route.to_goal_m[i] - want).abs() < 1e-9);
    }

    #[test]
    fn a_visible_goal_is_walked_to_directly_and_no_obstacles_make_no_waypoints() {
        let (walls, obstacles) = wall_between();
        let map = Roadmap::new(&walls, &obstacles, &Arena::default(), 0.3);
        let goal = Vec2::new(-3.0, 3.0);
        let route = map.route_to(goal, &obstacles);
        assert_eq!(
            map.heading(
                (Vec2::new(-3.0, -3.0), goal),
                &mut Some(route),
                &obstacles,
                &mut Vec::new()
            ),
            goal
        );
        let open = Roadmap::new(
            &Walls::default(),
            &Obstacles::none(),
            &Arena::default(),
            0.3,
        );
        assert!(open.is_empty());
    }
}
