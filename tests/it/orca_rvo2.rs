//! cptrl's ORCA against RVO2 itself: `tests/fixtures/rvo2_one_step.jsonl` holds random one-step
//! cases (CrowdNav parameters, dense crowds, overlapping agents, random neighbour limits) with
//! the velocities the RVO2 C++ library computed, made by `tests/rvo2/reference.py fixtures`;
//! `rvo2_obstacles_one_step.jsonl` the same among static obstacles (`fixtures --obstacles`);
//! `rvo2_examples.json` a hash of every step of whole runs of RVO2's examples.

use cptrl::sim::{Obstacles, Orca, OrcaAgent, OrcaParams, Rvo2Example, Vec2};
use serde::Deserialize;

/// RVO2 computes in f32 and so does the port, with the same operation order: the velocities agree
/// to rounding, well inside this bound.
const TOLERANCE_MPS: f64 = 1e-4;

#[derive(Deserialize)]
struct Case {
    params: OrcaParams,
    dt_s: f64,
    agents: Vec<OrcaAgent>,
    #[serde(default)]
    obstacles: Vec<Vec<Vec2>>,
    expected: Vec<Vec2>,
}

#[test]
fn one_step_velocities_match_rvo2() {
    let (cases, agents) = replay(include_str!("../fixtures/rvo2_one_step.jsonl"));
    assert!(
        cases >= 200 && agents > 3000,
        "fixture too small: {cases} cases, {agents} agents"
    );
}

/// Convex and star-shaped polygons, segments and rooms (clockwise rings): the obstacle
/// half-planes, the obstacle partition's splits and linear program 3's hard obstacle lines.
#[test]
fn one_step_velocities_among_obstacles_match_rvo2() {
    let (cases, agents) = replay(include_str!("../fixtures/rvo2_obstacles_one_step.jsonl"));
    assert!(
        cases >= 200 && agents > 3000,
        "fixture too small: {cases} cases, {agents} agents"
    );
}

/// Replays every case of a fixture, each as a fresh scene; (cases, agents) checked.
fn replay(text: &str) -> (usize, usize) {
    let mut orca = Orca::new();
    let mut out = Vec::new();
    let (mut cases, mut agents, mut worst) = (0, 0, 0.0f64);
    for (n, line) in text.lines().enumerate() {
        let case: Case = serde_json::from_str(line).unwrap();
        let obstacles = Obstacles::new(&case.obstacles).unwrap();
        orca.reset();
        orca.new_velocities(&case.agents, &obstacles, &case.params, case.dt_s, &mut out);
        for (i, (got, want)) in out.iter().zip(&case.expected).enumerate() {
            let err = (got - want).norm();
            assert!(
                err <= TOLERANCE_MPS,
                "case {n} agent {i}: cptrl {got:?} vs RVO2 {want:?}"
            );
            worst = worst.max(err);
        }
        cases += 1;
        agents += case.agents.len();
    }
    eprintln!("{cases} cases, {agents} agents, worst |diff| {worst:e} m/s");
    (cases, agents)
}

#[derive(Deserialize)]
struct ExampleRun {
    example: String,
    #[serde(default)]
    agents: usize,
    #[serde(default)]
    radius_m: f64,
    #[serde(default)]
    seed: u64,
    steps: usize,
    step_hashes: Vec<String>,
}

#[derive(Deserialize)]
struct ExamplesFixture {
    runs: Vec<ExampleRun>,
}

/// FNV-1a (64-bit) over the little-endian `f32` bits of every agent's x, y — the hash
/// `tests/rvo2/reference.py examples-fixture` records after each of RVO2's steps.
fn positions_hash(positions: impl Iterator<Item = Vec2>) -> String {
    let mut h: u64 = 0xCBF2_9CE4_8422_2325;
    for p in positions {
        let (x, y) = (p.x as f32, p.y as f32);
        assert!(
            f64::from(x) == p.x && f64::from(y) == p.y,
            "not an f32 position: {p:?}"
        );
        for byte in x.to_le_bytes().into_iter().chain(y.to_le_bytes()) {
            h = (h ^ u64::from(byte)).wrapping_mul(0x0100_0000_01B3);
        }
    }
    format!("{h:016x}")
}

/// Whole runs of RVO2's examples — the Circle with 100 agents on 60 m and 250 on 200 m (1,980
/// and 3,547 steps in RVO2), and Blocks (100 agents among four square obstacles, 3,320 steps
/// for seed 0): every step's positions equal RVO2's bit for bit, and each run ends at the same
/// step. A symmetric circle is full of neighbours at exactly equal distances, so this holds
/// only because the k-d tree keeps the agent order across steps as RVO2's does.
#[test]
fn example_runs_equal_rvo2_at_every_step() {
    let fixture: ExamplesFixture =
        serde_json::from_str(include_str!("../fixtures/rvo2_examples.json")).unwrap();
    assert_eq!(fixture.runs.len(), 3);
    for run in &fixture.runs {
        assert_eq!(run.step_hashes.len(), run.steps);
        let (mut ex, name) = match run.example.as_str() {
            "circle" => (
                Rvo2Example::circle(run.agents, run.radius_m),
                format!("circle of {}", run.agents),
            ),
            "blocks" => (
                Rvo2Example::blocks(run.seed),
                format!("blocks, seed {}", run.seed),
            ),
            other => panic!("unknown example {other:?}"),
        };
        for (k, want) in run.step_hashes.iter().enumerate() {
            assert!(
                !ex.all_arrived(),
                "{name}: arrived after {k} steps, RVO2 after {}",
                run.steps
            );
            ex.step();
            let got = positions_hash(ex.positions());
            assert_eq!(&got, want, "{name}: step {} differs from RVO2", k + 1);
        }
        assert!(ex.all_arrived(), "{name}: not arrived when RVO2 was");
    }
}

#[derive(Deserialize)]
struct VisibilityQuery {
    from: Vec2,
    to: Vec2,
    radius_m: f64,
    visible: bool,
}

#[derive(Deserialize)]
struct VisibilityScene {
    obstacles: Vec<Vec<Vec2>>,
    queries: Vec<VisibilityQuery>,
}

/// RVO2's `queryVisibility` (what the pedestrians' roadmap routes by) on random scenes of
/// polygons and segments: the same answer for every one of 4,000 segments.
#[test]
fn visibility_matches_rvo2() {
    let text = include_str!("../fixtures/rvo2_visibility.jsonl");
    let (mut queries, mut visible) = (0, 0);
    for (n, line) in text.lines().enumerate() {
        let scene: VisibilityScene = serde_json::from_str(line).unwrap();
        let obstacles = Obstacles::new(&scene.obstacles).unwrap();
        for (k, q) in scene.queries.iter().enumerate() {
            let got = obstacles.visible(q.from, q.to, q.radius_m);
            assert_eq!(got, q.visible, "scene {n} query {k}");
            queries += 1;
            visible += usize::from(got);
        }
    }
    assert_eq!(queries, 4000);
    assert!(
        (1000..3500).contains(&visible),
        "{visible} visible: both answers are tested"
    );
}
