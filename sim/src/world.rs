//! The world a frame is rendered from: the road and its terrain (analytic), the objects (shapes
//! in a BVH, each with a class and a material) and the lighting.
//!
//! World frame: metres, `x` along the road, `y` to the left, `z` up; the road surface is `z = 0`
//! and everything beside the road (curb top, sidewalk, verge) is `z = curb_height`.

use crate::bvh::Bvh;
use crate::geometry::{Ray, Shape, V3};
use crate::texture::{fbm, value_noise};

/// The six classes, as the label maps store them.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
#[repr(u8)]
pub enum Class {
    /// Everything else: sky, sidewalks, curbs, buildings, vegetation, poles, fences.
    Background = 0,
    /// The drivable road surface, lane markings included.
    Road = 1,
    /// Pedestrians and the riders of cycles.
    Person = 2,
    /// Cars and vans.
    Car = 3,
    /// Traffic cones, jersey barriers, gates and guardrails.
    Barrier = 4,
    /// Bicycles and motorcycles (their riders are persons).
    Cycle = 5,
}

/// Class names in label order.
pub const CLASS_NAMES: [&str; 6] = ["background", "road", "person", "car", "barrier", "cycle"];

/// The overlay colour of each class, in label order.
pub const PALETTE: [[u8; 3]; 6] = [
    [0, 0, 0],
    [128, 64, 128],
    [220, 20, 60],
    [0, 0, 142],
    [153, 153, 153],
    [119, 11, 32],
];

/// Linear RGB reflectance or radiance.
pub type Rgb = [f32; 3];

/// How a surface is coloured; textures are evaluated in the object's own frame so they move
/// with it.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Material {
    /// Car paint with a faint mottle.
    Paint(Rgb),
    /// Dark tinted glass.
    Glass,
    /// Tyres.
    Rubber,
    /// Brushed metal of the given tint.
    Metal(Rgb),
    /// Skin.
    Skin(Rgb),
    /// Woven cloth.
    Cloth(Rgb),
    /// Hair.
    Hair(Rgb),
    /// Concrete (jersey barriers, curbs).
    Concrete,
    /// A building facade: wall colour, window grid; `salt` varies the windows.
    Facade {
        /// Wall colour.
        wall: Rgb,
        /// Texture variation.
        salt: u32,
    },
    /// Brick wall.
    Brick(Rgb),
    /// Tree bark.
    Bark,
    /// Leaves.
    Foliage(Rgb),
    /// A traffic cone: orange with a white band.
    Cone,
    /// Alternating bands of two colours along the object's forward axis.
    Striped(Rgb, Rgb),
    /// Lights and plastic parts.
    Plastic(Rgb),
}

/// What a shape is: its class, material and the frame its texture lives in.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Surface {
    /// Label class.
    pub class: Class,
    /// Colouring.
    pub material: Material,
    /// Origin of the texture frame (the object's ground point).
    pub origin: V3,
    /// Rotation of the texture frame about z (the object's heading).
    pub yaw: f32,
}

/// The road's shape: a centreline `y = A·sin(2πx/L + φ)` (straight for `A = 0`), lanes, curbs
/// and sidewalks.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Road {
    /// Centreline amplitude, metres.
    pub amplitude: f32,
    /// Centreline wavelength, metres.
    pub wavelength: f32,
    /// Centreline phase, radians.
    pub phase: f32,
    /// Number of lanes (the left half drives the other way).
    pub lanes: u32,
    /// Lane width, metres.
    pub lane_width: f32,
    /// Sidewalk width beyond each curb, metres.
    pub sidewalk_width: f32,
    /// Curb height, metres.
    pub curb_height: f32,
    /// Along-road positions of zebra crossings.
    pub crossings: [f32; 2],
    /// Texture variation.
    pub salt: u32,
}

/// What the terrain is at a point.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Terrain {
    /// Road surface.
    Road,
    /// The curb's vertical face.
    Curb,
    /// Sidewalk paving.
    Sidewalk,
    /// Grass beyond the sidewalk.
    Verge,
}

impl Road {
    /// A straight two-lane road.
    pub fn straight() -> Road {
        Road {
            amplitude: 0.0,
            wavelength: 300.0,
            phase: 0.0,
            lanes: 2,
            lane_width: 3.5,
            sidewalk_width: 3.0,
            curb_height: 0.15,
            crossings: [f32::NAN; 2],
            salt: 0,
        }
    }

    /// Half the carriageway's width.
    pub fn half_width(&self) -> f32 {
        self.lanes as f32 * self.lane_width / 2.0
    }

    fn angular(&self) -> f32 {
        std::f32::consts::TAU / self.wavelength
    }

    /// The centreline's `y` at `x`.
    pub fn centre(&self, x: f32) -> f32 {
        self.amplitude * (self.angular() * x + self.phase).sin()
    }

    /// `dy/dx` of the centreline.
    pub fn slope(&self, x: f32) -> f32 {
        self.amplitude * self.angular() * (self.angular() * x + self.phase).cos()
    }

    /// The signed lateral offset of a ground point from the centreline (left positive).
    pub fn lateral(&self, x: f32, y: f32) -> f32 {
        let slope = self.slope(x);
        (y - self.centre(x)) / (1.0 + slope * slope).sqrt()
    }

    /// The ground point (at z = 0) at along-road position `s` (= x) and lateral offset `d`, and
    /// the road's heading there.
    pub fn to_world(&self, s: f32, d: f32) -> (V3, f32) {
        let slope = self.slope(s);
        let y = self.centre(s) + d * (1.0 + slope * slope).sqrt();
        (V3::new(s, y, 0.0), slope.atan())
    }

    /// The terrain's height at a ground point.
    pub fn height(&self, x: f32, y: f32) -> f32 {
        if self.lateral(x, y).abs() < self.half_width() {
            0.0
        } else {
            self.curb_height
        }
    }

    /// The terrain beside or on the road at a surface point.
    pub fn terrain_at(&self, p: &V3) -> Terrain {
        let d = self.lateral(p.x, p.y).abs();
        if d < self.half_width() {
            if p.z > 1e-3 {
                Terrain::Curb
            } else {
                Terrain::Road
            }
        } else if p.z < self.curb_height - 1e-3 {
            Terrain::Curb
        } else if d < self.half_width() + self.sidewalk_width {
            Terrain::Sidewalk
        } else {
            Terrain::Verge
        }
    }

    fn curb_crossing(&self, ray: &Ray, mut inside: f32, mut outside: f32) -> f32 {
        // Bisection on |lateral| − half width between a road point and an off-road point.
        for _ in 0..24 {
            let middle = 0.5 * (inside + outside);
            let p = ray.origin + ray.direction * middle;
            if self.lateral(p.x, p.y).abs() < self.half_width() {
                inside = middle;
            } else {
                outside = middle;
            }
        }
        0.5 * (inside + outside)
    }

    fn on_road(&self, ray: &Ray, t: f32) -> bool {
        let p = ray.origin + ray.direction * t;
        self.lateral(p.x, p.y).abs() < self.half_width()
    }

    /// The terrain's first intersection with `t` in `(t_min, t_max)`: the step-shaped surface of
    /// the road at `z = 0` and everything else at `z = curb_height`.
    pub fn intersect(&self, ray: &Ray, t_min: f32, t_max: f32) -> Option<(f32, V3)> {
        let (o, d) = (ray.origin, ray.direction);
        let top = self.curb_height;
        let hit = if d.z < -1e-9 {
            let t_top = (top - o.z) / d.z;
            let t_ground = -o.z / d.z;
            if t_top > t_min && !self.on_road(ray, t_top) {
                Some((t_top, V3::z()))
            } else if t_ground <= t_min {
                None
            } else if self.on_road(ray, t_ground) {
                Some((t_ground, V3::z()))
            } else {
                // Entered the road's trench and met the curb face before the road surface.
                let start = t_top.max(t_min);
                if self.on_road(ray, start) {
                    let t = self.curb_crossing(ray, start, t_ground);
                    Some((t, self.curb_normal(ray, t)))
                } else {
                    None
                }
            }
        } else if o.z < top - 1e-4 && self.on_road(ray, t_min.max(0.0)) {
            // Rising from inside the trench: the curb face if we reach it below its top.
            let t_exit = if d.z > 1e-9 {
                ((top - o.z) / d.z).min(t_max)
            } else {
                t_max.min(1e4)
            };
            if self.on_road(ray, t_exit) {
                None
            } else {
                let t = self.curb_crossing(ray, t_min.max(0.0), t_exit);
                Some((t, self.curb_normal(ray, t)))
            }
        } else {
            None
        }?;
        (hit.0 > t_min && hit.0 < t_max).then_some(hit)
    }

    fn curb_normal(&self, ray: &Ray, t: f32) -> V3 {
        let p = ray.origin + ray.direction * t;
        let (_, heading) = self.to_world(p.x, 0.0);
        let left = V3::new(-heading.sin(), heading.cos(), 0.0);
        // The face looks towards the road's centre.
        if self.lateral(p.x, p.y) > 0.0 {
            -left
        } else {
            left
        }
    }

    /// The terrain's reflectance at a surface point.
    pub fn albedo(&self, p: &V3, terrain: Terrain) -> Rgb {
        let salt = self.salt;
        match terrain {
            Terrain::Road => {
                let s = p.x;
                let d = self.lateral(p.x, p.y);
                let grain = 0.75
                    + 0.35 * fbm([p.x, p.y, 0.0], 0.6, salt)
                    + 0.25 * value_noise([p.x * 18.0, p.y * 18.0, 0.0], salt + 7);
                let base = 0.085 * grain;
                let paint = self.marking(s, d);
                let wear = 0.75 + 0.25 * value_noise([p.x * 3.0, p.y * 3.0, 5.0], salt + 9);
                let v = base + (0.62 * wear - base) * paint;
                [v, v, v * 0.97]
            }
            Terrain::Curb => {
                let v = 0.42 + 0.12 * fbm([p.x, p.y, p.z], 4.0, salt + 3);
                [v, v, v * 0.98]
            }
            Terrain::Sidewalk => {
                let d = self.lateral(p.x, p.y);
                let tile = 0.4f32;
                let (fs, fd) = ((p.x / tile).fract().abs(), (d / tile).fract().abs());
                let grout = fs < 0.04 || fd < 0.04;
                let cell = value_noise([(p.x / tile).floor(), (d / tile).floor(), 1.0], salt + 4);
                let v = if grout {
                    0.18
                } else {
                    0.32 + 0.12 * cell + 0.06 * fbm([p.x, p.y, 0.0], 3.0, salt + 5)
                };
                [v * 1.02, v, v * 0.95]
            }
            Terrain::Verge => {
                let n = fbm([p.x, p.y, 0.0], 0.9, salt + 6);
                let fine = value_noise([p.x * 11.0, p.y * 11.0, 0.0], salt + 8);
                [
                    0.06 + 0.06 * n,
                    0.12 + 0.10 * n + 0.04 * fine,
                    0.04 + 0.03 * fine,
                ]
            }
        }
    }

    /// 1 on paint, 0 on bare asphalt.
    fn marking(&self, s: f32, d: f32) -> f32 {
        let half = self.half_width();
        let line = 0.075;
        // Edge lines.
        if (d.abs() - (half - 0.3)).abs() < line {
            return 1.0;
        }
        // Lane boundaries: solid at the centre, dashed elsewhere.
        for k in 1..self.lanes {
            let boundary = -half + k as f32 * self.lane_width;
            if (d - boundary).abs() < line {
                let centre = 2 * k == self.lanes;
                if centre || s.rem_euclid(12.0) < 4.0 {
                    return 1.0;
                }
            }
        }
        // Zebra crossings: 3 m deep, stripes across the lanes.
        for crossing in self.crossings {
            if (s - crossing).abs() < 1.5 && d.abs() < half - 0.5 && d.rem_euclid(1.0) < 0.5 {
                return 1.0;
            }
        }
        0.0
    }
}

/// Sun, sky and camera response.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Lighting {
    /// Unit direction towards the sun.
    pub sun_direction: V3,
    /// Sun irradiance colour.
    pub sun: Rgb,
    /// Ambient (sky) irradiance on an upward surface.
    pub ambient: Rgb,
    /// Sky radiance at the zenith.
    pub zenith: Rgb,
    /// Sky radiance at the horizon.
    pub horizon: Rgb,
    /// Cloud cover in `[0, 1]`.
    pub clouds: f32,
    /// Linear radiance to sensor scale.
    pub exposure: f32,
    /// Standard deviation of the Gaussian sensor noise, in 8-bit steps.
    pub noise_sigma: f32,
}

impl Lighting {
    /// Daylight with the sun at `elevation` and `azimuth` (radians, azimuth from world x towards
    /// y).
    pub fn daylight(elevation: f32, azimuth: f32) -> Lighting {
        let sun_direction = V3::new(
            elevation.cos() * azimuth.cos(),
            elevation.cos() * azimuth.sin(),
            elevation.sin(),
        );
        // Low sun: warmer and weaker.
        let warm = (1.0 - elevation.sin()).powi(3);
        let strength = 2.6 * elevation.sin().max(0.05).powf(0.35);
        let sun = [
            strength,
            strength * (1.0 - 0.25 * warm),
            strength * (1.0 - 0.5 * warm),
        ];
        let zenith = [0.18 - 0.1 * warm, 0.32 - 0.15 * warm, 0.62 - 0.3 * warm];
        let horizon = [0.62 + 0.25 * warm, 0.66, 0.72 - 0.25 * warm];
        Lighting {
            sun_direction,
            sun,
            ambient: [
                zenith[0] * 1.6 + 0.1,
                zenith[1] * 1.4 + 0.1,
                zenith[2] * 1.1 + 0.1,
            ],
            zenith,
            horizon,
            clouds: 0.3,
            exposure: 1.0,
            noise_sigma: 0.0,
        }
    }

    /// Sky radiance in a direction (depends on the direction only: the sky is at infinity).
    pub fn sky(&self, direction: &V3) -> Rgb {
        let up = direction.z.max(0.0);
        let blend = up.powf(0.5);
        let mut colour = [0.0; 3];
        for c in 0..3 {
            colour[c] = self.horizon[c] + (self.zenith[c] - self.horizon[c]) * blend;
        }
        if up > 0.01 {
            // Clouds on a plane: the texture coordinate is the direction's slope.
            let u = direction.x / up;
            let v = direction.y / up;
            let n = fbm([u * 0.6, v * 0.6, 0.0], 1.0, 77);
            let cover = ((n - (1.0 - self.clouds)) * 4.0).clamp(0.0, 1.0) * up.powf(0.3);
            for (c, value) in colour.iter_mut().enumerate() {
                *value += (0.95 - 0.05 * c as f32 - *value) * cover;
            }
        }
        let glow = direction.dot(&self.sun_direction).max(0.0).powi(64);
        for (c, value) in colour.iter_mut().enumerate() {
            *value += glow * self.sun[c] * 0.5;
        }
        colour
    }
}

/// One frame's world: terrain, objects and light.
#[derive(Debug)]
pub struct World {
    /// The road and its terrain.
    pub road: Road,
    /// The lighting.
    pub lighting: Lighting,
    shapes: Vec<Shape>,
    surfaces: Vec<Surface>,
    bvh: Bvh,
}

/// The nearest surface a ray meets.
#[derive(Clone, Copy, Debug)]
pub struct Hit {
    /// Distance along the ray.
    pub t: f32,
    /// Unit normal facing outwards.
    pub normal: V3,
    /// What was hit.
    pub what: HitKind,
}

/// Terrain or an object.
#[derive(Clone, Copy, Debug)]
pub enum HitKind {
    /// The road, curb, sidewalk or verge.
    Terrain(Terrain),
    /// The object shape with this index.
    Object(usize),
}

/// Collects shapes, then builds the [`World`].
#[derive(Debug)]
pub struct WorldBuilder {
    road: Road,
    lighting: Lighting,
    shapes: Vec<Shape>,
    surfaces: Vec<Surface>,
}

impl WorldBuilder {
    /// An empty world on `road`.
    pub fn new(road: Road, lighting: Lighting) -> WorldBuilder {
        WorldBuilder {
            road,
            lighting,
            shapes: Vec::new(),
            surfaces: Vec::new(),
        }
    }

    /// Adds a shape.
    pub fn push(&mut self, shape: Shape, surface: Surface) {
        self.shapes.push(shape);
        self.surfaces.push(surface);
    }

    /// Adds all shapes of another builder (the static part of a scene).
    pub fn extend_from(&mut self, shapes: &[Shape], surfaces: &[Surface]) {
        self.shapes.extend_from_slice(shapes);
        self.surfaces.extend_from_slice(surfaces);
    }

    /// The shapes collected so far.
    pub fn parts(&self) -> (&[Shape], &[Surface]) {
        (&self.shapes, &self.surfaces)
    }

    /// Builds the acceleration structure.
    pub fn build(self) -> World {
        let bvh = Bvh::build(&self.shapes);
        World {
            road: self.road,
            lighting: self.lighting,
            shapes: self.shapes,
            surfaces: self.surfaces,
            bvh,
        }
    }
}

/// Rays start this far from the surface they leave, metres.
pub const SURFACE_EPSILON: f32 = 2e-3;

impl World {
    /// Number of object shapes.
    pub fn shape_count(&self) -> usize {
        self.shapes.len()
    }

    /// The surface of object shape `index`.
    pub fn surface(&self, index: usize) -> &Surface {
        &self.surfaces[index]
    }

    /// The nearest surface along the ray with `t` in `(t_min, t_max)`.
    pub fn trace(&self, ray: &Ray, t_min: f32, t_max: f32) -> Option<Hit> {
        // The terrain is cheap: its hit bounds the object search.
        let terrain = self.road.intersect(ray, t_min, t_max);
        let limit = terrain.map_or(t_max, |(t, _)| t);
        if let Some((index, hit)) = self.bvh.closest(&self.shapes, ray, t_min, limit) {
            return Some(Hit {
                t: hit.t,
                normal: hit.normal,
                what: HitKind::Object(index),
            });
        }
        terrain.map(|(t, normal)| {
            let p = ray.origin + ray.direction * t;
            let terrain = match self.road.terrain_at(&p) {
                Terrain::Road if normal.z < 0.5 => Terrain::Curb,
                terrain => terrain,
            };
            Hit {
                t,
                normal,
                what: HitKind::Terrain(terrain),
            }
        })
    }

    /// Whether anything lies on the ray with `t` in `(t_min, t_max)`.
    pub fn occluded(&self, ray: &Ray, t_min: f32, t_max: f32) -> bool {
        self.road.intersect(ray, t_min, t_max).is_some()
            || self.bvh.occluded(&self.shapes, ray, t_min, t_max)
    }

    /// The class of a hit.
    pub fn class(&self, hit: &Hit) -> Class {
        match hit.what {
            HitKind::Terrain(Terrain::Road) => Class::Road,
            HitKind::Terrain(_) => Class::Background,
            HitKind::Object(index) => self.surfaces[index].class,
        }
    }

    /// The reflectance at a hit point `p`.
    pub fn albedo(&self, hit: &Hit, p: &V3) -> Rgb {
        match hit.what {
            HitKind::Terrain(terrain) => self.road.albedo(p, terrain),
            HitKind::Object(index) => {
                let surface = &self.surfaces[index];
                let rel = p - surface.origin;
                let (s, c) = surface.yaw.sin_cos();
                let local = [c * rel.x + s * rel.y, -s * rel.x + c * rel.y, rel.z];
                material_albedo(&surface.material, local, &hit.normal)
            }
        }
    }
}

fn scale(colour: Rgb, factor: f32) -> Rgb {
    colour.map(|c| c * factor)
}

fn material_albedo(material: &Material, p: [f32; 3], normal: &V3) -> Rgb {
    match *material {
        Material::Paint(colour) => scale(colour, 0.88 + 0.12 * fbm(p, 3.0, 11)),
        Material::Glass => {
            let v = 0.04 + 0.05 * fbm(p, 2.0, 12);
            [v, v * 1.1, v * 1.3]
        }
        Material::Rubber => {
            let v = 0.03 + 0.02 * value_noise(p.map(|v| v * 30.0), 13);
            [v, v, v]
        }
        Material::Metal(colour) => scale(
            colour,
            0.8 + 0.2 * value_noise([p[0] * 40.0, p[1] * 40.0, p[2]], 14),
        ),
        Material::Skin(colour) => scale(colour, 0.92 + 0.08 * fbm(p, 20.0, 15)),
        Material::Cloth(colour) => scale(
            colour,
            0.7 + 0.2 * fbm(p, 12.0, 16) + 0.1 * value_noise(p.map(|v| v * 90.0), 17),
        ),
        Material::Hair(colour) => scale(colour, 0.7 + 0.3 * value_noise(p.map(|v| v * 60.0), 18)),
        Material::Concrete => {
            let v = 0.38 + 0.14 * fbm(p, 2.5, 19) + 0.05 * value_noise(p.map(|v| v * 25.0), 20);
            [v, v * 0.98, v * 0.94]
        }
        Material::Facade { wall, salt } => {
            let along = p[0] + p[1];
            let up = p[2];
            let column = (along / 3.2).rem_euclid(1.0);
            let floor = (up / 3.1).rem_euclid(1.0);
            let vertical_face = normal.z.abs() < 0.5;
            let window = vertical_face
                && up > 2.5
                && (0.2..0.8).contains(&column)
                && (0.3..0.85).contains(&floor);
            if window {
                let cell = value_noise([(along / 3.2).floor(), (up / 3.1).floor(), 0.0], salt);
                let v = 0.05 + 0.12 * cell;
                [v, v * 1.05, v * 1.2]
            } else {
                scale(
                    wall,
                    0.8 + 0.2 * fbm(p, 1.5, salt + 1)
                        + 0.05 * value_noise(p.map(|v| v * 20.0), salt + 2),
                )
            }
        }
        Material::Brick(colour) => {
            let along = p[0] + p[1];
            let row = (p[2] / 0.075).floor();
            let offset = if row.rem_euclid(2.0) < 1.0 {
                0.0
            } else {
                0.125
            };
            let mortar = (p[2] / 0.075).rem_euclid(1.0) < 0.15
                || ((along + offset) / 0.25).rem_euclid(1.0) < 0.06;
            if mortar {
                [0.45, 0.43, 0.4]
            } else {
                let brick = value_noise([((along + offset) / 0.25).floor(), row, 0.0], 21);
                scale(colour, 0.75 + 0.35 * brick)
            }
        }
        Material::Bark => {
            let v = 0.5 + 0.5 * value_noise([p[0] * 20.0, p[1] * 20.0, p[2] * 3.0], 22);
            [0.12 * v, 0.08 * v, 0.05 * v]
        }
        Material::Foliage(colour) => scale(
            colour,
            0.55 + 0.35 * value_noise(p.map(|v| v * 7.0), 23) + 0.2 * fbm(p, 1.0, 24),
        ),
        Material::Cone => {
            let band = (0.3..0.45).contains(&p[2]);
            if band {
                [0.8, 0.8, 0.8]
            } else {
                [0.85, 0.22, 0.03]
            }
        }
        Material::Striped(a, b) => {
            if (p[0] / 0.5).rem_euclid(2.0) < 1.0 {
                a
            } else {
                b
            }
        }
        Material::Plastic(colour) => colour,
    }
}
