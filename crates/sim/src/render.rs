//! Rasterising a scene into grayscale observation frames, and the stack of recent frames.
//!
//! Discs get anti-aliased edges from an analytic coverage estimate: a pixel whose centre is `d`
//! pixels from the disc's centre is covered `clamp(r' − d + ½, 0, 1)`, with
//! `r' = √(r² − 1/12)`. That box-filter ramp integrates to `π(r'² + 1/12)` over the plane, so the
//! correction makes the total coverage equal the disc's true area `πr²` — the edges carry
//! sub-pixel position without supersampling cost. The static background (floor, and the area
//! outside the walls or inside an obstacle) is drawn the same way from the signed distance to
//! the nearest wall — coverage `clamp(d·px + ½, 0, 1)` — and cached: for the arena-centred
//! frame of an open circular arena it never changes; with obstacles, once per episode.

use super::SimError;
use super::config::{ObservationConfig, ScenarioConfig};
use super::geom::{Arena, Vec2};
use super::walls::{Polygon, Walls};

mod spans;
use spans::{Run, capsule_span, columns, edge_bit, merge};

/// Bumped whenever the same scene would render to different pixels; models record it.
/// Version 2 draws obstacles; an open arena renders as version 1 did (see [`renders_like`]).
pub const RENDERER_VERSION: u32 = 2;

/// Whether a model trained on renderer `version` sees what this renderer draws for `cfg`:
/// version 1 had no obstacles and drew the open arena exactly as version 2 does.
pub fn renders_like(version: u32, cfg: &ScenarioConfig) -> bool {
    version == RENDERER_VERSION || (version == 1 && cfg.obstacles.is_empty())
}

/// A rigid map from world coordinates to the observation frame: `f = R·(p − origin)`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Frame {
    pub origin: Vec2,
    cos: f64,
    sin: f64,
}

impl Frame {
    pub fn identity() -> Self {
        Self {
            origin: Vec2::zeros(),
            cos: 1.0,
            sin: 0.0,
        }
    }

    /// Centred at `origin` and rotated so that `up` points along the frame's +y axis.
    /// A zero `up` (robot exactly at its goal) keeps the world's orientation.
    pub fn looking_along(origin: Vec2, up: Vec2) -> Self {
        let n = up.norm();
        if n == 0.0 {
            return Self {
                origin,
                ..Self::identity()
            };
        }
        // Rotation by π/2 − angle(up): cos = sin(angle), sin = cos(angle).
        Self {
            origin,
            cos: up.y / n,
            sin: up.x / n,
        }
    }

    pub fn to_frame(&self, p: Vec2) -> Vec2 {
        let d = p - self.origin;
        Vec2::new(
            self.cos * d.x - self.sin * d.y,
            self.sin * d.x + self.cos * d.y,
        )
    }

    /// A direction (or velocity) given in the frame, expressed in the world.
    pub fn dir_to_world(&self, v: Vec2) -> Vec2 {
        Vec2::new(
            self.cos * v.x + self.sin * v.y,
            -self.sin * v.x + self.cos * v.y,
        )
    }
}

/// A disc in world coordinates (m).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Disc {
    pub centre: Vec2,
    pub radius_m: f64,
}

/// Everything one frame shows, in world coordinates.
#[derive(Clone, Copy, Debug)]
pub struct Scene<'a> {
    pub frame: Frame,
    pub robot: Disc,
    pub goal: Disc,
    pub peds: &'a [Disc],
}

/// How near an obstacle's boundary (pixels) a pixel's coverage can be other than saturated:
/// `clamp(d·px + ½, 0, 1)` is 0 or 1 from half a pixel on. The margin guards the spans'
/// rounding, and only ever adds pixels that are then computed exactly.
const NEAR_PX: f64 = 0.5 + 1e-6;

/// Draws scenes for one observation config and arena; holds the background cache.
#[derive(Debug, Clone)]
pub struct Renderer {
    cfg: ObservationConfig,
    arena: Arena,
    walls: Walls,
    px_per_m: f64,
    background: Vec<f32>,
    background_key: Option<Frame>,
}

impl Renderer {
    /// A renderer of an arena without obstacles.
    pub fn new(cfg: ObservationConfig, arena: Arena) -> Self {
        Self {
            px_per_m: cfg.width_px as f64 / cfg.window_m,
            background: vec![0.0; cfg.width_px * cfg.height_px],
            background_key: None,
            cfg,
            arena,
            walls: Walls::default(),
        }
    }

    /// The renderer of a scenario: its observation, arena and obstacles.
    pub fn for_scenario(cfg: &ScenarioConfig) -> Result<Self, SimError> {
        Ok(Self {
            walls: Walls::new(&cfg.obstacles)?,
            ..Self::new(cfg.observation, cfg.arena)
        })
    }

    pub fn config(&self) -> &ObservationConfig {
        &self.cfg
    }

    /// Pixels of one frame, `height · width`.
    pub fn frame_len(&self) -> usize {
        self.cfg.width_px * self.cfg.height_px
    }

    /// The world point (m) at the centre of pixel (`row`, `col`) of `frame`.
    fn pixel_centre(&self, frame: &Frame, row: usize, col: usize) -> Vec2 {
        self.pixel_point(frame, row as f64, col as f64)
    }

    /// The world point (m) where pixel (`row`, `col`)'s centre would be, for fractional
    /// indices too (the middle of a block of pixels).
    fn pixel_point(&self, frame: &Frame, row: f64, col: f64) -> Vec2 {
        let (w, h) = (self.cfg.width_px as f64, self.cfg.height_px as f64);
        let f = Vec2::new(
            (col + 0.5 - 0.5 * w) / self.px_per_m,
            (0.5 * h - row - 0.5) / self.px_per_m,
        );
        frame.dir_to_world(f) + frame.origin
    }

    /// Frame coordinates (m) to continuous pixel coordinates (x right, y down, pixel centres at +½).
    fn to_pixel(&self, f: Vec2) -> (f64, f64) {
        (
            f.x * self.px_per_m + 0.5 * self.cfg.width_px as f64,
            0.5 * self.cfg.height_px as f64 - f.y * self.px_per_m,
        )
    }

    /// Renders `scene` into `out` (`height · width` grey levels, row-major, top row first).
    pub fn render(&mut self, scene: &Scene<'_>, out: &mut [f32]) {
        assert_eq!(out.len(), self.frame_len(), "frame buffer size");
        self.ensure_background(&scene.frame);
        out.copy_from_slice(&self.background);
        let i = self.cfg.intensities;
        self.draw_disc(out, &scene.frame, &scene.goal, i.goal);
        for p in scene.peds {
            self.draw_disc(out, &scene.frame, p, i.pedestrian);
        }
        self.draw_disc(out, &scene.frame, &scene.robot, i.robot);
    }

    fn ensure_background(&mut self, frame: &Frame) {
        // A circle centred in the window looks the same at every rotation.
        let key = match self.arena {
            // Rotating an open disc changes nothing; obstacles turn with the frame.
            Arena::Circle { .. } if frame.origin == Vec2::zeros() && self.walls.is_empty() => {
                Frame::identity()
            }
            _ => *frame,
        };
        if self.background_key == Some(key) {
            return;
        }
        let (w, h) = (self.cfg.width_px, self.cfg.height_px);
        let px_per_m = self.px_per_m;
        // A pixel's coverage of free floor, from the signed distance to the nearest wall. It is
        // monotone, so the coverage of the nearest wall is the least coverage of each wall:
        // the arena fills every pixel, then each obstacle lowers the pixels of its own box.
        let coverage = |d: f64| (d * px_per_m + 0.5).clamp(0.0, 1.0) as f32;
        let mut cover = std::mem::take(&mut self.background);
        for row in 0..h {
            for col in 0..w {
                let world = self.pixel_centre(&key, row, col);
                cover[row * w + col] = coverage(self.arena.clearance_m(world));
            }
        }
        // Coverage is full from half a pixel in; capping at a whole pixel keeps it exactly 1
        // there despite rounding, so pixels farther than that from a polygon's box skip it.
        let cap_m = 1.0 / px_per_m;
        let mut runs = Vec::new();
        for poly in self.walls.polygons() {
            let block = self.pixel_box(&key, poly.vertices(), cap_m);
            self.cover_polygon(&key, poly, block, &mut cover, &mut runs);
        }
        let i = self.cfg.intensities;
        for v in &mut cover {
            *v = i.outside + (i.free - i.outside) * *v;
        }
        self.background = cover;
        self.background_key = Some(key);
    }

    /// Lowers the coverage of the pixels of `block` (rows, columns) to `poly`'s, row by row.
    /// Only pixels within [`NEAR_PX`] of the boundary have a coverage between the saturated
    /// ones (0 inside, 1 outside), and on one row they form a few runs of columns ([`spans`]).
    /// The runs are computed pixel by pixel, each pixel's distance taken from the edges of its
    /// run alone: its nearest edge is among them wherever that distance is under `NEAR_PX`, so
    /// the minimum is the boundary distance bit for bit where it matters. Between runs the
    /// boundary comes no nearer and never crosses the row (a crossing makes a run at least a
    /// pixel wide, so it holds a pixel centre), so one pixel decides a whole gap inside (0) or
    /// outside (unchanged): the work follows the boundary's length, not the area.
    fn cover_polygon(
        &self,
        frame: &Frame,
        poly: &Polygon,
        (rows, cols): (std::ops::Range<usize>, std::ops::Range<usize>),
        cover: &mut [f32],
        runs: &mut Vec<Run>,
    ) {
        let w = self.cfg.width_px;
        let corners: Vec<(f64, f64)> = poly
            .vertices()
            .iter()
            .map(|&v| self.to_pixel(frame.to_frame(v)))
            .collect();
        let n = corners.len();
        for row in rows {
            let y = row as f64 + 0.5;
            runs.clear();
            runs.extend((0..n).filter_map(|e| {
                let span = capsule_span(corners[e], corners[(e + 1) % n], y, NEAR_PX)?;
                let (first, last) = columns(span, &cols)?;
                Some(Run {
                    first,
                    last,
                    edges: edge_bit(e),
                })
            }));
            merge(runs);
            let mut col = cols.start;
            for run in runs.iter().copied().chain(std::iter::once(Run {
                first: cols.end,
                last: cols.end,
                edges: 0,
            })) {
                if col < run.first && poly.contains(self.pixel_centre(frame, row, col)) {
                    cover[row * w + col..row * w + run.first].fill(0.0);
                }
                if run.first < cols.end {
                    self.cover_run(frame, poly, (row, run), cover);
                }
                col = run.last + 1;
            }
        }
    }

    /// The pixels of one run near `poly`'s boundary, each from the run's edges.
    fn cover_run(
        &self,
        frame: &Frame,
        poly: &Polygon,
        (row, run): (usize, Run),
        cover: &mut [f32],
    ) {
        let w = self.cfg.width_px;
        let cap_m = 1.0 / self.px_per_m;
        let edges = poly.vertices().len();
        for col in run.first..=run.last {
            let world = self.pixel_centre(frame, row, col);
            let distance_m = (0..edges)
                .filter(|&e| run.edges & edge_bit(e) != 0)
                .map(|e| poly.edge_distance_m(e, world))
                .fold(f64::INFINITY, f64::min);
            let clearance_m = if poly.contains(world) {
                -distance_m
            } else if distance_m >= cap_m {
                continue; // Coverage 1: nothing to lower.
            } else {
                distance_m
            };
            let c = (clearance_m.min(cap_m) * self.px_per_m + 0.5).clamp(0.0, 1.0) as f32;
            let k = row * w + col;
            cover[k] = cover[k].min(c);
        }
    }

    /// The rows and columns of the pixels whose centres lie within `margin_m` of the
    /// bounding box of `vertices` in `frame` (a pixel more on every side, against rounding).
    fn pixel_box(
        &self,
        frame: &Frame,
        vertices: &[Vec2],
        margin_m: f64,
    ) -> (std::ops::Range<usize>, std::ops::Range<usize>) {
        let (mut lo, mut hi) = (
            (f64::INFINITY, f64::INFINITY),
            (f64::NEG_INFINITY, f64::NEG_INFINITY),
        );
        for &v in vertices {
            let (x, y) = self.to_pixel(frame.to_frame(v));
            lo = (lo.0.min(x), lo.1.min(y));
            hi = (hi.0.max(x), hi.1.max(y));
        }
        let pad = margin_m * self.px_per_m + 1.0;
        // Pixel k's centre is at k + ½: it is in [a, b] for k in ⌈a − ½⌉..=⌊b − ½⌋.
        let span = |a: f64, b: f64, n: usize| {
            let first = (a - pad - 0.5).ceil().max(0.0);
            let last = (b + pad - 0.5).floor().min(n as f64 - 1.0);
            if first > last {
                0..0
            } else {
                first as usize..last as usize + 1
            }
        };
        (
            span(lo.1, hi.1, self.cfg.height_px),
            span(lo.0, hi.0, self.cfg.width_px),
        )
    }

    fn draw_disc(&self, out: &mut [f32], frame: &Frame, disc: &Disc, intensity: f32) {
        let (w, h) = (self.cfg.width_px, self.cfg.height_px);
        let (cx, cy) = self.to_pixel(frame.to_frame(disc.centre));
        let r_px = disc.radius_m * self.px_per_m;
        let r_eff = (r_px * r_px - 1.0 / 12.0).max(0.0).sqrt();
        let reach = r_eff + 0.5;
        let x0 = (cx - reach).floor().max(0.0) as usize;
        let y0 = (cy - reach).floor().max(0.0) as usize;
        let x1 = ((cx + reach).ceil().max(0.0) as usize).min(w);
        let y1 = ((cy + reach).ceil().max(0.0) as usize).min(h);
        for row in y0..y1 {
            let dy = row as f64 + 0.5 - cy;
            let line = &mut out[row * w..(row + 1) * w];
            for (col, px) in line.iter_mut().enumerate().take(x1).skip(x0) {
                let dx = col as f64 + 0.5 - cx;
                let c = (reach - (dx * dx + dy * dy).sqrt()).clamp(0.0, 1.0) as f32;
                *px += (intensity - *px) * c;
            }
        }
    }
}

/// The last `frames` rendered frames in a ring; the observation lists them oldest first.
#[derive(Debug, Clone)]
pub struct FrameStack {
    data: Vec<f32>,
    frame_len: usize,
    frames: usize,
    newest: usize,
}

impl FrameStack {
    pub fn new(frames: usize, frame_len: usize) -> Self {
        Self {
            data: vec![0.0; frames * frame_len],
            frame_len,
            frames,
            newest: 0,
        }
    }

    /// Starts a new episode: `render` draws the first frame, which fills every slot.
    pub fn reset(&mut self, render: impl FnOnce(&mut [f32])) {
        self.newest = 0;
        let (first, rest) = self.data.split_at_mut(self.frame_len);
        render(first);
        for slot in rest.chunks_exact_mut(self.frame_len) {
            slot.copy_from_slice(first);
        }
    }

    /// Drops the oldest frame and draws a new one in its place.
    pub fn push(&mut self, render: impl FnOnce(&mut [f32])) {
        self.newest = (self.newest + 1) % self.frames;
        let at = self.newest * self.frame_len;
        render(&mut self.data[at..at + self.frame_len]);
    }

    /// The newest frame.
    pub fn newest(&self) -> &[f32] {
        let at = self.newest * self.frame_len;
        &self.data[at..at + self.frame_len]
    }

    /// Writes the stack as `[frames, height, width]`, oldest frame first.
    pub fn write_observation(&self, out: &mut [f32]) {
        assert_eq!(out.len(), self.data.len(), "observation buffer size");
        for (k, dst) in out.chunks_exact_mut(self.frame_len).enumerate() {
            let slot = (self.newest + 1 + k) % self.frames;
            dst.copy_from_slice(&self.data[slot * self.frame_len..(slot + 1) * self.frame_len]);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::Intensities;

    fn renderer(arena_radius_m: f64) -> Renderer {
        let cfg = ObservationConfig {
            intensities: Intensities {
                free: 0.0,
                outside: 0.0,
                goal: 0.0,
                pedestrian: 1.0,
                robot: 0.0,
            },
            ..ObservationConfig::default()
        };
        Renderer::new(
            cfg,
            Arena::Circle {
                radius_m: arena_radius_m,
            },
        )
    }

    /// The cached background equals the coverage of the exact signed distance to the nearest
    /// wall, bit for bit, in turned off-centre frames, with and without obstacles (the
    /// window cutting through pillars; the corridor's walls filling most of it; every preset):
    /// capping the obstacles' distance at a pixel, skipping the pixels beyond a polygon's box,
    /// deciding the blocks far from its boundary whole, and taking each pixel's distance from
    /// the edges near its tile alone, changes no pixel.
    #[test]
    fn the_background_is_the_exact_coverage_bit_for_bit() {
        use crate::walls::{ObstacleSpec, StaticGeometry};
        let pillars: ScenarioConfig =
            serde_json::from_str(include_str!("../../../configs/scenarios/pillars.json")).unwrap();
        let corridor: ScenarioConfig =
            serde_json::from_str(include_str!("../../../configs/scenarios/corridor.json")).unwrap();
        let doorway: ScenarioConfig =
            serde_json::from_str(include_str!("../../../configs/scenarios/doorway.json")).unwrap();
        let convex: ScenarioConfig = serde_json::from_str(include_str!(
            "../../../configs/scenarios/random-convex.json"
        ))
        .unwrap();
        let open = ScenarioConfig::default();
        for cfg in [
            open.clone(),
            ScenarioConfig {
                obstacles: ObstacleSpec(vec![vec![[0.5, 0.5], [2.0, 0.7], [1.0, 2.5]]]),
                ..open.clone()
            },
            // More edges than a run's mask has bits: the runs fall back to every edge.
            ScenarioConfig {
                obstacles: ObstacleSpec(vec![
                    (0..100)
                        .map(|k| {
                            let a = k as f64 * std::f64::consts::TAU / 100.0;
                            [2.0 + 1.5 * a.cos(), 1.0 + 0.8 * a.sin()]
                        })
                        .collect(),
                ]),
                ..open.clone()
            },
            pillars,
            corridor,
            doorway,
            convex,
        ] {
            let mut r = Renderer::for_scenario(&cfg).unwrap();
            let walls = Walls::new(&cfg.obstacles).unwrap();
            let (w, h, i) = (126, 126, cfg.observation.intensities);
            // Near the centre, and far enough off it that the window cuts through pillars.
            for frame in [
                Frame::looking_along(Vec2::new(1.1, -0.4), Vec2::new(0.3, 1.0)),
                Frame::looking_along(Vec2::new(4.6, 3.9), Vec2::new(-1.0, 0.2)),
            ] {
                r.ensure_background(&frame);
                for row in 0..h {
                    for col in 0..w {
                        let world = r.pixel_centre(&frame, row, col);
                        let d = cfg.arena.clearance_m(world).min(walls.clearance_m(world));
                        let inside = (d * r.px_per_m + 0.5).clamp(0.0, 1.0) as f32;
                        let want = i.outside + (i.free - i.outside) * inside;
                        assert_eq!(r.background[row * w + col].to_bits(), want.to_bits());
                    }
                }
            }
        }
    }

    #[test]
    fn a_disc_covers_its_area_in_pixels() {
        let mut r = renderer(100.0);
        let far = Disc {
            centre: Vec2::new(50.0, 50.0),
            radius_m: 0.1,
        };
        for (centre, radius_m) in [
            (Vec2::new(0.0, 0.0), 0.3),
            (Vec2::new(1.234, -2.71), 0.3),
            (Vec2::new(-3.3, 0.77), 1.0),
        ] {
            let ped = [Disc { centre, radius_m }];
            let scene = Scene {
                frame: Frame::identity(),
                robot: far,
                goal: far,
                peds: &ped,
            };
            let mut out = vec![0.0; r.frame_len()];
            r.render(&scene, &mut out);
            let covered: f64 = out.iter().map(|&v| v as f64).sum();
            let r_px = radius_m * 126.0 / 12.0;
            let area = std::f64::consts::PI * r_px * r_px;
            assert!(
                (covered - area).abs() / area < 0.01,
                "covered {covered} px², disc area {area} px²"
            );
            // The centre pixel is fully covered, a pixel two radii away not at all.
            let (cx, cy) = r.to_pixel(centre);
            assert_eq!(out[cy as usize * 126 + cx as usize], 1.0);
            assert_eq!(out[cy as usize * 126 + (cx + 2.0 * r_px) as usize], 0.0);
        }
    }

    #[test]
    fn looking_along_puts_the_direction_up() {
        for angle in [0.0f64, 0.7, 2.0, -2.5, 3.1] {
            let dir = Vec2::new(angle.cos(), angle.sin());
            let f = Frame::looking_along(Vec2::new(1.0, 2.0), dir);
            let up = f.to_frame(Vec2::new(1.0, 2.0) + 3.0 * dir);
            assert!((up - Vec2::new(0.0, 3.0)).norm() < 1e-12, "{up:?}");
            let back = f.dir_to_world(Vec2::new(0.0, 1.0));
            assert!((back - dir).norm() < 1e-12);
        }
    }

    #[test]
    fn outside_the_circular_wall_is_shaded() {
        let cfg = ObservationConfig::default();
        let mut r = Renderer::new(cfg, Arena::Circle { radius_m: 6.0 });
        let far = Disc {
            centre: Vec2::new(50.0, 50.0),
            radius_m: 0.1,
        };
        let scene = Scene {
            frame: Frame::identity(),
            robot: far,
            goal: far,
            peds: &[],
        };
        let mut out = vec![0.0; r.frame_len()];
        r.render(&scene, &mut out);
        let i = cfg.intensities;
        assert_eq!(out[0], i.outside, "corner is outside");
        assert_eq!(out[63 * 126 + 63], i.free, "centre is floor");
        // The shaded area is the window minus the disc: 126² − π·63² px².
        let shaded: f64 = out
            .iter()
            .map(|&v| ((v - i.free) / (i.outside - i.free)) as f64)
            .sum();
        let expected = 126.0f64 * 126.0 - std::f64::consts::PI * 63.0 * 63.0;
        assert!(
            (shaded - expected).abs() / expected < 0.01,
            "{shaded} vs {expected}"
        );
    }

    #[test]
    fn the_stack_lists_frames_oldest_first() {
        let mut s = FrameStack::new(3, 2);
        s.reset(|f| f.fill(1.0));
        s.push(|f| f.fill(2.0));
        let mut out = vec![0.0; 6];
        s.write_observation(&mut out);
        assert_eq!(out, [1.0, 1.0, 1.0, 1.0, 2.0, 2.0]);
        s.push(|f| f.fill(3.0));
        s.push(|f| f.fill(4.0));
        s.write_observation(&mut out);
        assert_eq!(out, [2.0, 2.0, 3.0, 3.0, 4.0, 4.0]);
        assert_eq!(s.newest(), [4.0, 4.0]);
    }
}
