//! Plane geometry in closed form: the swept contact test that stops tunnelling, and the arena's
//! elastic walls. Everything is in metres and seconds.

use serde::{Deserialize, Serialize};

/// A point or vector in the plane (m, or m/s for velocities).
pub type Vec2 = nalgebra::Vector2<f64>;

/// The 2-D cross product `a.x·b.y − a.y·b.x`.
pub fn det(a: Vec2, b: Vec2) -> f64 {
    a.x * b.y - a.y * b.x
}

/// Earliest time `t ∈ [0, horizon_s]` at which `|offset + rel_velocity·t| ≤ reach`, if any.
///
/// This is the swept test for two discs moving linearly (offset = centre difference,
/// reach = sum of radii) and for a point reaching a target circle. Solving the quadratic instead
/// of sampling end points means a robot at any speed cannot step through a pedestrian.
pub fn first_contact_s(
    offset: Vec2,
    rel_velocity: Vec2,
    reach: f64,
    horizon_s: f64,
) -> Option<f64> {
    let c = offset.norm_squared() - reach * reach;
    if c <= 0.0 {
        return Some(0.0);
    }
    let a = rel_velocity.norm_squared();
    let b = offset.dot(&rel_velocity);
    // Moving apart (or not at all) from outside: never closer than now.
    if a == 0.0 || b >= 0.0 {
        return None;
    }
    let disc = b * b - a * c;
    if disc < 0.0 {
        return None;
    }
    // Smaller root of a·t² + 2b·t + c = 0, in the cancellation-free form c / (−b + √disc).
    let t = c / (-b + disc.sqrt());
    (t <= horizon_s).then_some(t)
}

/// The closed arena, centred at the origin.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "shape", rename_all = "snake_case", deny_unknown_fields)]
pub enum Arena {
    /// A disc of this radius (m). Rotation-invariant, so the rotated arena-centred observation
    /// always shows all of it.
    Circle { radius_m: f64 },
    /// A square with this half side (m), axis-aligned in the world frame.
    Square { half_side_m: f64 },
}

impl Default for Arena {
    fn default() -> Self {
        Arena::Circle { radius_m: 6.0 }
    }
}

impl Arena {
    /// The largest distance from the centre at which a point is surely inside, whatever the
    /// direction (m): the radius, or the square's half side.
    pub fn inner_radius_m(&self) -> f64 {
        match *self {
            Arena::Circle { radius_m } => radius_m,
            Arena::Square { half_side_m } => half_side_m,
        }
    }

    /// Signed distance from `p` to the wall (m): positive inside.
    pub fn clearance_m(&self, p: Vec2) -> f64 {
        match *self {
            Arena::Circle { radius_m } => radius_m - p.norm(),
            Arena::Square { half_side_m } => half_side_m - p.x.abs().max(p.y.abs()),
        }
    }

    /// Elastic bounce of a disc of radius `body_m` whose centre has crossed the wall: the centre
    /// is mirrored back across the wall line it crossed and the normal velocity component is
    /// reversed. A disc that has not touched the wall is left as it is.
    pub fn reflect(&self, position: &mut Vec2, velocity: &mut Vec2, body_m: f64) {
        match *self {
            Arena::Circle { radius_m } => {
                let limit = radius_m - body_m;
                let dist = position.norm();
                if dist > limit {
                    let normal = *position / dist;
                    *position = normal * (2.0 * limit - dist).max(0.0);
                    let vn = velocity.dot(&normal);
                    if vn > 0.0 {
                        *velocity -= 2.0 * vn * normal;
                    }
                }
            }
            Arena::Square { half_side_m } => {
                let limit = half_side_m - body_m;
                for axis in 0..2 {
                    if position[axis] > limit {
                        position[axis] = 2.0 * limit - position[axis];
                        velocity[axis] = -velocity[axis].abs();
                    } else if position[axis] < -limit {
                        position[axis] = -2.0 * limit - position[axis];
                        velocity[axis] = velocity[axis].abs();
                    }
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    #[test]
    fn contact_time_of_a_head_on_approach_is_gap_over_closing_speed() {
        // Centres 2 m apart, radii summing to 0.6 m, closing at 4 m/s: contact after 1.4/4 s.
        let t = first_contact_s(Vec2::new(2.0, 0.0), Vec2::new(-4.0, 0.0), 0.6, 1.0).unwrap();
        assert!((t - 0.35).abs() < 1e-15);
        assert_eq!(
            first_contact_s(Vec2::new(2.0, 0.0), Vec2::new(-4.0, 0.0), 0.6, 0.3),
            None
        );
    }

    #[test]
    fn a_fast_robot_cannot_tunnel_through_a_pedestrian() {
        // 10 m/s over a 0.25 s step carries the robot from 1 m before to 1.5 m past the
        // pedestrian: neither end point overlaps, the swept test still sees the contact.
        let offset = Vec2::new(-1.0, 0.1);
        let vel = Vec2::new(10.0, 0.0);
        assert!((offset + vel * 0.25).norm() > 0.6 && offset.norm() > 0.6);
        let t = first_contact_s(offset, vel, 0.6, 0.25).expect("contact");
        assert!((offset + vel * t).norm() - 0.6 < 1e-12);
    }

    #[test]
    fn a_near_miss_is_no_contact() {
        // Passing 0.61 m from the centre with reach 0.6 m.
        assert_eq!(
            first_contact_s(Vec2::new(-1.0, 0.61), Vec2::new(10.0, 0.0), 0.6, 1.0),
            None
        );
    }

    #[test]
    fn circle_wall_mirrors_position_and_reverses_normal_velocity() {
        let arena = Arena::Circle { radius_m: 6.0 };
        let mut p = Vec2::new(5.9, 0.0);
        let mut v = Vec2::new(1.0, 0.5);
        arena.reflect(&mut p, &mut v, 0.3);
        // Limit 5.7: 0.2 beyond it becomes 0.2 inside it.
        assert!((p - Vec2::new(5.5, 0.0)).norm() < 1e-12);
        assert_eq!(v, Vec2::new(-1.0, 0.5));
    }

    #[test]
    fn square_wall_reflects_each_axis() {
        let arena = Arena::Square { half_side_m: 6.0 };
        let mut p = Vec2::new(5.8, -5.9);
        let mut v = Vec2::new(1.0, -2.0);
        arena.reflect(&mut p, &mut v, 0.3);
        assert!((p - Vec2::new(5.6, -5.5)).norm() < 1e-12);
        assert_eq!(v, Vec2::new(-1.0, 2.0));
    }

    proptest! {
        #[test]
        fn reflection_keeps_the_disc_inside_and_the_speed(
            x in -7.0f64..7.0, y in -7.0f64..7.0, vx in -2.0f64..2.0, vy in -2.0f64..2.0, circle: bool,
        ) {
            let arena = if circle { Arena::Circle { radius_m: 6.0 } } else { Arena::Square { half_side_m: 6.0 } };
            let (mut p, mut v) = (Vec2::new(x, y), Vec2::new(vx, vy));
            let speed = v.norm();
            arena.reflect(&mut p, &mut v, 0.3);
            prop_assert!(arena.clearance_m(p) >= 0.3 - 1e-9);
            prop_assert!((v.norm() - speed).abs() < 1e-12);
        }

        #[test]
        fn contact_time_is_the_first_touch(
            ox in -5.0f64..5.0, oy in -5.0f64..5.0, vx in -8.0f64..8.0, vy in -8.0f64..8.0,
        ) {
            let (offset, vel, reach) = (Vec2::new(ox, oy), Vec2::new(vx, vy), 0.6);
            prop_assume!(offset.norm() > reach);
            // Dense sampling is an independent (if approximate) answer.
            let sampled = (0..=20_000).map(|k| k as f64 * 1e-4).find(|&t| (offset + vel * t).norm() <= reach);
            match first_contact_s(offset, vel, reach, 2.0) {
                Some(t) => {
                    prop_assert!(((offset + vel * t).norm() - reach).abs() < 1e-9);
                    if let Some(s) = sampled { prop_assert!(s >= t - 1e-9 && s - t < 2e-4); }
                }
                None => prop_assert!(sampled.is_none()),
            }
        }
    }
}
