//! Analytic primitives and their ray intersections, in world coordinates (metres; x, y on the
//! ground, z up).

use nalgebra::Vector3;

/// A 3-vector of metres or a direction.
pub type V3 = Vector3<f32>;

/// A ray `origin + t · direction`, `direction` of unit length.
#[derive(Clone, Copy, Debug)]
pub struct Ray {
    /// Start point.
    pub origin: V3,
    /// Unit direction.
    pub direction: V3,
}

/// The nearest intersection with one primitive.
#[derive(Clone, Copy, Debug)]
pub struct ShapeHit {
    /// Ray parameter (distance along the ray).
    pub t: f32,
    /// Outward surface normal, unit length.
    pub normal: V3,
}

/// An axis-aligned bounding box.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Aabb {
    /// Lower corner.
    pub min: V3,
    /// Upper corner.
    pub max: V3,
}

impl Aabb {
    /// The box containing nothing.
    pub fn empty() -> Aabb {
        Aabb {
            min: V3::repeat(f32::INFINITY),
            max: V3::repeat(f32::NEG_INFINITY),
        }
    }

    /// The smallest box containing both.
    pub fn union(&self, other: &Aabb) -> Aabb {
        Aabb {
            min: self.min.inf(&other.min),
            max: self.max.sup(&other.max),
        }
    }

    /// The box's centre.
    pub fn centre(&self) -> V3 {
        (self.min + self.max) * 0.5
    }

    /// Entry distance of a ray (given its component-wise inverse direction) into the box if it
    /// enters before `t_max`.
    pub fn entry(&self, origin: &V3, inverse_direction: &V3, t_max: f32) -> Option<f32> {
        // Plain comparisons (one instruction each, unlike `f32::min`): a NaN (0 · inf, a ray in
        // a slab's plane) compares false and leaves the interval unchanged.
        let mut t0 = 0.0f32;
        let mut t1 = t_max;
        for axis in 0..3 {
            let a = (self.min[axis] - origin[axis]) * inverse_direction[axis];
            let b = (self.max[axis] - origin[axis]) * inverse_direction[axis];
            let (near, far) = if a < b { (a, b) } else { (b, a) };
            t0 = if near > t0 { near } else { t0 };
            t1 = if far < t1 { far } else { t1 };
        }
        (t0 <= t1).then_some(t0)
    }
}

/// A solid the scene is made of.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Shape {
    /// A ball.
    Sphere {
        /// Centre.
        centre: V3,
        /// Radius.
        radius: f32,
    },
    /// A capped cylinder from `base` along the unit `axis` for `length`.
    Cylinder {
        /// Centre of the first cap.
        base: V3,
        /// Unit axis.
        axis: V3,
        /// Length along the axis.
        length: f32,
        /// Radius.
        radius: f32,
    },
    /// A box rotated about the vertical axis (made by [`Shape::cuboid`]).
    Box {
        /// Centre.
        centre: V3,
        /// Half extents along the box's own axes (forward, left, up).
        half: V3,
        /// Cosine of the rotation about z (0 rad: the box's forward axis is world x).
        cos_yaw: f32,
        /// Sine of the rotation about z.
        sin_yaw: f32,
    },
    /// A vertical truncated cone (traffic cones): radius `bottom_radius` at `base.z`, `top_radius`
    /// at `base.z + height`.
    Frustum {
        /// Centre of the bottom disc.
        base: V3,
        /// Height.
        height: f32,
        /// Radius at the bottom.
        bottom_radius: f32,
        /// Radius at the top.
        top_radius: f32,
    },
}

/// A cylinder between two points.
pub fn cylinder_between(a: V3, b: V3, radius: f32) -> Shape {
    let span = b - a;
    let length = span.norm().max(1e-4);
    Shape::Cylinder {
        base: a,
        axis: span / length,
        length,
        radius,
    }
}

fn nearest_positive(a: f32, b: f32, c: f32, t_min: f32) -> [Option<f32>; 2] {
    if a.abs() < 1e-12 {
        return [None, None];
    }
    let discriminant = b * b - 4.0 * a * c;
    if discriminant < 0.0 {
        return [None, None];
    }
    let root = discriminant.sqrt();
    let (t0, t1) = ((-b - root) / (2.0 * a), (-b + root) / (2.0 * a));
    let (t0, t1) = if t0 <= t1 { (t0, t1) } else { (t1, t0) };
    [(t0 > t_min).then_some(t0), (t1 > t_min).then_some(t1)]
}

fn closer(best: Option<ShapeHit>, t: f32, normal: V3) -> Option<ShapeHit> {
    match best {
        Some(hit) if hit.t <= t => Some(hit),
        _ => Some(ShapeHit { t, normal }),
    }
}

impl Shape {
    /// A box with half extents `half` (forward, left, up) turned by `yaw` radians about z.
    pub fn cuboid(centre: V3, half: V3, yaw: f32) -> Shape {
        let (sin_yaw, cos_yaw) = yaw.sin_cos();
        Shape::Box {
            centre,
            half,
            cos_yaw,
            sin_yaw,
        }
    }

    /// The bounding box.
    pub fn bounds(&self) -> Aabb {
        match *self {
            Shape::Sphere { centre, radius } => Aabb {
                min: centre - V3::repeat(radius),
                max: centre + V3::repeat(radius),
            },
            Shape::Cylinder {
                base,
                axis,
                length,
                radius,
            } => {
                let end = base + axis * length;
                // Extent of the cap discs along each world axis.
                let extent = V3::from_fn(|i, _| radius * (1.0 - axis[i] * axis[i]).max(0.0).sqrt());
                Aabb {
                    min: base.inf(&end) - extent,
                    max: base.sup(&end) + extent,
                }
            }
            Shape::Box {
                centre,
                half,
                cos_yaw: c,
                sin_yaw: s,
            } => {
                let ex = (half.x * c).abs() + (half.y * s).abs();
                let ey = (half.x * s).abs() + (half.y * c).abs();
                let extent = V3::new(ex, ey, half.z);
                Aabb {
                    min: centre - extent,
                    max: centre + extent,
                }
            }
            Shape::Frustum {
                base,
                height,
                bottom_radius,
                top_radius,
            } => {
                let r = bottom_radius.max(top_radius);
                Aabb {
                    min: base - V3::new(r, r, 0.0),
                    max: base + V3::new(r, r, height),
                }
            }
        }
    }

    /// The nearest intersection with `t` in `(t_min, t_max)`.
    pub fn intersect(&self, ray: &Ray, t_min: f32, t_max: f32) -> Option<ShapeHit> {
        // Solve from the ray's point nearest the shape: the quadratics of thin shapes seen from
        // far away lose all precision in f32 otherwise.
        let anchor = match *self {
            Shape::Sphere { centre, .. } => centre,
            Shape::Cylinder { base, .. } | Shape::Frustum { base, .. } => base,
            Shape::Box { .. } => ray.origin,
        };
        let shift = (anchor - ray.origin).dot(&ray.direction);
        let near = Ray {
            origin: ray.origin + ray.direction * shift,
            direction: ray.direction,
        };
        let hit = self.intersect_from(&near, t_min - shift)?;
        let t = hit.t + shift;
        (t > t_min && t < t_max).then_some(ShapeHit { t, ..hit })
    }

    fn intersect_from(&self, ray: &Ray, t_min: f32) -> Option<ShapeHit> {
        match *self {
            Shape::Sphere { centre, radius } => {
                let oc = ray.origin - centre;
                let b = oc.dot(&ray.direction);
                let c = oc.norm_squared() - radius * radius;
                let discriminant = b * b - c;
                if discriminant < 0.0 {
                    return None;
                }
                let root = discriminant.sqrt();
                let t = if -b - root > t_min {
                    -b - root
                } else {
                    -b + root
                };
                (t > t_min).then(|| ShapeHit {
                    t,
                    normal: (oc + ray.direction * t) / radius,
                })
            }
            Shape::Cylinder {
                base,
                axis,
                length,
                radius,
            } => {
                let oc = ray.origin - base;
                let d_along = ray.direction.dot(&axis);
                let o_along = oc.dot(&axis);
                let d_perp = ray.direction - axis * d_along;
                let o_perp = oc - axis * o_along;
                let mut best = None;
                let roots = nearest_positive(
                    d_perp.norm_squared(),
                    2.0 * d_perp.dot(&o_perp),
                    o_perp.norm_squared() - radius * radius,
                    t_min,
                );
                for t in roots.into_iter().flatten() {
                    let h = o_along + t * d_along;
                    if (0.0..=length).contains(&h) {
                        best = closer(best, t, (o_perp + d_perp * t) / radius);
                        break;
                    }
                }
                if d_along.abs() > 1e-9 {
                    for (cap, normal) in [(0.0, -axis), (length, axis)] {
                        let t = (cap - o_along) / d_along;
                        if t > t_min && (o_perp + d_perp * t).norm_squared() <= radius * radius {
                            best = closer(best, t, normal);
                        }
                    }
                }
                best
            }
            Shape::Box {
                centre,
                half,
                cos_yaw: c,
                sin_yaw: s,
            } => {
                let rel = ray.origin - centre;
                // World to box frame: rotate by -yaw.
                let o = V3::new(c * rel.x + s * rel.y, -s * rel.x + c * rel.y, rel.z);
                let d = V3::new(
                    c * ray.direction.x + s * ray.direction.y,
                    -s * ray.direction.x + c * ray.direction.y,
                    ray.direction.z,
                );
                let mut t_near = f32::NEG_INFINITY;
                let mut t_far = f32::INFINITY;
                let mut near_axis = 0;
                let mut near_sign = 1.0f32;
                let mut far_axis = 0;
                let mut far_sign = 1.0f32;
                for axis in 0..3 {
                    if d[axis].abs() < 1e-12 {
                        if o[axis].abs() > half[axis] {
                            return None;
                        }
                        continue;
                    }
                    let inv = 1.0 / d[axis];
                    let a = (-half[axis] - o[axis]) * inv;
                    let b = (half[axis] - o[axis]) * inv;
                    let (near, far, sign) = if a < b { (a, b, -1.0) } else { (b, a, 1.0) };
                    if near > t_near {
                        t_near = near;
                        near_axis = axis;
                        near_sign = sign;
                    }
                    if far < t_far {
                        t_far = far;
                        far_axis = axis;
                        far_sign = -sign;
                    }
                }
                if t_near > t_far {
                    return None;
                }
                let (t, axis, sign) = if t_near > t_min {
                    (t_near, near_axis, near_sign)
                } else {
                    (t_far, far_axis, far_sign)
                };
                if t <= t_min {
                    return None;
                }
                let mut local = V3::zeros();
                local[axis] = sign;
                let normal = V3::new(
                    c * local.x - s * local.y,
                    s * local.x + c * local.y,
                    local.z,
                );
                Some(ShapeHit { t, normal })
            }
            Shape::Frustum {
                base,
                height,
                bottom_radius,
                top_radius,
            } => {
                let slope = (top_radius - bottom_radius) / height;
                let o = ray.origin - base;
                let d = ray.direction;
                // Radius along the ray: a + b·t.
                let a = bottom_radius + slope * o.z;
                let b = slope * d.z;
                let mut best = None;
                let roots = nearest_positive(
                    d.x * d.x + d.y * d.y - b * b,
                    2.0 * (o.x * d.x + o.y * d.y - a * b),
                    o.x * o.x + o.y * o.y - a * a,
                    t_min,
                );
                for t in roots.into_iter().flatten() {
                    let z = o.z + t * d.z;
                    let radius = a + b * t;
                    if (0.0..=height).contains(&z) && radius > 0.0 {
                        let p = o + d * t;
                        best = closer(best, t, V3::new(p.x, p.y, -slope * radius).normalize());
                        break;
                    }
                }
                if d.z.abs() > 1e-9 {
                    for (z, radius, normal) in [
                        (0.0, bottom_radius, -V3::z()),
                        (height, top_radius, V3::z()),
                    ] {
                        let t = (z - o.z) / d.z;
                        let p = o + d * t;
                        if t > t_min && p.x * p.x + p.y * p.y <= radius * radius {
                            best = closer(best, t, normal);
                        }
                    }
                }
                best
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn ray(origin: [f32; 3], direction: [f32; 3]) -> Ray {
        Ray {
            origin: V3::from(origin),
            direction: V3::from(direction).normalize(),
        }
    }

    #[test]
    fn sphere_box_cylinder_frustum_hit_where_expected() {
        let r = ray([0.0, 0.0, 1.0], [1.0, 0.0, 0.0]);
        let sphere = Shape::Sphere {
            centre: V3::new(10.0, 0.0, 1.0),
            radius: 2.0,
        };
        let hit = sphere.intersect(&r, 0.0, 100.0).unwrap();
        assert!((hit.t - 8.0).abs() < 1e-5);
        assert!((hit.normal - V3::new(-1.0, 0.0, 0.0)).norm() < 1e-5);

        let rotated = Shape::cuboid(
            V3::new(10.0, 0.0, 1.0),
            V3::new(2.0, 1.0, 1.0),
            std::f32::consts::FRAC_PI_2,
        );
        // Rotated by 90°, the box's 1 m half-width faces the ray.
        let hit = rotated.intersect(&r, 0.0, 100.0).unwrap();
        assert!((hit.t - 9.0).abs() < 1e-5, "{}", hit.t);
        assert!((hit.normal - V3::new(-1.0, 0.0, 0.0)).norm() < 1e-5);

        let pole = cylinder_between(V3::new(5.0, 0.0, 0.0), V3::new(5.0, 0.0, 3.0), 0.5);
        let hit = pole.intersect(&r, 0.0, 100.0).unwrap();
        assert!((hit.t - 4.5).abs() < 1e-5);

        let cone = Shape::Frustum {
            base: V3::new(5.0, 0.0, 0.0),
            height: 2.0,
            bottom_radius: 1.0,
            top_radius: 0.0,
        };
        // At z = 1 the cone's radius is 0.5.
        let hit = cone.intersect(&r, 0.0, 100.0).unwrap();
        assert!((hit.t - 4.5).abs() < 1e-4, "{}", hit.t);
        assert!(cone.intersect(&r, 0.0, 4.0).is_none());
    }

    #[test]
    fn thin_cylinder_seen_from_far_has_a_unit_normal() {
        // Found by `hits_lie_in_bounds`: solving from the ray's origin 20 m away lost the
        // normal's precision in f32.
        let pole = Shape::Cylinder {
            base: V3::new(1.0889366, -0.30593464, 0.0),
            axis: V3::new(-0.95231545, 0.30511525, 0.0),
            length: 1.8683884,
            radius: 0.1,
        };
        let direction = V3::new(0.0, -0.55177945, -0.48441124).normalize();
        let centre = pole.bounds().centre();
        let r = Ray {
            origin: centre - direction * 20.0,
            direction,
        };
        let hit = pole.intersect(&r, 0.0, 100.0).unwrap();
        assert!(
            (hit.normal.norm() - 1.0).abs() < 1e-4,
            "{}",
            hit.normal.norm()
        );
    }

    fn shapes() -> impl Strategy<Value = Shape> {
        let v = || (-3.0f32..3.0, -3.0f32..3.0, -3.0f32..3.0);
        prop_oneof![
            (v(), 0.1f32..2.0).prop_map(|((x, y, z), radius)| Shape::Sphere {
                centre: V3::new(x, y, z),
                radius
            }),
            (v(), v(), 0.1f32..1.0).prop_filter_map("degenerate", |(a, b, r)| {
                let (a, b) = (V3::new(a.0, a.1, a.2), V3::new(b.0, b.1, b.2));
                ((b - a).norm() > 0.1).then(|| cylinder_between(a, b, r))
            }),
            (v(), (0.1f32..2.0, 0.1f32..2.0, 0.1f32..2.0), -3.0f32..3.0).prop_map(
                |((x, y, z), (hx, hy, hz), yaw)| Shape::cuboid(
                    V3::new(x, y, z),
                    V3::new(hx, hy, hz),
                    yaw
                )
            ),
            (v(), 0.1f32..2.0, 0.1f32..1.0, 0.0f32..1.0).prop_map(
                |((x, y, z), height, bottom_radius, top_radius)| Shape::Frustum {
                    base: V3::new(x, y, z),
                    height,
                    bottom_radius,
                    top_radius
                }
            ),
        ]
    }

    proptest! {
        // A ray aimed at the bounds' centre from outside hits, inside the bounds, with an
        // outward unit normal.
        #[test]
        fn hits_lie_in_bounds(shape in shapes(), dx in -1.0f32..1.0, dy in -1.0f32..1.0, dz in -1.0f32..1.0) {
            let direction = V3::new(dx, dy, dz);
            prop_assume!(direction.norm() > 0.1);
            let direction = direction.normalize();
            let bounds = shape.bounds();
            let origin = bounds.centre() - direction * 20.0;
            let r = Ray { origin, direction };
            // The bounds' centre is inside every one of these solids, so the ray must hit.
            let hit = shape.intersect(&r, 0.0, 100.0);
            prop_assert!(hit.is_some());
            let hit = hit.unwrap();
            let p = origin + direction * hit.t;
            for axis in 0..3 {
                prop_assert!(p[axis] >= bounds.min[axis] - 1e-3 && p[axis] <= bounds.max[axis] + 1e-3);
            }
            prop_assert!((hit.normal.norm() - 1.0).abs() < 1e-3);
            // The normal faces the incoming ray at the entry point.
            prop_assert!(hit.normal.dot(&direction) <= 1e-3);
            let inv = direction.map(|v| 1.0 / v);
            prop_assert!(bounds.entry(&origin, &inv, 100.0).is_some());
        }
    }
}
