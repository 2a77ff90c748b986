//! A scenario's validation: every field in range and the relations between them (the route
//! inside the arena, obstacles clear of it, the pedestrians placeable); errors name the field.

use super::{MAX_ARENA_M, MAX_FRAMES, MAX_OBS_SIDE_PX, MAX_PEDS, MAX_STEPS, ScenarioConfig};
use crate::SimError;
use crate::geom::Vec2;
use crate::walls::Walls;

impl ScenarioConfig {
    /// The obstacles are valid polygons inside the arena, clear of every robot start and goal
    /// by the robot's radius (the start–goal circle, or the route's two segments), and none
    /// encloses the circle.
    fn validate_obstacles(&self) -> Result<(), SimError> {
        let walls = Walls::new(&self.obstacles)?;
        let circle = self.start_goal_radius_m;
        let segments = self.route.segments();
        for (k, poly) in walls.polygons().iter().enumerate() {
            let bad = |reason| Err(SimError::Obstacle { polygon: k, reason });
            if poly
                .vertices()
                .iter()
                .any(|&v| self.arena.clearance_m(v) <= 0.0)
            {
                return bad("has a vertex outside the arena");
            }
            match segments {
                None if poly.circle_distance_m(circle) < self.robot_radius_m => {
                    return bad("comes closer than robot_radius_m to the start-goal circle");
                }
                None if poly.contains(Vec2::new(circle, 0.0)) => {
                    return bad("encloses the start-goal circle");
                }
                Some(ends)
                    if ends
                        .iter()
                        .any(|&(a, b)| poly.segment_distance_m(a, b) < self.robot_radius_m) =>
                {
                    return bad("comes closer than robot_radius_m to the route's starts or goals");
                }
                _ => {}
            }
        }
        Ok(())
    }

    /// The route's starts and goals lie inside the arena by the robot's radius (the arena is
    /// convex, so the segments' ends decide), and a run has a positive length.
    fn validate_route(&self) -> Result<(), SimError> {
        let Some(ends) = self.route.segments() else {
            if self.start_goal_radius_m + self.robot_radius_m > self.arena.inner_radius_m() {
                return Err(SimError::Config(format!(
                    "start_goal_radius_m + robot_radius_m ({}) must fit inside the arena ({} m)",
                    self.start_goal_radius_m + self.robot_radius_m,
                    self.arena.inner_radius_m()
                )));
            }
            return Ok(());
        };
        let length = self.full_progress_m();
        if !(length.is_finite() && length > 0.0) {
            return Err(SimError::Config(format!(
                "route.across_m must be a finite, non-zero offset, got a length of {length} m"
            )));
        }
        for (a, b) in ends {
            for p in [a, b] {
                if !(p.x.is_finite() && p.y.is_finite())
                    || self.arena.clearance_m(p) < self.robot_radius_m
                {
                    return Err(SimError::Config(format!(
                        "route: the start or goal ({}, {}) must lie inside the arena by robot_radius_m ({} m)",
                        p.x, p.y, self.robot_radius_m
                    )));
                }
            }
        }
        Ok(())
    }

    /// Checks every field and the relations between them; the error names the field.
    pub fn validate(&self) -> Result<(), SimError> {
        self.validate_numbers()?;
        self.validate_route()?;
        self.validate_obstacles()?;
        self.validate_peds()?;
        self.validate_actions()?;
        self.validate_observation()
    }

    /// Every length, speed, time and weight is finite and of the sign it must have.
    fn validate_numbers(&self) -> Result<(), SimError> {
        positive("arena size", self.arena.inner_radius_m())?;
        if self.arena.inner_radius_m() > MAX_ARENA_M {
            return Err(SimError::Config(format!(
                "arena size (radius_m or half_side_m) must be at most {MAX_ARENA_M} m"
            )));
        }
        positive("robot_radius_m", self.robot_radius_m)?;
        positive("start_goal_radius_m", self.start_goal_radius_m)?;
        positive("goal_tolerance_m", self.goal_tolerance_m)?;
        positive("ped_radius_m", self.ped_radius_m)?;
        positive("ped_pref_speed_mps", self.ped_pref_speed_mps)?;
        positive("ped_goal_tolerance_m", self.ped_goal_tolerance_m)?;
        non_negative("spawn_gap_robot_m", self.spawn_gap_robot_m)?;
        non_negative("spawn_gap_ped_m", self.spawn_gap_ped_m)?;
        positive("orca.neighbor_dist_m", self.orca.neighbor_dist_m)?;
        positive("orca.time_horizon_s", self.orca.time_horizon_s)?;
        positive("orca.time_horizon_obst_s", self.orca.time_horizon_obst_s)?;
        non_negative("orca.radius_margin_m", self.orca.radius_margin_m)?;
        positive("dt_s", self.dt_s)?;
        positive("time_limit_s", self.time_limit_s)?;
        non_negative("c_time_per_s", self.c_time_per_s)?;
        non_negative("c_progress_per_m", self.c_progress_per_m)?;
        if self.time_limit_s / self.dt_s > MAX_STEPS {
            return Err(SimError::Config(format!(
                "time_limit_s / dt_s must be at most {MAX_STEPS} steps"
            )));
        }
        Ok(())
    }

    /// The pedestrian count is a range within the cap and fits the arena.
    fn validate_peds(&self) -> Result<(), SimError> {
        let (min, max) = self.peds.bounds();
        if min > max || max > MAX_PEDS {
            return Err(SimError::Config(format!(
                "peds must be a count or range within 0..={MAX_PEDS}, got {}",
                self.peds
            )));
        }
        if max > self.max_placeable_peds() {
            return Err(SimError::Config(format!(
                "peds: at most {} pedestrians fit this arena (their spawn discs may cover 30 % of it), got {}",
                self.max_placeable_peds(),
                self.peds
            )));
        }
        Ok(())
    }

    fn validate_actions(&self) -> Result<(), SimError> {
        let a = &self.actions;
        if a.headings == 0 || a.headings > 360 || a.speeds_mps.is_empty() || a.speeds_mps.len() > 64
        {
            return Err(SimError::Config(
                "actions need 1..=360 headings and 1..=64 speeds".into(),
            ));
        }
        for &s in &a.speeds_mps {
            positive("actions.speeds_mps[]", s)?;
        }
        Ok(())
    }

    fn validate_observation(&self) -> Result<(), SimError> {
        let o = &self.observation;
        if o.width_px == 0
            || o.height_px == 0
            || o.width_px > MAX_OBS_SIDE_PX
            || o.height_px > MAX_OBS_SIDE_PX
        {
            return Err(SimError::Config(format!(
                "observation width_px and height_px must be in 1..={MAX_OBS_SIDE_PX}"
            )));
        }
        if o.frames == 0 || o.frames > MAX_FRAMES {
            return Err(SimError::Config(format!(
                "observation.frames must be in 1..={MAX_FRAMES}"
            )));
        }
        positive("observation.window_m", o.window_m)?;
        let i = &o.intensities;
        for (name, v) in [
            ("free", i.free),
            ("outside", i.outside),
            ("goal", i.goal),
            ("pedestrian", i.pedestrian),
            ("robot", i.robot),
        ] {
            if !(0.0..=1.0).contains(&v) {
                return Err(SimError::Config(format!(
                    "observation.intensities.{name} must be in [0, 1], got {v}"
                )));
            }
        }
        Ok(())
    }
}

fn positive(name: &str, v: f64) -> Result<(), SimError> {
    if v.is_finite() && v > 0.0 {
        Ok(())
    } else {
        Err(SimError::Config(format!(
            "{name} must be a positive finite number, got {v}"
        )))
    }
}

fn non_negative(name: &str, v: f64) -> Result<(), SimError> {
    if v.is_finite() && v >= 0.0 {
        Ok(())
    } else {
        Err(SimError::Config(format!(
            "{name} must be a non-negative finite number, got {v}"
        )))
    }
}
