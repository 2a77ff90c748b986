//! Acting on posted scenes: world states that the server renders as training did, each body
//! checked against the model's arena, then the same decision as act.

use std::sync::Arc;

use axum::Json;
use axum::extract::State;
use serde::Deserialize;

use super::policies::{ActResponse, decide};
use super::trace::ServerTiming;
use super::{ApiError, ApiJson, ApiPath as Path, AppState};
use cptrl_policy::ActionMode;
use cptrl_sim::walls::{ObstacleSpec, Walls};
use cptrl_sim::{Disc, ScenarioConfig, SceneState, Vec2, observe_scenes};

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SceneInput {
    /// Robot centre (m, world frame).
    robot: [f64; 2],
    goal: [f64; 2],
    /// Pedestrian centres (m).
    #[serde(default)]
    pedestrians: Vec<[f64; 2]>,
    /// Pedestrian radii (m): one for all, or one per pedestrian; default the scenario's.
    #[serde(default)]
    radii_m: Vec<f64>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ActSceneRequest {
    /// The last 1 to `frames` scene states, oldest first.
    scenes: Vec<SceneInput>,
    /// The episode's start (m): needed by arena-centred models, whose frame is fixed by the
    /// start–goal direction.
    start: Option<[f64; 2]>,
    #[serde(default)]
    mode: ActionMode,
    seed: Option<u64>,
    /// Static obstacles around the robot (solid polygons, world frame, m), drawn in place of
    /// the model's own scenario's.
    obstacles: Option<ObstacleSpec>,
}

/// A posted scene's obstacles, refused (field `obstacles`) off the ±1e6 m range, past the
/// vertex limits (`walls::MAX_TOTAL_VERTICES`: they bound the rendering work) or when a
/// polygon is not one.
fn checked_obstacles(spec: ObstacleSpec) -> Result<ObstacleSpec, ApiError> {
    if spec
        .0
        .iter()
        .flatten()
        .flatten()
        .any(|x| !(x.is_finite() && x.abs() <= 1e6))
    {
        return Err(ApiError::invalid(
            "obstacles",
            "positions must be finite metres within ±1e6",
        ));
    }
    Walls::new(&spec).map_err(|e| ApiError::invalid("obstacles", e.to_string()))?;
    Ok(spec)
}

/// Most pedestrians in one posted scene.
pub const MAX_SCENE_PEDS: usize = 256;

/// Largest pedestrian radius in a posted scene (m): a person, generously.
pub const MAX_RADIUS_M: f64 = 2.0;

/// Every body of scene `k` within its radius of `scenario`'s arena, else the field of the first
/// that is not.
fn check_inside(
    sc: &SceneInput,
    k: usize,
    scenario: &ScenarioConfig,
    radius: impl Fn(usize) -> f64,
) -> Result<(), ApiError> {
    let outside = |p: &[f64], r: f64| scenario.arena.clearance_m(Vec2::new(p[0], p[1])) < -r;
    let refuse = |field: String| {
        let arena = match scenario.arena {
            cptrl_sim::Arena::Circle { radius_m } => {
                format!("a circle of radius {radius_m} m about the origin")
            }
            cptrl_sim::Arena::Square { half_side_m } => {
                format!("a square of half side {half_side_m} m about the origin")
            }
        };
        Err(ApiError::invalid(
            format!("scenes[{k}].{field}"),
            format!("must lie inside the arena, {arena}"),
        ))
    };
    if outside(&sc.robot, scenario.robot_radius_m) {
        return refuse("robot".into());
    }
    if outside(&sc.goal, scenario.robot_radius_m) {
        return refuse("goal".into());
    }
    match (0..sc.pedestrians.len()).find(|&i| outside(&sc.pedestrians[i], radius(i))) {
        Some(i) => refuse(format!("pedestrians[{i}]")),
        None => Ok(()),
    }
}

/// The posted scenes as simulator states, each field checked: pedestrian count, radii (none,
/// one, or one per pedestrian; the scenario's where none is given), finite positions, and every
/// body inside the scenario's arena (a centre outside it by more than its radius is refused).
fn scene_states(
    scenes: &[SceneInput],
    scenario: &ScenarioConfig,
) -> Result<Vec<SceneState>, ApiError> {
    let default_radius_m = scenario.ped_radius_m;
    let mut states = Vec::with_capacity(scenes.len());
    for (k, sc) in scenes.iter().enumerate() {
        let field = |f: &str| format!("scenes[{k}].{f}");
        let n = sc.pedestrians.len();
        if n > MAX_SCENE_PEDS {
            return Err(ApiError::invalid(
                field("pedestrians"),
                format!("at most {MAX_SCENE_PEDS} pedestrians, got {n}"),
            ));
        }
        if !(sc.radii_m.is_empty() || sc.radii_m.len() == 1 || sc.radii_m.len() == n) {
            return Err(ApiError::invalid(
                field("radii_m"),
                format!(
                    "give no radius, one, or one per pedestrian ({n}), got {}",
                    sc.radii_m.len()
                ),
            ));
        }
        let finite = |p: &[f64]| p.iter().all(|x| x.is_finite() && x.abs() <= 1e6);
        if !finite(&sc.robot) || !finite(&sc.goal) || !sc.pedestrians.iter().all(|p| finite(p)) {
            return Err(ApiError::invalid(
                field("robot"),
                "positions must be finite metres within ±1e6",
            ));
        }
        if !sc
            .radii_m
            .iter()
            .all(|r| r.is_finite() && *r > 0.0 && *r <= MAX_RADIUS_M)
        {
            return Err(ApiError::invalid(
                field("radii_m"),
                format!("radii must be in (0, {MAX_RADIUS_M}] m"),
            ));
        }
        let radius = |i: usize| match sc.radii_m.len() {
            0 => default_radius_m,
            1 => sc.radii_m[0],
            _ => sc.radii_m[i],
        };
        check_inside(sc, k, scenario, radius)?;
        states.push(SceneState {
            robot: Vec2::new(sc.robot[0], sc.robot[1]),
            goal: Vec2::new(sc.goal[0], sc.goal[1]),
            peds: sc
                .pedestrians
                .iter()
                .enumerate()
                .map(|(i, p)| Disc {
                    centre: Vec2::new(p[0], p[1]),
                    radius_m: radius(i),
                })
                .collect(),
        });
    }
    Ok(states)
}

pub async fn act_scene(
    State(s): State<Arc<AppState>>,
    Path(id): Path<String>,
    ApiJson(req): ApiJson<ActSceneRequest>,
) -> Result<(ServerTiming, Json<ActResponse>), ApiError> {
    let id = s.library.resolve(&id).await?;
    let policy = s.library.get(&id).await?;
    let scenario = &policy.file.scenario();
    let frames = policy.file.frames();
    if req.scenes.is_empty() || req.scenes.len() > frames {
        return Err(ApiError::invalid(
            "scenes",
            format!(
                "give 1 to {frames} scenes (the model stacks {frames} frames), got {}",
                req.scenes.len()
            ),
        ));
    }
    let states = scene_states(&req.scenes, scenario)?;
    let start = req.start.map(|p| Vec2::new(p[0], p[1]));
    if start.is_some_and(|p| {
        !(p.x.is_finite() && p.y.is_finite() && p.x.abs() <= 1e6 && p.y.abs() <= 1e6)
    }) {
        return Err(ApiError::invalid(
            "start",
            "positions must be finite metres within ±1e6",
        ));
    }
    let mut scenario = policy.file.scenario().clone();
    if let Some(spec) = req.obstacles {
        scenario.obstacles = checked_obstacles(spec)?;
    }
    let started = std::time::Instant::now();
    let (obs, frame) = s
        .compute
        .run(move || {
            let mut obs = vec![0.0f32; scenario.observation.len()];
            observe_scenes(&scenario, start, &states, &mut obs).map(|frame| (obs, frame))
        })
        .await?
        .map_err(|e| ApiError::invalid("start", e.to_string()))?;
    let render = started.elapsed();
    let (timing, response) = decide(&s, policy, obs, 1, req.mode, req.seed, move |v| {
        frame.dir_to_world(v)
    })
    .await?;
    Ok((
        ServerTiming::default()
            .with("render", render)
            .extend(timing),
        Json(response),
    ))
}
