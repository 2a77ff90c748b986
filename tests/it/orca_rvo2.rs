//! cptrl's ORCA against RVO2 itself: `tests/fixtures/rvo2_one_step.jsonl` holds random one-step
//! cases (CrowdNav parameters, dense crowds, overlapping agents, random neighbour limits) with
//! the velocities the RVO2 C++ library computed, made by `tests/rvo2/reference.py fixtures`.

use cptrl::sim::{Orca, OrcaAgent, OrcaParams, Vec2};
use serde::Deserialize;

/// RVO2 computes in f32 and so does the port, with the same operation order: the velocities agree
/// to rounding. The stated tolerance is the bound.
const TOLERANCE_MPS: f64 = 1e-4;

#[derive(Deserialize)]
struct Case {
    params: OrcaParams,
    dt_s: f64,
    agents: Vec<OrcaAgent>,
    expected: Vec<Vec2>,
}

#[test]
fn one_step_velocities_match_rvo2() {
    let text = include_str!("../fixtures/rvo2_one_step.jsonl");
    let mut orca = Orca::new();
    let mut out = Vec::new();
    let (mut cases, mut agents, mut worst) = (0, 0, 0.0f64);
    for (n, line) in text.lines().enumerate() {
        let case: Case = serde_json::from_str(line).unwrap();
        orca.new_velocities(&case.agents, &case.params, case.dt_s, &mut out);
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
    assert!(
        cases >= 200 && agents > 3000,
        "fixture too small: {cases} cases, {agents} agents"
    );
    eprintln!("{cases} cases, {agents} agents, worst |diff| {worst:e} m/s");
}
