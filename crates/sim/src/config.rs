//! The scenario: every constant of the paper's modified CrowdSim as a documented, validated,
//! serde-(de)serialisable field. `ScenarioConfig::default()` is the paper's set-up (§5.1).

use std::fmt;
use std::str::FromStr;

use serde::{Deserialize, Serialize};

use super::SimError;
use super::geom::{Arena, Vec2};
use super::orca::OrcaParams;
use super::walls::{ObstacleSpec, Walls};

mod validate;

/// How many pedestrians an episode has: fixed, or drawn uniformly (inclusive) from a range by the
/// episode's seed — the paper trains with 10 and tests out of distribution with 11–15.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(untagged)]
pub enum PedCount {
    Fixed(u32),
    Range { min: u32, max: u32 },
}

/// Read from `10`, `{"min": 11, "max": 15}` or `"11-15"`; anything else is refused with the
/// accepted forms named (an untagged enum could only say that no variant matched).
impl<'de> Deserialize<'de> for PedCount {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        use serde::de::{Error, MapAccess, Visitor};
        const FORMS: &str =
            "a pedestrian count such as 10, a range {\"min\": 11, \"max\": 15}, or \"11-15\"";
        struct V;
        impl<'de> Visitor<'de> for V {
            type Value = PedCount;
            fn expecting(&self, f: &mut fmt::Formatter) -> fmt::Result {
                f.write_str(FORMS)
            }
            fn visit_u64<E: Error>(self, v: u64) -> Result<PedCount, E> {
                u32::try_from(v)
                    .map(PedCount::Fixed)
                    .map_err(|_| E::custom(format!("{v} pedestrians: expected {FORMS}")))
            }
            fn visit_i64<E: Error>(self, v: i64) -> Result<PedCount, E> {
                u64::try_from(v)
                    .map_err(|_| E::custom(format!("{v} pedestrians: expected {FORMS}")))
                    .and_then(|v| self.visit_u64(v))
            }
            fn visit_str<E: Error>(self, v: &str) -> Result<PedCount, E> {
                v.parse()
                    .map_err(|_| E::custom(format!("{v:?}: expected {FORMS}")))
            }
            fn visit_map<A: MapAccess<'de>>(self, mut map: A) -> Result<PedCount, A::Error> {
                let (mut min, mut max) = (None, None);
                while let Some(key) = map.next_key::<String>()? {
                    match key.as_str() {
                        "min" if min.is_none() => min = Some(map.next_value::<u32>()?),
                        "max" if max.is_none() => max = Some(map.next_value::<u32>()?),
                        other => {
                            return Err(A::Error::custom(format!(
                                "{other:?} in a pedestrian range: expected {FORMS}"
                            )));
                        }
                    }
                }
                match (min, max) {
                    (Some(min), Some(max)) if min <= max => Ok(PedCount::Range { min, max }),
                    (Some(min), Some(max)) => Err(A::Error::custom(format!(
                        "the range's min ({min}) is above its max ({max})"
                    ))),
                    _ => Err(A::Error::custom(format!(
                        "a range needs both min and max: expected {FORMS}"
                    ))),
                }
            }
        }
        d.deserialize_any(V)
    }
}

impl Default for PedCount {
    fn default() -> Self {
        PedCount::Fixed(10)
    }
}

impl PedCount {
    pub fn bounds(&self) -> (u32, u32) {
        match *self {
            PedCount::Fixed(n) => (n, n),
            PedCount::Range { min, max } => (min, max),
        }
    }
}

impl FromStr for PedCount {
    type Err = SimError;

    /// Parses `10` or `11-15`.
    fn from_str(s: &str) -> Result<Self, SimError> {
        let bad = || {
            SimError::Config(format!(
                "pedestrian count {s:?}: expected N or A-B with A <= B"
            ))
        };
        match s.split_once('-') {
            None => s.trim().parse().map(PedCount::Fixed).map_err(|_| bad()),
            Some((a, b)) => {
                let (min, max) = (
                    a.trim().parse().map_err(|_| bad())?,
                    b.trim().parse().map_err(|_| bad())?,
                );
                if min > max {
                    return Err(bad());
                }
                Ok(if min == max {
                    PedCount::Fixed(min)
                } else {
                    PedCount::Range { min, max }
                })
            }
        }
    }
}

impl fmt::Display for PedCount {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match *self {
            PedCount::Fixed(n) => write!(f, "{n}"),
            PedCount::Range { min, max } => write!(f, "{min}-{max}"),
        }
    }
}

/// The robot's discrete action set: stand still, or one of `speeds_mps` at one of `headings`
/// evenly spaced directions in `[0, 2π)`, measured counter-clockwise from the observation frame's
/// +x axis (so heading index `headings/4` points up, toward the goal in the default frame).
/// Action 0 is "stand still"; action `1 + h·speeds + s` is heading `h` at speed `s`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ActionSet {
    /// Paper: 0.25, 0.5, 0.75, 1.0 m/s.
    pub speeds_mps: Vec<f64>,
    /// Paper: 8.
    pub headings: usize,
}

impl Default for ActionSet {
    fn default() -> Self {
        Self {
            speeds_mps: vec![0.25, 0.5, 0.75, 1.0],
            headings: 8,
        }
    }
}

impl ActionSet {
    /// Number of actions: 1 (stand still) + headings × speeds.
    pub fn len(&self) -> usize {
        1 + self.headings * self.speeds_mps.len()
    }

    /// Never true: "stand still" is always an action.
    pub fn is_empty(&self) -> bool {
        false
    }

    /// The velocity (m/s) of `action` in the observation frame, or `None` when out of range.
    pub fn velocity_mps(&self, action: usize) -> Option<super::Vec2> {
        if action >= self.len() {
            return None;
        }
        if action == 0 {
            return Some(super::Vec2::zeros());
        }
        let (heading, speed) = (
            (action - 1) / self.speeds_mps.len(),
            (action - 1) % self.speeds_mps.len(),
        );
        let theta = std::f64::consts::TAU * heading as f64 / self.headings as f64;
        Some(self.speeds_mps[speed] * super::Vec2::new(theta.cos(), theta.sin()))
    }
}

/// Where the observation window sits and how it turns.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum FrameMode {
    /// Centred on the arena, rotated once per episode so the start is at the bottom and the goal
    /// at the top. With the default 12 m window the whole arena is always in view.
    ArenaCentred,
    /// Centred on the robot and rotated every step so the direction to the goal points up.
    RobotCentred,
}

/// Grey levels in [0, 1] of what the observation shows. Drawn in this order (later on top):
/// free floor, outside the walls, goal, pedestrians, robot.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Intensities {
    pub free: f32,
    pub outside: f32,
    pub goal: f32,
    pub pedestrian: f32,
    pub robot: f32,
}

impl Default for Intensities {
    fn default() -> Self {
        Self {
            free: 0.0,
            outside: 0.25,
            goal: 0.5,
            pedestrian: 1.0,
            robot: 0.75,
        }
    }
}

/// The pixel observation: `frames` stacked grayscale images of `width_px × height_px`.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ObservationConfig {
    /// Paper: 126 (50 % larger than Atari's 84, "to ensure proper representation of agent and goal edges").
    pub width_px: usize,
    pub height_px: usize,
    /// Stacked frames, oldest first (paper: 4). At reset the first frame is repeated.
    pub frames: usize,
    /// Width of the window in metres; pixels are square, so the height is
    /// `window_m · height_px / width_px`. Default 12 m: the 6 m-radius arena exactly.
    pub window_m: f64,
    pub frame: FrameMode,
    pub intensities: Intensities,
}

impl Default for ObservationConfig {
    fn default() -> Self {
        Self {
            width_px: 126,
            height_px: 126,
            frames: 4,
            window_m: 12.0,
            frame: FrameMode::ArenaCentred,
            intensities: Intensities::default(),
        }
    }
}

impl ObservationConfig {
    /// Floats in one observation, `frames · height · width`.
    pub fn len(&self) -> usize {
        self.frames * self.height_px * self.width_px
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

/// Where the robot starts each episode and where its goal is.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum RobotRoute {
    /// The paper's: start and goal opposite each other on the circle of
    /// `start_goal_radius_m`, at a uniform random angle.
    #[default]
    Circle,
    /// The start uniform on the segment `from_m`–`to_m`, the goal at the start plus `across_m`,
    /// so every run is `|across_m|` long: from one end of a corridor to the other, or from one
    /// room through a doorway into the next.
    Across {
        from_m: [f64; 2],
        to_m: [f64; 2],
        across_m: [f64; 2],
    },
}

impl RobotRoute {
    pub fn is_circle(&self) -> bool {
        *self == RobotRoute::Circle
    }

    /// The start–goal distance (m) of every episode.
    fn length_m(&self, start_goal_radius_m: f64) -> f64 {
        match self {
            RobotRoute::Circle => 2.0 * start_goal_radius_m,
            RobotRoute::Across { across_m, .. } => Vec2::from(*across_m).norm(),
        }
    }

    /// The segments every start and every goal lie on (`None` for the circle).
    pub fn segments(&self) -> Option<[(Vec2, Vec2); 2]> {
        match self {
            RobotRoute::Circle => None,
            RobotRoute::Across {
                from_m,
                to_m,
                across_m,
            } => {
                let (a, b, d) = (
                    Vec2::from(*from_m),
                    Vec2::from(*to_m),
                    Vec2::from(*across_m),
                );
                Some([(a, b), (a + d, b + d)])
            }
        }
    }
}

/// A CrowdSim scenario. Defaults are the paper's (§5.1) or, where it is silent, CrowdNav's.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ScenarioConfig {
    pub arena: Arena,
    /// Robot disc radius (m). CrowdNav: 0.3.
    pub robot_radius_m: f64,
    /// Start and goal lie opposite each other on this circle (m), at a uniform random angle:
    /// 5 m gives the paper's start–goal distance of 10 m (with the circle route).
    pub start_goal_radius_m: f64,
    /// The robot's route: the paper's circle, or across the scene between two segments (then
    /// `start_goal_radius_m` plays no part); the circle is left out of the JSON.
    #[serde(skip_serializing_if = "RobotRoute::is_circle")]
    pub route: RobotRoute,
    /// The goal is reached when the robot's centre comes this close (m). CrowdNav: the robot radius.
    pub goal_tolerance_m: f64,
    pub peds: PedCount,
    /// Pedestrian disc radius (m). CrowdNav: 0.3.
    pub ped_radius_m: f64,
    /// Preferred (and ORCA's maximum) pedestrian speed (m/s). Paper: 1.0.
    pub ped_pref_speed_mps: f64,
    /// A pedestrian within this distance of its goal gets a new one (m). CrowdNav: its radius.
    pub ped_goal_tolerance_m: f64,
    /// Minimum free gap between a spawned pedestrian and the robot's start disc (m): 1 m keeps the
    /// first second of every episode collision-free whatever the policy does.
    pub spawn_gap_robot_m: f64,
    /// Minimum free gap between spawned pedestrians (m), so ORCA starts from a valid state.
    pub spawn_gap_ped_m: f64,
    pub orca: OrcaParams,
    /// Simulation step (s). CrowdNav: 0.25.
    pub dt_s: f64,
    /// Episode time limit (s). CrowdNav: 25.
    pub time_limit_s: f64,
    /// Time penalty per second of episode (paper eq. 3 reads it per step; per second reproduces the
    /// arithmetic of its Tables 1–2: reward ≈ 0.1·progress − 0.02·time).
    pub c_time_per_s: f64,
    /// Progress reward per metre toward the goal: 0.1 makes a full 10 m run worth 1.0.
    pub c_progress_per_m: f64,
    pub actions: ActionSet,
    pub observation: ObservationConfig,
    /// Solid polygonal obstacles inside the arena (`[[x, y], ...]` per polygon, m, any
    /// orientation): pedestrians avoid them with RVO2's obstacle ORCA, spawn and pick goals
    /// clear of them, and a robot that touches one has collided. None in the paper's arena
    /// (and then left out of the JSON, so the paper's scenario reads as it always has).
    #[serde(skip_serializing_if = "ObstacleSpec::is_empty")]
    pub obstacles: ObstacleSpec,
}

impl Default for ScenarioConfig {
    fn default() -> Self {
        Self {
            arena: Arena::default(),
            robot_radius_m: 0.3,
            start_goal_radius_m: 5.0,
            route: RobotRoute::Circle,
            goal_tolerance_m: 0.3,
            peds: PedCount::default(),
            ped_radius_m: 0.3,
            ped_pref_speed_mps: 1.0,
            ped_goal_tolerance_m: 0.3,
            spawn_gap_robot_m: 1.0,
            spawn_gap_ped_m: 0.1,
            orca: OrcaParams::default(),
            dt_s: 0.25,
            time_limit_s: 25.0,
            c_time_per_s: 0.02,
            c_progress_per_m: 0.1,
            actions: ActionSet::default(),
            observation: ObservationConfig::default(),
            obstacles: ObstacleSpec::default(),
        }
    }
}

/// Upper bounds that keep a hostile config from exhausting memory or time.
const MAX_PEDS: u32 = 1_000;
const MAX_OBS_SIDE_PX: usize = 1024;
const MAX_FRAMES: usize = 16;
const MAX_STEPS: f64 = 100_000.0;
/// The largest arena radius or half side (m): every coordinate of a valid scenario lies within
/// ±1e6 m, as the API's schema says.
const MAX_ARENA_M: f64 = 1e6;

impl ScenarioConfig {
    /// This scenario in another scene: the arena, route and obstacles given (`None` and no
    /// obstacles keep this one's), everything else as it is.
    pub fn in_scene(
        &self,
        arena: Option<Arena>,
        route: Option<&RobotRoute>,
        obstacles: &ObstacleSpec,
    ) -> ScenarioConfig {
        let mut s = self.clone();
        if let Some(arena) = arena {
            s.arena = arena;
        }
        if let Some(route) = route {
            s.route = route.clone();
        }
        if !obstacles.is_empty() {
            s.obstacles = obstacles.clone();
        }
        s
    }

    /// The start–goal distance (m): the progress of a finished run.
    pub fn full_progress_m(&self) -> f64 {
        self.route.length_m(self.start_goal_radius_m)
    }

    /// The most pedestrians random placement seats reliably: their exclusion discs (diameter
    /// `2·ped_radius_m + spawn_gap_ped_m`) may cover at most 30 % of the region their centres
    /// are drawn from — about half of random sequential adsorption's jamming limit (54.7 %), so
    /// the spawn's 10,000 attempts per pedestrian practically never run out. More is refused
    /// when the scenario is validated, not found out mid-run.
    pub fn max_placeable_peds(&self) -> u32 {
        let d = 2.0 * self.ped_radius_m + self.spawn_gap_ped_m;
        let reach = self.arena.inner_radius_m() - self.ped_radius_m + d / 2.0;
        let region = match self.arena {
            super::geom::Arena::Circle { .. } => std::f64::consts::PI * reach * reach,
            super::geom::Arena::Square { .. } => 4.0 * reach * reach,
        };
        // Obstacles take their area out of the region (an upper bound on what they cover).
        let covered: f64 = Walls::new(&self.obstacles)
            .map(|w| w.polygons().iter().map(|p| p.area_m2()).sum())
            .unwrap_or(0.0);
        let region = region - covered;
        let per_ped = std::f64::consts::PI * (d / 2.0) * (d / 2.0);
        if !(region.is_finite() && per_ped > 0.0) {
            return 0;
        }
        (0.3 * region / per_ped).floor().min(f64::from(MAX_PEDS)) as u32
    }

    /// Number of discrete actions: 1 (stand still) + headings × speeds. Paper: 33.
    pub fn num_actions(&self) -> usize {
        self.actions.len()
    }

    /// The steps of a full-length episode: `ceil(time_limit / dt)`.
    pub fn max_steps(&self) -> u32 {
        (self.time_limit_s / self.dt_s - 1e-9).ceil() as u32
    }
}

/// The shipped scenario preset `configs/scenarios/{name}.json`, for unit tests.
#[cfg(test)]
pub(crate) fn preset(name: &str) -> ScenarioConfig {
    let path = format!(
        "{}/../../configs/scenarios/{name}.json",
        env!("CARGO_MANIFEST_DIR")
    );
    serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap()
}

#[cfg(test)]
mod tests {
    use super::*;

    /// By hand for the default arena: exclusion discs of diameter d = 2·0.3 + 0.1 = 0.7 m,
    /// centres drawn within 6 − 0.3 m, region radius 5.7 + 0.35 = 6.05 m, so
    /// ⌊0.3 · 6.05² / 0.35²⌋ = ⌊89.64⌋ = 89; one more is refused.
    #[test]
    fn the_default_arena_seats_89_pedestrians() {
        let mut c = ScenarioConfig::default();
        assert_eq!(c.max_placeable_peds(), 89);
        c.peds = PedCount::Fixed(89);
        c.validate().unwrap();
        c.peds = PedCount::Range { min: 11, max: 90 };
        assert!(c.validate().unwrap_err().to_string().contains("at most 89"));
    }

    #[test]
    fn defaults_are_the_papers_and_valid() {
        let c = ScenarioConfig::default();
        c.validate().unwrap();
        assert_eq!(c.num_actions(), 33);
        assert_eq!(c.max_steps(), 100);
        assert_eq!(2.0 * c.start_goal_radius_m, 10.0);
    }

    #[test]
    fn ped_counts_parse_and_print() {
        assert_eq!("10".parse::<PedCount>().unwrap(), PedCount::Fixed(10));
        assert_eq!(
            "11-15".parse::<PedCount>().unwrap(),
            PedCount::Range { min: 11, max: 15 }
        );
        assert_eq!("7-7".parse::<PedCount>().unwrap(), PedCount::Fixed(7));
        assert!("15-11".parse::<PedCount>().is_err());
        assert!("x".parse::<PedCount>().is_err());
        assert_eq!(PedCount::Range { min: 11, max: 15 }.to_string(), "11-15");
    }

    #[test]
    fn config_round_trips_through_json_and_fills_defaults() {
        let c: ScenarioConfig = serde_json::from_str(
            r#"{"peds": {"min": 11, "max": 15}, "arena": {"shape": "square", "half_side_m": 7.0}}"#,
        )
        .unwrap();
        assert_eq!(c.peds, PedCount::Range { min: 11, max: 15 });
        assert_eq!(c.dt_s, 0.25);
        let back: ScenarioConfig =
            serde_json::from_str(&serde_json::to_string(&c).unwrap()).unwrap();
        assert_eq!(back, c);
        assert!(
            serde_json::from_str::<ScenarioConfig>(r#"{"dt": 1}"#).is_err(),
            "unknown fields are refused"
        );
    }

    #[test]
    fn invalid_fields_are_named() {
        let mut c = ScenarioConfig {
            dt_s: -1.0,
            ..Default::default()
        };
        assert!(c.validate().unwrap_err().to_string().contains("dt_s"));
        c.dt_s = 0.25;
        c.start_goal_radius_m = 5.9;
        assert!(
            c.validate()
                .unwrap_err()
                .to_string()
                .contains("start_goal_radius_m")
        );
        c.start_goal_radius_m = 5.0;
        c.observation.frames = 0;
        assert!(c.validate().unwrap_err().to_string().contains("frames"));
    }
}
