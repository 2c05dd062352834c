//! A bounding volume hierarchy over the scene's shapes (binned surface-area-heuristic splits),
//! with a brute-force `reference` the property tests compare against.

use crate::geometry::{Aabb, Ray, Shape, ShapeHit, V3};

const LEAF_SIZE: usize = 2;
const MAX_LEAF_SIZE: usize = 8;
const BINS: usize = 12;
const STACK_DEPTH: usize = 64;

#[derive(Clone, Copy, Debug)]
struct Node {
    bounds: Aabb,
    /// Leaf: first index into `order`; inner: index of the right child (the left is next).
    first_or_right: u32,
    /// Number of shapes in a leaf, 0 for an inner node.
    count: u32,
}

/// The hierarchy; it refers to shapes by index into the slice it was built from.
#[derive(Clone, Debug)]
pub struct Bvh {
    nodes: Vec<Node>,
    order: Vec<u32>,
}

impl Bvh {
    /// Builds the hierarchy over `shapes`.
    pub fn build(shapes: &[Shape]) -> Bvh {
        let bounds: Vec<Aabb> = shapes.iter().map(Shape::bounds).collect();
        let mut order: Vec<u32> = (0..shapes.len() as u32).collect();
        let mut nodes = Vec::with_capacity(2 * shapes.len() / LEAF_SIZE + 1);
        if !shapes.is_empty() {
            build_node(&bounds, &mut order, 0, shapes.len(), &mut nodes, 0);
        }
        Bvh { nodes, order }
    }

    /// The nearest hit with `t` in `(t_min, t_max)`: the shape's index and the hit.
    pub fn closest(
        &self,
        shapes: &[Shape],
        ray: &Ray,
        t_min: f32,
        t_max: f32,
    ) -> Option<(usize, ShapeHit)> {
        let mut best: Option<(usize, ShapeHit)> = None;
        self.walk(ray, t_max, |index, limit| {
            if let Some(hit) = shapes[index].intersect(ray, t_min, limit) {
                best = Some((index, hit));
                return Some(hit.t);
            }
            Some(limit)
        });
        best
    }

    /// Whether any shape is hit with `t` in `(t_min, t_max)`.
    pub fn occluded(&self, shapes: &[Shape], ray: &Ray, t_min: f32, t_max: f32) -> bool {
        let mut found = false;
        self.walk(ray, t_max, |index, limit| {
            found = shapes[index].intersect(ray, t_min, limit).is_some();
            (!found).then_some(limit)
        });
        found
    }

    /// Visits the shapes of the leaves the ray enters before `t_limit`; `visit(index, limit)`
    /// returns the new limit, or `None` to stop.
    fn walk(&self, ray: &Ray, mut t_limit: f32, mut visit: impl FnMut(usize, f32) -> Option<f32>) {
        if self.nodes.is_empty() {
            return;
        }
        let inverse: V3 = ray.direction.map(|v| 1.0 / v);
        let Some(root_entry) = self.nodes[0].bounds.entry(&ray.origin, &inverse, t_limit) else {
            return;
        };
        // Pending nodes with their entry distance; the nearer child is visited first.
        let mut stack = [(0u32, 0.0f32); STACK_DEPTH];
        stack[0] = (0, root_entry);
        let mut top = 1;
        while top > 0 {
            top -= 1;
            let (this, entry) = stack[top];
            if entry >= t_limit {
                continue;
            }
            let node = &self.nodes[this as usize];
            if node.count > 0 {
                let first = node.first_or_right as usize;
                for &index in &self.order[first..first + node.count as usize] {
                    match visit(index as usize, t_limit) {
                        Some(limit) => t_limit = limit,
                        None => return,
                    }
                }
                continue;
            }
            let children = [this + 1, node.first_or_right];
            let entries = children.map(|child| {
                self.nodes[child as usize]
                    .bounds
                    .entry(&ray.origin, &inverse, t_limit)
            });
            match entries {
                [Some(a), Some(b)] => {
                    let (near, far) = if a <= b {
                        ((children[0], a), (children[1], b))
                    } else {
                        ((children[1], b), (children[0], a))
                    };
                    stack[top] = far;
                    stack[top + 1] = near;
                    top += 2;
                }
                [Some(a), None] => {
                    stack[top] = (children[0], a);
                    top += 1;
                }
                [None, Some(b)] => {
                    stack[top] = (children[1], b);
                    top += 1;
                }
                [None, None] => {}
            }
        }
    }
}

fn build_node(
    bounds: &[Aabb],
    order: &mut [u32],
    start: usize,
    end: usize,
    nodes: &mut Vec<Node>,
    depth: usize,
) {
    let mut node_bounds = Aabb::empty();
    let mut centroids = Aabb::empty();
    for &index in &order[start..end] {
        let b = &bounds[index as usize];
        node_bounds = node_bounds.union(b);
        let c = b.centre();
        centroids = centroids.union(&Aabb { min: c, max: c });
    }
    let this = nodes.len();
    nodes.push(Node {
        bounds: node_bounds,
        first_or_right: start as u32,
        count: (end - start) as u32,
    });
    // The traversal stack holds at most one pending sibling per level.
    if end - start <= LEAF_SIZE || depth + 2 >= STACK_DEPTH {
        return;
    }
    let middle = sah_split(bounds, order, start, end, &node_bounds, &centroids);
    let Some(middle) = middle else {
        return;
    };
    build_node(bounds, order, start, middle, nodes, depth + 1);
    let right = nodes.len() as u32;
    build_node(bounds, order, middle, end, nodes, depth + 1);
    nodes[this].first_or_right = right;
    nodes[this].count = 0;
}

fn half_area(b: &Aabb) -> f32 {
    let e = (b.max - b.min).map(|v| v.max(0.0));
    e.x * e.y + e.y * e.z + e.z * e.x
}

/// Partitions `order[start..end]` at the cheapest of the binned SAH splits and returns the
/// split point, or `None` when a leaf is cheaper (and small enough).
fn sah_split(
    bounds: &[Aabb],
    order: &mut [u32],
    start: usize,
    end: usize,
    node_bounds: &Aabb,
    centroids: &Aabb,
) -> Option<usize> {
    let count = end - start;
    let extent = centroids.max - centroids.min;
    let bin_of = |index: u32, axis: usize| {
        let c = bounds[index as usize].centre()[axis];
        (((c - centroids.min[axis]) / extent[axis] * BINS as f32) as usize).min(BINS - 1)
    };
    let mut best: Option<(f32, usize, usize)> = None;
    for axis in 0..3 {
        if extent[axis] <= 0.0 {
            continue;
        }
        let mut bin_bounds = [Aabb::empty(); BINS];
        let mut bin_counts = [0usize; BINS];
        for &index in &order[start..end] {
            let bin = bin_of(index, axis);
            bin_bounds[bin] = bin_bounds[bin].union(&bounds[index as usize]);
            bin_counts[bin] += 1;
        }
        let mut right_cost = [0.0f32; BINS];
        let (mut acc, mut n) = (Aabb::empty(), 0);
        for bin in (1..BINS).rev() {
            acc = acc.union(&bin_bounds[bin]);
            n += bin_counts[bin];
            right_cost[bin] = if n > 0 {
                half_area(&acc) * n as f32
            } else {
                0.0
            };
        }
        let (mut acc, mut n) = (Aabb::empty(), 0);
        for split in 1..BINS {
            acc = acc.union(&bin_bounds[split - 1]);
            n += bin_counts[split - 1];
            if n == 0 || n == count {
                continue;
            }
            let cost = half_area(&acc) * n as f32 + right_cost[split];
            if best.is_none_or(|(b, _, _)| cost < b) {
                best = Some((cost, axis, split));
            }
        }
    }
    let (cost, axis, split) = best?;
    // One traversal step costs about one shape test.
    let leaf_cost = half_area(node_bounds) * count as f32;
    if count <= MAX_LEAF_SIZE && leaf_cost <= cost + half_area(node_bounds) {
        return None;
    }
    let slice = &mut order[start..end];
    let mut left = 0;
    for i in 0..slice.len() {
        if bin_of(slice[i], axis) < split {
            slice.swap(i, left);
            left += 1;
        }
    }
    Some(start + left)
}

/// Brute-force versions of the queries, the BVH's reference.
pub mod reference {
    use super::*;

    /// The nearest hit over all shapes.
    pub fn closest(
        shapes: &[Shape],
        ray: &Ray,
        t_min: f32,
        t_max: f32,
    ) -> Option<(usize, ShapeHit)> {
        let mut best: Option<(usize, ShapeHit)> = None;
        for (index, shape) in shapes.iter().enumerate() {
            let limit = best.map_or(t_max, |(_, hit)| hit.t);
            if let Some(hit) = shape.intersect(ray, t_min, limit) {
                best = Some((index, hit));
            }
        }
        best
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::cylinder_between;
    use proptest::prelude::*;

    fn scene(seed: u64, count: usize) -> Vec<Shape> {
        let mut rng = crate::random::Rng::new(seed);
        (0..count)
            .map(|i| {
                let c = V3::new(
                    rng.range(-20.0, 20.0),
                    rng.range(-20.0, 20.0),
                    rng.range(0.0, 5.0),
                );
                match i % 3 {
                    0 => Shape::Sphere {
                        centre: c,
                        radius: rng.range(0.1, 2.0),
                    },
                    1 => Shape::cuboid(
                        c,
                        V3::new(
                            rng.range(0.1, 2.0),
                            rng.range(0.1, 2.0),
                            rng.range(0.1, 2.0),
                        ),
                        rng.range(-3.0, 3.0),
                    ),
                    _ => cylinder_between(c, c + V3::new(0.3, rng.range(-1.0, 1.0), 2.0), 0.2),
                }
            })
            .collect()
    }

    proptest! {
        #[test]
        fn bvh_finds_the_reference_hit(
            seed in 0u64..1000,
            count in prop::sample::select(vec![1usize, 4, 5, 7, 63, 65, 200]),
            dx in -1.0f32..1.0, dy in -1.0f32..1.0, dz in -0.5f32..0.5,
        ) {
            let shapes = scene(seed, count);
            let bvh = Bvh::build(&shapes);
            let direction = V3::new(dx, dy, dz);
            prop_assume!(direction.norm() > 0.1);
            let ray = Ray { origin: V3::new(0.0, 0.0, 1.5), direction: direction.normalize() };
            let fast = bvh.closest(&shapes, &ray, 1e-4, 1e4);
            let slow = reference::closest(&shapes, &ray, 1e-4, 1e4);
            prop_assert_eq!(fast.map(|h| h.0), slow.map(|h| h.0));
            if let (Some(a), Some(b)) = (fast, slow) {
                prop_assert!((a.1.t - b.1.t).abs() < 1e-4);
                prop_assert!(bvh.occluded(&shapes, &ray, 1e-4, a.1.t + 1e-3));
                prop_assert!(!bvh.occluded(&shapes, &ray, 1e-4, a.1.t - 1e-3));
            } else {
                prop_assert!(!bvh.occluded(&shapes, &ray, 1e-4, 1e4));
            }
        }
    }

    #[test]
    fn empty_scene_hits_nothing() {
        let bvh = Bvh::build(&[]);
        let ray = Ray {
            origin: V3::zeros(),
            direction: V3::x(),
        };
        assert!(bvh.closest(&[], &ray, 0.0, 1.0).is_none());
    }
}
