//! RVO2's obstacle-neighbour query (`computeObstacleNeighbors`) without its walk of the
//! partition: the same edges in the same order, bit for bit, decided for every node at once.
//!
//! RVO2 walks the partition near side first and visits a node's far side only when the agent
//! is within range of the node's line, inserting each edge it keeps after those at its
//! distance or nearer. Its list is therefore the kept edges of the reached nodes, ordered by
//! (distance, visit order). Here every node's `f32` arithmetic — RVO2's `leftOf`, the squared
//! distance to the node's line and to its segment, the same operations in the same order — runs
//! in one loop with no branches; which nodes the walk reaches follows from the preorder (a far
//! side is a contiguous run of it); and the visit order is consulted only where two kept
//! distances are equal (the two edges that meet at the nearest corner). Among the pillars the
//! walk's branches, taken one way or the other at random, were a quarter of the world step.

use super::{Obstacles, Split, V};

/// The partition's nodes as columns, for the query's branch-free loop. The partition is
/// numbered in preorder, left first, so node `i`'s left subtree is nodes `i + 1 ..= i + left`
/// and its right subtree the `right` nodes after those.
#[derive(Clone, Debug, Default)]
pub(super) struct Columns {
    o1x: Vec<f32>,
    o1y: Vec<f32>,
    o2x: Vec<f32>,
    o2y: Vec<f32>,
    /// `o2 − o1`, as RVO2 computes it at each visit.
    ex: Vec<f32>,
    ey: Vec<f32>,
    length_sq: Vec<f32>,
    edge: Vec<usize>,
    /// Each node's parent (the root's is itself).
    parent: Vec<usize>,
    /// The number of nodes in each node's left and right subtrees.
    left: Vec<u32>,
    right: Vec<u32>,
}

impl Columns {
    pub(super) fn new(splits: &[Split]) -> Self {
        let n = splits.len();
        let mut c = Self {
            parent: (0..n).collect(),
            left: vec![0; n],
            right: vec![0; n],
            ..Self::default()
        };
        for (i, s) in splits.iter().enumerate() {
            let e = s.o2 - s.o1;
            c.o1x.push(s.o1.x);
            c.o1y.push(s.o1.y);
            c.o2x.push(s.o2.x);
            c.o2y.push(s.o2.y);
            c.ex.push(e.x);
            c.ey.push(e.y);
            c.length_sq.push(s.length_sq);
            c.edge.push(s.edge);
            for child in [s.left, s.right].into_iter().flatten() {
                c.parent[child] = i;
            }
        }
        // Sizes add up from the last node back, children being numbered after their parents.
        let mut size = vec![1u32; n];
        for (i, s) in splits.iter().enumerate().rev() {
            c.left[i] = s.left.map_or(0, |l| size[l]);
            c.right[i] = s.right.map_or(0, |r| size[r]);
            size[i] += c.left[i] + c.right[i];
            debug_assert!(s.left.is_none_or(|l| l == i + 1), "preorder, left first");
            debug_assert!(s.right.is_none_or(|r| r == i + 1 + c.left[i] as usize));
        }
        c
    }

    fn len(&self) -> usize {
        self.edge.len()
    }

    /// Whether node `x` lies below node `a`.
    fn below(&self, a: usize, x: usize) -> bool {
        a < x && x <= a + (self.left[a] + self.right[a]) as usize
    }

    /// The first node of `a`'s subtree on the side away from a point `left` of `a`'s line
    /// (RVO2's far side) and how many nodes it has.
    fn far_side(&self, a: usize, left: f32) -> (usize, usize) {
        let (l, r) = (self.left[a] as usize, self.right[a] as usize);
        if left >= 0.0 {
            (a + 1 + l, r)
        } else {
            (a + 1, l)
        }
    }
}

/// What [`Obstacles::neighbours`] computes per node, kept between calls so none allocates.
#[derive(Clone, Debug, Default)]
pub(in crate::orca) struct NeighbourScratch {
    agent_left: Vec<f32>,
    line_sq: Vec<f32>,
    segment_sq: Vec<f32>,
    /// Per node, how many more ancestors cut off the preorder from it on.
    cuts: Vec<i32>,
    /// (distance bits, node) of the kept edges.
    kept: Vec<u64>,
}

impl Obstacles {
    /// RVO2's `computeObstacleNeighbors`: the edges within `range_sq` of `p` that face it,
    /// nearest first, into `out` as (squared distance, edge) — RVO2's list, bit for bit,
    /// without its walk (see the module's documentation).
    pub(in crate::orca) fn neighbours(
        &self,
        p: V,
        range_sq: f32,
        scratch: &mut NeighbourScratch,
        out: &mut Vec<(f32, usize)>,
    ) {
        out.clear();
        let c = &self.columns;
        let n = c.len();
        if n == 0 {
            return;
        }
        let s = scratch;
        s.resize(n);
        s.arithmetic(c, p);
        // A node is reached unless it lies on the far side of a node whose line is out of
        // range; a far side is a contiguous run of the preorder, so each such node adds one
        // to the run's start and takes one off past its end, and the running sum is the
        // number of ancestors that cut the node off.
        let (lefts, lines, segments) = (&s.agent_left[..n], &s.line_sq[..n], &s.segment_sq[..n]);
        let (cuts, kept) = (&mut s.cuts[..=n], &mut s.kept[..n]);
        cuts.fill(0);
        let (mut cut_off, mut count) = (0i32, 0);
        for i in 0..n {
            cut_off += cuts[i];
            // RVO2 visits the far side only when `line < range` (so not for a NaN).
            let within = lines[i] < range_sq;
            let cut = i32::from(!within);
            let (far, far_len) = c.far_side(i, lefts[i]);
            cuts[far] += cut;
            cuts[far + far_len] -= cut;
            let keep = (cut_off == 0) & within & (lefts[i] < 0.0) & (segments[i] < range_sq);
            // A kept distance is below the range: finite and not negative, so its bits
            // order as its value does.
            kept[count] = (u64::from(segments[i].to_bits()) << 32) | i as u64;
            count += usize::from(keep);
        }
        let kept = &mut kept[..count];
        kept.sort_unstable();
        // Equal distances (two edges meeting at the nearest corner) go in the walk's order.
        let distance = |key: u64| (key >> 32) as u32;
        for k in 1..kept.len() {
            let mut j = k;
            while j > 0
                && distance(kept[j - 1]) == distance(kept[j])
                && self.visits_before(lefts, kept[j] as u32 as usize, kept[j - 1] as u32 as usize)
            {
                kept.swap(j - 1, j);
                j -= 1;
            }
        }
        out.extend(kept.iter().map(|&key| {
            let node = key as u32 as usize;
            (f32::from_bits(distance(key)), c.edge[node])
        }));
    }

    /// Whether RVO2's walk for a point on these sides of the nodes' lines visits node `i`
    /// before node `j` (it visits a node's near subtree, the node, then its far subtree).
    fn visits_before(&self, lefts: &[f32], i: usize, j: usize) -> bool {
        let c = &self.columns;
        // Whether `x`, below `a`, lies on `a`'s far side.
        let far = |a: usize, x: usize| {
            let (start, len) = c.far_side(a, lefts[a]);
            (start..start + len).contains(&x)
        };
        if c.below(i, j) {
            return far(i, j);
        }
        if c.below(j, i) {
            return !far(j, i);
        }
        let mut a = c.parent[i];
        while !c.below(a, j) {
            a = c.parent[a];
        }
        !far(a, i)
    }
}

impl NeighbourScratch {
    fn resize(&mut self, n: usize) {
        self.agent_left.resize(n, 0.0);
        self.line_sq.resize(n, 0.0);
        self.segment_sq.resize(n, 0.0);
        self.cuts.resize(n + 1, 0);
        self.kept.resize(n, 0);
    }

    /// Every node's `f32` arithmetic for `p`, as RVO2 does it at a visit (`leftOf`, the
    /// squared distance to the node's line and to its segment), in one loop with no branches
    /// (the compiler vectorises it).
    fn arithmetic(&mut self, c: &Columns, p: V) {
        let n = c.len();
        let (o1x, o1y, o2x, o2y) = (&c.o1x[..n], &c.o1y[..n], &c.o2x[..n], &c.o2y[..n]);
        let (exs, eys, lsq) = (&c.ex[..n], &c.ey[..n], &c.length_sq[..n]);
        let (lefts, lines, segments) = (
            &mut self.agent_left[..n],
            &mut self.line_sq[..n],
            &mut self.segment_sq[..n],
        );
        for i in 0..n {
            let (ax, ay, ex, ey, length_sq) = (o1x[i], o1y[i], exs[i], eys[i], lsq[i]);
            let left = (ax - p.x) * ey - (ay - p.y) * ex;
            lefts[i] = left;
            lines[i] = left * left / length_sq;
            let r = ((p.x - ax) * ex + (p.y - ay) * ey) / length_sq;
            let to_a = (p.x - ax) * (p.x - ax) + (p.y - ay) * (p.y - ay);
            let (bx, by) = (o2x[i], o2y[i]);
            let to_b = (p.x - bx) * (p.x - bx) + (p.y - by) * (p.y - by);
            let (fx, fy) = (p.x - (ax + r * ex), p.y - (ay + r * ey));
            let to_foot = fx * fx + fy * fy;
            let inner = if r > 1.0 { to_b } else { to_foot };
            segments[i] = if r < 0.0 { to_a } else { inner };
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geom::Vec2;
    use crate::walls::Walls;
    use rand::{Rng, SeedableRng};

    fn preset(name: &str) -> Obstacles {
        let cfg = crate::config::preset(name);
        Obstacles::new(&Walls::new(&cfg.obstacles).unwrap().rings()).unwrap()
    }

    /// Overlapping random triangles, quadrilaterals and two-sided segments, either way round:
    /// partitions with many split edges and reflex corners.
    fn random_polygons(rng: &mut impl Rng) -> Obstacles {
        let polygons: Vec<Vec<Vec2>> = (0..rng.random_range(1..12))
            .map(|_| {
                let centre = Vec2::new(rng.random_range(-4.0..4.0), rng.random_range(-4.0..4.0));
                let (k, turn) = (
                    rng.random_range(2..5),
                    rng.random_range(0.0..std::f64::consts::TAU),
                );
                let sign = if rng.random_bool(0.8) { 1.0 } else { -1.0 };
                (0..k)
                    .map(|j| {
                        let angle = turn + sign * std::f64::consts::TAU * j as f64 / k as f64;
                        let r = rng.random_range(0.2..1.5);
                        centre + r * Vec2::new(angle.cos(), angle.sin())
                    })
                    .collect()
            })
            .collect();
        Obstacles::new(&polygons).unwrap()
    }

    /// From random places, at ranges that cut off anything from most of the partition to
    /// none of it, the query returns RVO2's walk's list bit for bit — distances, edges and
    /// the order of equal distances, which occur (two edges meeting at the nearest corner).
    #[test]
    fn the_query_is_rvo2s_walk_bit_for_bit() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(11);
        let mut scenes: Vec<Obstacles> = ["pillars", "random-convex", "doorway", "corridor"]
            .into_iter()
            .map(preset)
            .collect();
        scenes.extend((0..60).map(|_| random_polygons(&mut rng)));
        let (mut scratch, mut got, mut want) = (NeighbourScratch::default(), vec![], vec![]);
        let (mut ties, mut cut, mut lists) = (0, 0, 0);
        for obstacles in &scenes {
            for _ in 0..300 {
                let p = V::new(rng.random_range(-6.0..6.0), rng.random_range(-6.0..6.0));
                let range_m: f32 = [0.3, 1.0, 2.5, 5.3, 20.0][rng.random_range(0..5)];
                let range_sq = range_m * range_m;
                obstacles.neighbours(p, range_sq, &mut scratch, &mut got);
                obstacles.neighbours_by_walk(p, range_sq, &mut want);
                let bits = |l: &[(f32, usize)]| -> Vec<(u32, usize)> {
                    l.iter().map(|&(d, e)| (d.to_bits(), e)).collect()
                };
                assert_eq!(bits(&got), bits(&want), "at {p:?}, range {range_m} m");
                ties += want.windows(2).filter(|w| w[0].0 == w[1].0).count();
                cut += usize::from(scratch.cuts.iter().any(|&c| c != 0));
                lists += usize::from(!want.is_empty());
            }
        }
        assert!(
            ties > 100,
            "{ties} equal distances: the walk's order was barely tested"
        );
        assert!(cut > 100, "{cut} queries cut the walk short");
        assert!(lists > 5_000, "{lists} queries found an edge");
    }

    /// The walk's visit order, node against node, is what visiting every node near side
    /// first gives — for every pair, ancestors and descendants included.
    #[test]
    fn visit_order_is_the_walks() {
        // RVO2's recursion, over the partition's own links, never cut short.
        fn walk(splits: &[Split], lefts: &[f32], node: Option<usize>, order: &mut Vec<usize>) {
            let Some(node) = node else { return };
            let (l, r) = (splits[node].left, splits[node].right);
            let (near, far) = if lefts[node] >= 0.0 { (l, r) } else { (r, l) };
            walk(splits, lefts, near, order);
            order.push(node);
            walk(splits, lefts, far, order);
        }
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
        let mut scratch = NeighbourScratch::default();
        for _ in 0..40 {
            let obstacles = random_polygons(&mut rng);
            let c = &obstacles.columns;
            let p = V::new(rng.random_range(-6.0..6.0), rng.random_range(-6.0..6.0));
            scratch.resize(c.len());
            scratch.arithmetic(c, p);
            let mut order = Vec::new();
            walk(
                &obstacles.splits,
                &scratch.agent_left,
                obstacles.root,
                &mut order,
            );
            assert_eq!(order.len(), c.len());
            for (a, &i) in order.iter().enumerate() {
                for (b, &j) in order.iter().enumerate() {
                    if i != j {
                        let got = obstacles.visits_before(&scratch.agent_left, i, j);
                        assert_eq!(got, a < b, "nodes {i}, {j} at {p:?}");
                    }
                }
            }
        }
    }
}
