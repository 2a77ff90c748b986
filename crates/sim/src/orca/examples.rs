//! RVO2's own examples (`examples/Circle.cc`, `examples/Blocks.cc`) in their `f32` arithmetic:
//! every operation is the C++'s, in its order, so a whole run equals RVO2's bit for bit
//! (`tests/it/orca_rvo2.rs` against `tests/rvo2/reference.py`, which drives RVO2 itself).

use super::{Obstacles, Orca, OrcaAgent, OrcaParams, V, abs_sq, div};
use crate::geom::Vec2;

/// SplitMix64 (Steele, Lea and Flood 2014): the Blocks example's perturbations. RVO2's example
/// draws them from `std::rand` seeded by the clock, so no two runs agree; a generator this
/// small is drawn identically by the Python reference.
#[derive(Clone, Debug)]
struct SplitMix64(u64);

impl SplitMix64 {
    fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    /// A value in [0, 1) with 24 random bits: exact in `f32`.
    fn unit(&mut self) -> f32 {
        (self.next_u64() >> 40) as f32 * (1.0 / 16_777_216.0)
    }
}

const TWO_PI: f32 = std::f32::consts::TAU;

/// One of RVO2's examples: agents walking to goals among optional obstacles, their preferred
/// velocity toward the goal normalised when more than 1 m away, moved by `velocity · dt`.
#[derive(Debug)]
pub struct Rvo2Example {
    params: OrcaParams,
    dt_s: f32,
    radius_m: f32,
    max_speed_mps: f32,
    /// An agent has arrived within this distance of its goal (m).
    arrived_within_m: f32,
    positions: Vec<V>,
    velocities: Vec<V>,
    goals: Vec<V>,
    obstacles: Obstacles,
    perturbation: Option<SplitMix64>,
    orca: Orca,
    agents: Vec<OrcaAgent>,
    new_velocities: Vec<Vec2>,
}

impl Rvo2Example {
    fn with(
        params: OrcaParams,
        (radius_m, max_speed_mps, arrived_within_m): (f32, f32, f32),
        starts_goals: Vec<(V, V)>,
        obstacles: Obstacles,
        perturbation: Option<SplitMix64>,
    ) -> Self {
        let n = starts_goals.len();
        Self {
            params,
            dt_s: 0.25,
            radius_m,
            max_speed_mps,
            arrived_within_m,
            positions: starts_goals.iter().map(|(p, _)| *p).collect(),
            velocities: vec![V::zeros(); n],
            goals: starts_goals.iter().map(|(_, g)| *g).collect(),
            obstacles,
            perturbation,
            orca: Orca::new(),
            agents: Vec::with_capacity(n),
            new_velocities: Vec::with_capacity(n),
        }
    }

    /// The Circle example: `n` agents evenly spaced on a circle of `circle_radius_m` walk to the
    /// antipodal point (neighbour distance 15 m, 10 neighbours, horizons 10 s, radius 1.5 m,
    /// max speed 2 m/s, step 0.25 s). Agent `i` starts at `r · (cos θ, sin θ)` with
    /// `θ = i · 2π · (1/n)` in `f32` (the example's `0.004F` is `1/250`); arrived within 1.5 m.
    pub fn circle(n: usize, circle_radius_m: f64) -> Self {
        let params = OrcaParams {
            neighbor_dist_m: 15.0,
            max_neighbors: 10,
            time_horizon_s: 10.0,
            time_horizon_obst_s: 10.0,
            radius_margin_m: 0.0,
        };
        let (r, step) = (circle_radius_m as f32, 1.0 / n as f32);
        let starts = (0..n).map(|i| {
            let a = i as f32 * TWO_PI * step;
            let p = V::new(r * a.cos(), r * a.sin());
            (p, -p)
        });
        Self::with(
            params,
            (1.5, 2.0, 1.5),
            starts.collect(),
            Obstacles::none(),
            None,
        )
    }

    /// The Blocks example: four groups of 25 agents cross between four square blocks to the
    /// opposite corner (neighbour distance 15 m, 10 neighbours, horizons 5 s, radius 2 m, max
    /// speed 2 m/s); arrived within 20 m. As in RVO2, each preferred velocity is perturbed by
    /// up to 1e-4 m/s in a random direction to break symmetry — drawn here from `seed`.
    pub fn blocks(seed: u64) -> Self {
        let params = OrcaParams {
            neighbor_dist_m: 15.0,
            max_neighbors: 10,
            time_horizon_s: 5.0,
            time_horizon_obst_s: 5.0,
            radius_margin_m: 0.0,
        };
        let mut starts = Vec::with_capacity(100);
        for i in 0..5 {
            for j in 0..5 {
                let (a, b) = (55.0 + i as f32 * 10.0, 55.0 + j as f32 * 10.0);
                starts.push((V::new(a, b), V::new(-75.0, -75.0)));
                starts.push((V::new(-a, b), V::new(75.0, -75.0)));
                starts.push((V::new(a, -b), V::new(-75.0, 75.0)));
                starts.push((V::new(-a, -b), V::new(75.0, 75.0)));
            }
        }
        let square = |corners: [(f64, f64); 4]| corners.map(|(x, y)| Vec2::new(x, y)).to_vec();
        let blocks = [
            square([(-10.0, 40.0), (-40.0, 40.0), (-40.0, 10.0), (-10.0, 10.0)]),
            square([(10.0, 40.0), (10.0, 10.0), (40.0, 10.0), (40.0, 40.0)]),
            square([(10.0, -40.0), (40.0, -40.0), (40.0, -10.0), (10.0, -10.0)]),
            square([
                (-10.0, -40.0),
                (-10.0, -10.0),
                (-40.0, -10.0),
                (-40.0, -40.0),
            ]),
        ];
        let obstacles = Obstacles::new(&blocks).expect("the Blocks example's squares are valid");
        Self::with(
            params,
            (2.0, 2.0, 20.0),
            starts,
            obstacles,
            Some(SplitMix64(seed)),
        )
    }

    /// The step length (s).
    pub fn dt_s(&self) -> f64 {
        f64::from(self.dt_s)
    }

    /// The static obstacles.
    pub fn obstacles(&self) -> &Obstacles {
        &self.obstacles
    }

    /// Every agent's position (m), exactly (the `f32` values widened).
    pub fn positions(&self) -> impl Iterator<Item = Vec2> + '_ {
        self.positions
            .iter()
            .map(|p| Vec2::new(f64::from(p.x), f64::from(p.y)))
    }

    /// Whether every agent is within `arrived_within_m` of its goal (the examples' stopping rule).
    pub fn all_arrived(&self) -> bool {
        let r_sq = self.arrived_within_m * self.arrived_within_m;
        self.positions
            .iter()
            .zip(&self.goals)
            .all(|(p, g)| abs_sq(p - g) <= r_sq)
    }

    /// RVO2's preferred velocity for agent `i`, perturbed where the example perturbs it.
    fn preferred(&mut self, i: usize) -> V {
        let to_goal = self.goals[i] - self.positions[i];
        let pref = if abs_sq(to_goal) > 1.0 {
            div(to_goal, abs_sq(to_goal).sqrt())
        } else {
            to_goal
        };
        match &mut self.perturbation {
            None => pref,
            Some(rng) => {
                let angle = rng.unit() * TWO_PI;
                let dist = rng.unit() * 0.0001;
                pref + dist * V::new(angle.cos(), angle.sin())
            }
        }
    }

    /// One iteration of the example: preferred velocities, then `doStep` (ORCA, then move).
    pub fn step(&mut self) {
        let widen = |v: V| Vec2::new(f64::from(v.x), f64::from(v.y));
        self.agents.clear();
        for i in 0..self.positions.len() {
            let pref = self.preferred(i);
            self.agents.push(OrcaAgent {
                position: widen(self.positions[i]),
                velocity: widen(self.velocities[i]),
                pref_velocity: widen(pref),
                radius_m: f64::from(self.radius_m),
                max_speed_mps: f64::from(self.max_speed_mps),
            });
        }
        self.orca.new_velocities(
            &self.agents,
            &self.obstacles,
            &self.params,
            f64::from(self.dt_s),
            &mut self.new_velocities,
        );
        for ((p, v), new) in self
            .positions
            .iter_mut()
            .zip(&mut self.velocities)
            .zip(&self.new_velocities)
        {
            *v = V::new(new.x as f32, new.y as f32);
            *p += *v * self.dt_s;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// SplitMix64's published first outputs for seed 0 (the reference implementation's).
    #[test]
    fn splitmix64_gives_the_reference_sequence() {
        let mut g = SplitMix64(0);
        assert_eq!(g.next_u64(), 0xE220_A839_7B1D_CDAF);
        assert_eq!(g.next_u64(), 0x6E78_9E6A_A1B9_65F4);
        assert_eq!(g.next_u64(), 0x06C4_5D18_8009_454F);
    }

    /// With 10 neighbours a dense crossing squeezes agents (radii sum 3 m) but keeps them apart;
    /// the step-by-step equality with RVO2 is `tests/it/orca_rvo2.rs`'s.
    #[test]
    fn the_circle_example_completes_without_collapsing() {
        let mut ex = Rvo2Example::circle(100, 60.0);
        let (mut steps, mut closest) = (0, f64::INFINITY);
        while !ex.all_arrived() {
            ex.step();
            steps += 1;
            assert!(steps < 3_000, "agents did not all arrive");
            let p: Vec<Vec2> = ex.positions().collect();
            for i in 0..p.len() {
                for j in i + 1..p.len() {
                    closest = closest.min((p[i] - p[j]).norm());
                }
            }
        }
        assert!(closest > 2.2, "closest pair {closest} m");
        // The straight walk of 120 m at 2 m/s alone takes 240 steps.
        assert!(steps > 240, "{steps} steps");
    }

    /// The blocks stay empty: no agent's centre ever enters one, and all arrive.
    #[test]
    fn the_blocks_example_keeps_agents_out_of_the_blocks() {
        let mut ex = Rvo2Example::blocks(7);
        let mut steps = 0;
        while !ex.all_arrived() {
            ex.step();
            steps += 1;
            assert!(steps < 5_000, "agents did not all arrive");
            for p in ex.positions() {
                let inside = |c: f64| (10.0..=40.0).contains(&c.abs());
                assert!(
                    !(inside(p.x) && inside(p.y)),
                    "step {steps}: an agent at {p:?} is inside a block"
                );
            }
        }
    }
}
