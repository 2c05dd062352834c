//! Object models composed of primitives, at realistic sizes: cars, persons, cycles, barriers and
//! the background structure (buildings, trees, poles, fences).

use crate::geometry::{Shape, V3, cylinder_between};
use crate::world::{Class, Material, Rgb, Surface, WorldBuilder};

/// Where an object stands: its ground point and heading (radians from world x towards y).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Placement {
    /// Ground point under the object's centre.
    pub origin: V3,
    /// Heading of the object's forward axis.
    pub yaw: f32,
}

impl Placement {
    /// The world point `forward` ahead, `left` to the left and `up` above the origin.
    pub fn at(&self, forward: f32, left: f32, up: f32) -> V3 {
        let (s, c) = self.yaw.sin_cos();
        self.origin + V3::new(c * forward - s * left, s * forward + c * left, up)
    }

    /// The forward unit vector.
    pub fn forward(&self) -> V3 {
        V3::new(self.yaw.cos(), self.yaw.sin(), 0.0)
    }

    /// The left unit vector.
    pub fn left(&self) -> V3 {
        V3::new(-self.yaw.sin(), self.yaw.cos(), 0.0)
    }
}

/// Adds shapes of one object: every part shares the class and the texture frame.
struct Parts<'a> {
    builder: &'a mut WorldBuilder,
    class: Class,
    at: Placement,
}

impl Parts<'_> {
    fn add(&mut self, shape: Shape, material: Material) {
        self.builder.push(
            shape,
            Surface {
                class: self.class,
                material,
                origin: self.at.origin,
                yaw: self.at.yaw,
            },
        );
    }

    /// A box in the object's frame: centre `(forward, left, up)`, half extents.
    fn cuboid(&mut self, centre: [f32; 3], half: [f32; 3], material: Material) {
        let shape = Shape::cuboid(
            self.at.at(centre[0], centre[1], centre[2]),
            V3::from(half),
            self.at.yaw,
        );
        self.add(shape, material);
    }

    /// A cylinder between two points of the object's frame.
    fn rod(&mut self, a: [f32; 3], b: [f32; 3], radius: f32, material: Material) {
        let shape = cylinder_between(
            self.at.at(a[0], a[1], a[2]),
            self.at.at(b[0], b[1], b[2]),
            radius,
        );
        self.add(shape, material);
    }

    fn ball(&mut self, centre: [f32; 3], radius: f32, material: Material) {
        let shape = Shape::Sphere {
            centre: self.at.at(centre[0], centre[1], centre[2]),
            radius,
        };
        self.add(shape, material);
    }

    /// A wheel: a short cylinder across the object at `(forward, left, up)`.
    fn wheel(&mut self, centre: [f32; 3], radius: f32, width: f32) {
        let [f, l, u] = centre;
        self.rod(
            [f, l - width / 2.0, u],
            [f, l + width / 2.0, u],
            radius,
            Material::Rubber,
        );
    }
}

/// A car's proportions and paint.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct CarStyle {
    /// Overall length, metres.
    pub length: f32,
    /// Overall width.
    pub width: f32,
    /// Height of the lower body (below the windows).
    pub body_height: f32,
    /// Height of the cabin (windows and roof).
    pub cabin_height: f32,
    /// Cabin length as a fraction of the car's.
    pub cabin_fraction: f32,
    /// Cabin centre's offset backwards from the car's centre, metres.
    pub cabin_setback: f32,
    /// Wheel radius.
    pub wheel_radius: f32,
    /// Paint colour.
    pub paint: Rgb,
}

/// A car (or van) with its centre at `at`.
pub fn car(builder: &mut WorldBuilder, at: Placement, style: &CarStyle) {
    let mut parts = Parts {
        builder,
        class: Class::Car,
        at,
    };
    let clearance = style.wheel_radius * 0.9;
    let (half_l, half_w) = (style.length / 2.0, style.width / 2.0);
    let body_top = clearance + style.body_height;
    let paint = Material::Paint(style.paint);
    parts.cuboid(
        [0.0, 0.0, clearance + style.body_height / 2.0],
        [half_l, half_w, style.body_height / 2.0],
        paint,
    );
    let cabin_half = style.length * style.cabin_fraction / 2.0;
    parts.cuboid(
        [
            -style.cabin_setback,
            0.0,
            body_top + style.cabin_height * 0.45,
        ],
        [cabin_half, half_w * 0.9, style.cabin_height * 0.45],
        Material::Glass,
    );
    parts.cuboid(
        [
            -style.cabin_setback,
            0.0,
            body_top + style.cabin_height * 0.95,
        ],
        [cabin_half * 0.92, half_w * 0.88, style.cabin_height * 0.05],
        paint,
    );
    let axle = half_l - (0.18 * style.length).max(0.7);
    for f in [-axle, axle] {
        for side in [-1.0, 1.0] {
            parts.wheel(
                [f, side * (half_w - 0.14), style.wheel_radius],
                style.wheel_radius,
                0.24,
            );
        }
    }
    for side in [-1.0, 1.0] {
        let lamp_up = clearance + style.body_height * 0.7;
        parts.cuboid(
            [half_l + 0.01, side * (half_w - 0.2), lamp_up],
            [0.02, 0.14, 0.06],
            Material::Plastic([0.85, 0.85, 0.75]),
        );
        parts.cuboid(
            [-half_l - 0.01, side * (half_w - 0.2), lamp_up],
            [0.02, 0.14, 0.06],
            Material::Plastic([0.6, 0.03, 0.02]),
        );
    }
}

/// A person's build and clothes.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct PersonStyle {
    /// Standing height, metres.
    pub height: f32,
    /// Width factor around 1.
    pub build: f32,
    /// Skin colour.
    pub skin: Rgb,
    /// Shirt or jacket colour.
    pub shirt: Rgb,
    /// Trousers or skirt colour.
    pub trousers: Rgb,
    /// Hair colour.
    pub hair: Rgb,
}

/// A standing (`stride_phase = None`) or walking person with their feet at `at`.
pub fn person(
    builder: &mut WorldBuilder,
    at: Placement,
    style: &PersonStyle,
    stride_phase: Option<f32>,
) {
    let mut parts = Parts {
        builder,
        class: Class::Person,
        at,
    };
    let h = style.height;
    let w = style.build;
    let swing = stride_phase.map_or(0.0, |phase| 0.45 * phase.sin());
    let hip = 0.52 * h;
    let shoulder = 0.81 * h;
    let leg = hip - 0.02;
    for (side, angle) in [(-1.0f32, swing), (1.0, -swing)] {
        let lateral = side * 0.09 * w;
        parts.rod(
            [0.0, lateral, hip],
            [leg * angle.sin(), lateral, hip - leg * angle.cos()],
            0.068 * w,
            Material::Cloth(style.trousers),
        );
        let arm = 0.35 * h;
        let lateral = side * (0.2 * w + 0.045);
        parts.rod(
            [0.0, lateral, shoulder],
            [
                -arm * (0.8 * angle).sin(),
                lateral * 1.05,
                shoulder - arm * (0.8 * angle).cos(),
            ],
            0.045 * w,
            Material::Cloth(style.shirt),
        );
    }
    parts.cuboid(
        [0.0, 0.0, (hip + shoulder) / 2.0 + 0.02],
        [0.11 * w, 0.2 * w, (shoulder - hip) / 2.0 + 0.02],
        Material::Cloth(style.shirt),
    );
    parts.rod(
        [0.0, 0.0, shoulder],
        [0.0, 0.0, 0.88 * h],
        0.05,
        Material::Skin(style.skin),
    );
    let head = 0.065 * h;
    parts.ball([0.0, 0.0, 0.935 * h], head, Material::Skin(style.skin));
    parts.ball(
        [-0.012, 0.0, 0.935 * h + 0.014],
        head * 0.98,
        Material::Hair(style.hair),
    );
}

/// A rider seated at `seat` (object frame of `at`) with hands on `grip` (forward, half-spread,
/// up) and feet on `feet` (forward, up).
fn rider(
    parts: &mut Parts<'_>,
    style: &PersonStyle,
    seat: [f32; 2],
    grip: [f32; 3],
    feet: [f32; 2],
) {
    let class = parts.class;
    parts.class = Class::Person;
    let h = style.height;
    let w = style.build;
    let [sf, su] = seat;
    let torso = 0.3 * h;
    let lean = 0.35f32;
    let shoulder = [sf + torso * lean.sin(), su + 0.05 + torso * lean.cos()];
    parts.rod(
        [sf, 0.0, su + 0.05],
        [shoulder[0], 0.0, shoulder[1]],
        0.15 * w,
        Material::Cloth(style.shirt),
    );
    for side in [-1.0f32, 1.0] {
        let knee = [sf + 0.24 * h, side * 0.12 * w, su + 0.08];
        parts.rod(
            [sf, side * 0.1 * w, su + 0.04],
            knee,
            0.07 * w,
            Material::Cloth(style.trousers),
        );
        parts.rod(
            knee,
            [feet[0], side * 0.14 * w, feet[1]],
            0.055 * w,
            Material::Cloth(style.trousers),
        );
        parts.rod(
            [shoulder[0], side * 0.19 * w, shoulder[1] - 0.04],
            [grip[0], side * grip[1], grip[2]],
            0.045 * w,
            Material::Cloth(style.shirt),
        );
    }
    let head = 0.065 * h;
    let head_centre = [shoulder[0] + 0.04, 0.0, shoulder[1] + 0.13 * h];
    parts.ball(head_centre, head, Material::Skin(style.skin));
    parts.ball(
        [head_centre[0] - 0.012, 0.0, head_centre[2] + 0.014],
        head * 0.98,
        Material::Hair(style.hair),
    );
    parts.class = class;
}

/// A bicycle (class cycle) with an optional rider (class person).
pub fn bicycle(
    builder: &mut WorldBuilder,
    at: Placement,
    frame: Rgb,
    rider_style: Option<&PersonStyle>,
) {
    let mut parts = Parts {
        builder,
        class: Class::Cycle,
        at,
    };
    let r = 0.34;
    parts.wheel([-0.52, 0.0, r], r, 0.04);
    parts.wheel([0.52, 0.0, r], r, 0.04);
    let metal = Material::Metal(frame);
    let rear = [-0.52, 0.0, r];
    let front = [0.52, 0.0, r];
    let crank = [-0.04, 0.0, 0.3];
    let seat = [-0.2, 0.0, 0.86];
    let head = [0.38, 0.0, 0.9];
    for (a, b) in [
        (rear, crank),
        (crank, seat),
        (seat, head),
        (head, crank),
        (head, front),
        (seat, rear),
    ] {
        parts.rod(a, b, 0.022, metal);
    }
    parts.rod([0.38, -0.25, 1.0], [0.38, 0.25, 1.0], 0.018, metal);
    parts.rod(head, [0.38, 0.0, 1.0], 0.02, metal);
    parts.cuboid(
        [-0.2, 0.0, 0.89],
        [0.12, 0.06, 0.025],
        Material::Plastic([0.05, 0.05, 0.05]),
    );
    if let Some(style) = rider_style {
        rider(
            &mut parts,
            style,
            [-0.2, 0.9],
            [0.38, 0.22, 1.0],
            [-0.02, 0.25],
        );
    }
}

/// A motorcycle (class cycle) with an optional rider (class person).
pub fn motorcycle(
    builder: &mut WorldBuilder,
    at: Placement,
    paint: Rgb,
    rider_style: Option<&PersonStyle>,
) {
    let mut parts = Parts {
        builder,
        class: Class::Cycle,
        at,
    };
    let r = 0.31;
    parts.wheel([-0.7, 0.0, r], r, 0.13);
    parts.wheel([0.7, 0.0, r], r, 0.12);
    parts.cuboid(
        [0.0, 0.0, 0.55],
        [0.5, 0.16, 0.18],
        Material::Metal([0.3, 0.3, 0.32]),
    );
    parts.cuboid([0.22, 0.0, 0.82], [0.22, 0.14, 0.1], Material::Paint(paint));
    parts.cuboid(
        [-0.3, 0.0, 0.8],
        [0.3, 0.14, 0.05],
        Material::Plastic([0.04, 0.04, 0.04]),
    );
    parts.cuboid(
        [-0.62, 0.0, 0.72],
        [0.18, 0.1, 0.08],
        Material::Paint(paint),
    );
    parts.rod(
        [0.7, 0.0, r],
        [0.5, 0.0, 1.0],
        0.035,
        Material::Metal([0.7, 0.7, 0.7]),
    );
    parts.rod(
        [0.5, -0.35, 1.0],
        [0.5, 0.35, 1.0],
        0.02,
        Material::Metal([0.2, 0.2, 0.2]),
    );
    parts.rod(
        [-0.5, -0.2, 0.35],
        [0.3, -0.2, 0.3],
        0.045,
        Material::Metal([0.75, 0.75, 0.75]),
    );
    if let Some(style) = rider_style {
        rider(
            &mut parts,
            style,
            [-0.25, 0.86],
            [0.48, 0.3, 1.0],
            [0.05, 0.3],
        );
    }
}

/// A traffic cone.
pub fn cone(builder: &mut WorldBuilder, at: Placement) {
    let mut parts = Parts {
        builder,
        class: Class::Barrier,
        at,
    };
    parts.cuboid(
        [0.0, 0.0, 0.015],
        [0.19, 0.19, 0.015],
        Material::Plastic([0.1, 0.1, 0.1]),
    );
    let shape = Shape::Frustum {
        base: at.origin + V3::new(0.0, 0.0, 0.03),
        height: 0.68,
        bottom_radius: 0.15,
        top_radius: 0.03,
    };
    parts.add(shape, Material::Cone);
}

/// A 2 m jersey barrier segment, concrete or red/white plastic.
pub fn jersey_barrier(builder: &mut WorldBuilder, at: Placement, plastic: bool) {
    let mut parts = Parts {
        builder,
        class: Class::Barrier,
        at,
    };
    let material = if plastic {
        Material::Striped([0.75, 0.05, 0.03], [0.8, 0.8, 0.78])
    } else {
        Material::Concrete
    };
    parts.cuboid([0.0, 0.0, 0.12], [1.0, 0.3, 0.12], material);
    parts.cuboid([0.0, 0.0, 0.5], [1.0, 0.12, 0.28], material);
}

/// A boom gate across `span` metres to the object's left.
pub fn gate(builder: &mut WorldBuilder, at: Placement, span: f32) {
    let mut parts = Parts {
        builder,
        class: Class::Barrier,
        at,
    };
    let metal = Material::Metal([0.6, 0.6, 0.6]);
    parts.cuboid([0.0, 0.0, 0.55], [0.15, 0.15, 0.55], metal);
    parts.rod([0.0, span, 0.0], [0.0, span, 0.9], 0.05, metal);
    // The boom's stripes run along the object's forward axis: turn the frame by 90°.
    let boom_at = Placement {
        origin: at.origin,
        yaw: at.yaw + std::f32::consts::FRAC_PI_2,
    };
    let mut boom = Parts {
        builder: parts.builder,
        class: Class::Barrier,
        at: boom_at,
    };
    boom.rod(
        [0.0, 0.0, 0.95],
        [span, 0.0, 0.95],
        0.045,
        Material::Striped([0.8, 0.05, 0.03], [0.85, 0.85, 0.85]),
    );
}

/// A guardrail segment of `length` metres along the object's forward axis with a post at
/// its start.
pub fn guardrail(builder: &mut WorldBuilder, at: Placement, length: f32) {
    let mut parts = Parts {
        builder,
        class: Class::Barrier,
        at,
    };
    let metal = Material::Metal([0.55, 0.56, 0.58]);
    parts.cuboid([0.0, -0.12, 0.38], [0.05, 0.05, 0.38], metal);
    parts.cuboid(
        [length / 2.0, 0.0, 0.6],
        [length / 2.0 + 0.02, 0.03, 0.16],
        metal,
    );
}

/// A building block: `length` along the road, `depth` away from it, `height` tall, its near face
/// centred on `at`.
pub fn building(builder: &mut WorldBuilder, at: Placement, size: [f32; 3], material: Material) {
    let mut parts = Parts {
        builder,
        class: Class::Background,
        at,
    };
    let [length, depth, height] = size;
    parts.cuboid(
        [0.0, depth / 2.0, height / 2.0],
        [length / 2.0, depth / 2.0, height / 2.0],
        material,
    );
    parts.cuboid(
        [0.0, depth / 2.0, height + 0.3],
        [length / 2.0 - 0.3, depth / 2.0 - 0.3, 0.3],
        Material::Concrete,
    );
}

/// A tree: trunk and one to three leaf balls.
pub fn tree(builder: &mut WorldBuilder, at: Placement, trunk: f32, crown: f32, leaves: Rgb) {
    let mut parts = Parts {
        builder,
        class: Class::Background,
        at,
    };
    parts.rod(
        [0.0, 0.0, 0.0],
        [0.0, 0.0, trunk + crown * 0.5],
        0.08 + 0.05 * crown,
        Material::Bark,
    );
    parts.ball([0.0, 0.0, trunk + crown], crown, Material::Foliage(leaves));
    parts.ball(
        [0.35 * crown, 0.3 * crown, trunk + 0.7 * crown],
        crown * 0.7,
        Material::Foliage(leaves),
    );
    parts.ball(
        [-0.3 * crown, -0.35 * crown, trunk + 0.75 * crown],
        crown * 0.65,
        Material::Foliage(leaves),
    );
}

/// A street lamp whose arm reaches `reach` metres to the object's left.
pub fn street_lamp(builder: &mut WorldBuilder, at: Placement, height: f32, reach: f32) {
    let mut parts = Parts {
        builder,
        class: Class::Background,
        at,
    };
    let metal = Material::Metal([0.35, 0.36, 0.38]);
    parts.rod([0.0, 0.0, 0.0], [0.0, 0.0, height], 0.09, metal);
    parts.rod([0.0, 0.0, height - 0.1], [0.0, reach, height], 0.05, metal);
    parts.cuboid(
        [0.0, reach, height - 0.05],
        [0.2, 0.35, 0.06],
        Material::Plastic([0.7, 0.7, 0.65]),
    );
}

/// A traffic sign on a post.
pub fn sign(builder: &mut WorldBuilder, at: Placement, face: Rgb) {
    let mut parts = Parts {
        builder,
        class: Class::Background,
        at,
    };
    parts.rod(
        [0.0, 0.0, 0.0],
        [0.0, 0.0, 2.6],
        0.04,
        Material::Metal([0.5, 0.5, 0.5]),
    );
    parts.cuboid(
        [0.05, 0.0, 2.3],
        [0.02, 0.35, 0.35],
        Material::Plastic(face),
    );
}

/// A fence panel of `length` metres along the object's forward axis.
pub fn fence(builder: &mut WorldBuilder, at: Placement, length: f32) {
    let mut parts = Parts {
        builder,
        class: Class::Background,
        at,
    };
    let wood = Material::Brick([0.35, 0.22, 0.12]);
    parts.cuboid([0.0, 0.0, 0.6], [0.05, 0.05, 0.6], wood);
    parts.cuboid([length / 2.0, 0.0, 0.9], [length / 2.0, 0.025, 0.06], wood);
    parts.cuboid([length / 2.0, 0.0, 0.45], [length / 2.0, 0.025, 0.06], wood);
}
