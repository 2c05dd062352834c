//! Seeded scenes: a road with its roadside structure, traffic, pedestrians and the ego vehicle,
//! all a function of `(seed, time)`.
//!
//! Moving actors keep to their lane or sidewalk: every vehicle of a lane drives at the lane's
//! speed (so they never run into each other), the ego vehicle's lane only has vehicles ahead
//! that are at least as fast, cyclists ride at the lane edge beside the cars, and pedestrians
//! crossing the road turn back at the curbs.

use crate::geometry::V3;
use crate::objects::{
    CarStyle, PersonStyle, Placement, bicycle, building, car, cone, fence, gate, guardrail,
    jersey_barrier, motorcycle, person, sign, street_lamp, tree,
};
use crate::random::Rng;
use crate::world::{Lighting, Material, Rgb, Road, World, WorldBuilder};

/// The frame rate of sequences, frames per second.
pub const FRAME_RATE: f64 = 30.0;

/// The fastest the ego vehicle drives, metres per second (30 km/h).
pub const MAX_EGO_SPEED: f32 = 30.0 / 3.6;

/// Where the ego vehicle and its camera mount are at one instant.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct EgoPose {
    /// The ground point under CAM-120, world metres.
    pub position: [f64; 3],
    /// Heading of the vehicle's forward axis, radians from world x towards y.
    pub heading_rad: f64,
    /// Speed along the heading, metres per second.
    pub speed_mps: f64,
    /// Downward pitch of the camera mount, radians.
    pub pitch_rad: f64,
    /// Height of CAM-120's optical centre above the ground point, metres.
    pub camera_height_m: f64,
}

#[derive(Clone, Copy, Debug, PartialEq)]
enum ActorKind {
    Car(CarStyle),
    Pedestrian(PersonStyle),
    Bicycle {
        frame: Rgb,
        rider: Option<PersonStyle>,
    },
    Motorcycle {
        paint: Rgb,
        rider: Option<PersonStyle>,
    },
}

/// Something that moves (or may stand still) in road coordinates.
#[derive(Clone, Copy, Debug, PartialEq)]
struct Actor {
    kind: ActorKind,
    /// Along-road position at t = 0.
    s: f32,
    /// Lateral offset at t = 0.
    d: f32,
    /// Heading relative to the road's, radians.
    heading: f32,
    /// Speed along that heading, metres per second.
    speed: f32,
    /// Lateral span `[-limit, limit]` a road-crossing pedestrian turns back at; 0 = none.
    turn_back: f32,
    /// Stride phase at t = 0.
    phase: f32,
}

/// Counts of the objects a scene holds, for the manifest.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize)]
pub struct ObjectCounts {
    /// Cars and vans.
    pub cars: u32,
    /// Pedestrians (riders not included).
    pub pedestrians: u32,
    /// Bicycles and motorcycles.
    pub cycles: u32,
    /// Riders on cycles.
    pub riders: u32,
    /// Cones, jersey barrier segments, gates and guardrail segments.
    pub barriers: u32,
}

/// A generated scene.
#[derive(Debug)]
pub struct Scene {
    /// The seed it was generated from.
    pub seed: u64,
    /// The road.
    pub road: Road,
    /// Light and camera response.
    pub lighting: Lighting,
    static_parts: WorldBuilder,
    actors: Vec<Actor>,
    ego_s: f32,
    ego_d: f32,
    ego_speed: f32,
    pitch: f32,
    camera_height: f32,
    counts: ObjectCounts,
}

const SKIN: [Rgb; 5] = [
    [0.55, 0.38, 0.3],
    [0.45, 0.3, 0.22],
    [0.3, 0.2, 0.13],
    [0.18, 0.11, 0.07],
    [0.6, 0.45, 0.36],
];
const HAIR: [Rgb; 4] = [
    [0.03, 0.02, 0.02],
    [0.12, 0.07, 0.03],
    [0.35, 0.25, 0.12],
    [0.3, 0.3, 0.3],
];
const PAINT: [Rgb; 10] = [
    [0.7, 0.7, 0.7],
    [0.04, 0.04, 0.05],
    [0.55, 0.05, 0.04],
    [0.08, 0.15, 0.45],
    [0.35, 0.36, 0.38],
    [0.82, 0.82, 0.8],
    [0.12, 0.3, 0.15],
    [0.6, 0.45, 0.1],
    [0.2, 0.1, 0.05],
    [0.15, 0.35, 0.55],
];
const WALLS: [Rgb; 6] = [
    [0.55, 0.5, 0.42],
    [0.4, 0.4, 0.42],
    [0.6, 0.35, 0.25],
    [0.7, 0.66, 0.58],
    [0.3, 0.28, 0.26],
    [0.45, 0.5, 0.55],
];

fn colour(rng: &mut Rng) -> Rgb {
    [
        rng.range(0.03, 0.7),
        rng.range(0.03, 0.7),
        rng.range(0.03, 0.7),
    ]
}

fn person_style(rng: &mut Rng, child: bool) -> PersonStyle {
    let height = if child {
        rng.range(1.05, 1.45)
    } else {
        rng.normal(1.72, 0.08).clamp(1.5, 1.98)
    };
    PersonStyle {
        height,
        build: rng.range(0.85, 1.2),
        skin: rng.pick(&SKIN),
        shirt: colour(rng),
        trousers: colour(rng),
        hair: rng.pick(&HAIR),
    }
}

fn car_style(rng: &mut Rng) -> CarStyle {
    let paint = rng.pick(&PAINT);
    match rng.int(0, 3) {
        // Sedan.
        0 => CarStyle {
            length: rng.range(4.4, 4.9),
            width: rng.range(1.75, 1.85),
            body_height: rng.range(0.5, 0.6),
            cabin_height: rng.range(0.45, 0.55),
            cabin_fraction: rng.range(0.45, 0.55),
            cabin_setback: rng.range(0.1, 0.3),
            wheel_radius: 0.32,
            paint,
        },
        // Hatchback.
        1 => CarStyle {
            length: rng.range(3.8, 4.3),
            width: rng.range(1.68, 1.8),
            body_height: rng.range(0.55, 0.65),
            cabin_height: rng.range(0.5, 0.6),
            cabin_fraction: rng.range(0.55, 0.62),
            cabin_setback: rng.range(0.3, 0.5),
            wheel_radius: 0.31,
            paint,
        },
        // SUV.
        2 => CarStyle {
            length: rng.range(4.5, 4.95),
            width: rng.range(1.85, 1.95),
            body_height: rng.range(0.7, 0.8),
            cabin_height: rng.range(0.6, 0.7),
            cabin_fraction: rng.range(0.6, 0.68),
            cabin_setback: rng.range(0.3, 0.5),
            wheel_radius: 0.36,
            paint,
        },
        // Van.
        _ => CarStyle {
            length: rng.range(4.8, 5.3),
            width: rng.range(1.9, 2.0),
            body_height: rng.range(0.8, 0.9),
            cabin_height: rng.range(0.9, 1.1),
            cabin_fraction: rng.range(0.78, 0.85),
            cabin_setback: rng.range(0.3, 0.4),
            wheel_radius: 0.34,
            paint,
        },
    }
}

impl Scene {
    /// The scene of `seed`, with roadside structure for a drive of `duration_s` seconds.
    pub fn generate(seed: u64, duration_s: f32) -> Scene {
        let mut rng = Rng::stream(seed, 1);
        let curved = rng.chance(0.65);
        let lanes = if rng.chance(0.5) { 2 } else { 4 };
        let road = Road {
            amplitude: if curved { rng.range(3.0, 18.0) } else { 0.0 },
            wavelength: rng.range(220.0, 480.0),
            phase: rng.range(0.0, std::f32::consts::TAU),
            lanes,
            lane_width: rng.range(3.3, 3.8),
            sidewalk_width: rng.range(3.0, 5.0),
            curb_height: rng.range(0.1, 0.18),
            crossings: [rng.range(15.0, 80.0), rng.range(90.0, 200.0)],
            salt: rng.int(0, 1000),
        };
        let mut lighting = Lighting::daylight(
            rng.range(6.0, 65.0).to_radians(),
            rng.range(0.0, std::f32::consts::TAU),
        );
        lighting.clouds = rng.range(0.0, 0.75);
        let mean_irradiance =
            lighting.sun[1] * lighting.sun_direction.z * 0.6 + lighting.ambient[1];
        lighting.exposure = rng.range(0.75, 1.35) * 0.75 / mean_irradiance;
        lighting.noise_sigma = rng.range(0.8, 4.0);

        let ego_lane = rng.int(0, lanes / 2 - 1);
        let ego_d = -road.half_width() + (ego_lane as f32 + 0.5) * road.lane_width;
        let ego_speed = if rng.chance(0.15) {
            0.0
        } else {
            rng.range(2.0, MAX_EGO_SPEED)
        };
        let ego_s = rng.range(0.0, 100.0);
        let s_min = ego_s - 25.0;
        let s_max = ego_s + ego_speed * duration_s + 260.0;

        let mut scene = Scene {
            seed,
            road,
            lighting,
            static_parts: WorldBuilder::new(road, lighting),
            actors: Vec::new(),
            ego_s,
            ego_d,
            ego_speed,
            pitch: rng.range(-0.01, 0.03),
            camera_height: rng.range(1.4, 1.65),
            counts: ObjectCounts::default(),
        };
        scene.roadside(seed, s_min, s_max);
        scene.traffic(seed, s_min, s_max, duration_s, ego_lane);
        scene.pedestrians(seed, s_min, s_max);
        scene
    }

    fn place(&self, s: f32, d: f32, heading: f32) -> Placement {
        let (origin, road_heading) = self.road.to_world(s, d);
        let origin = V3::new(origin.x, origin.y, self.road.height(origin.x, origin.y));
        Placement {
            origin,
            yaw: road_heading + heading,
        }
    }

    fn roadside(&mut self, seed: u64, s_min: f32, s_max: f32) {
        let road = self.road;
        let half = road.half_width();
        let outer = half + road.sidewalk_width;
        for (side_index, side) in [-1.0f32, 1.0].into_iter().enumerate() {
            let mut rng = Rng::stream(seed, 10 + side_index as u64);
            // Buildings, or open stretches with a fence and trees.
            let mut s = s_min - rng.range(0.0, 10.0);
            while s < s_max {
                let length = rng.range(10.0, 30.0);
                let centre = s + length / 2.0;
                let setback = rng.range(0.5, 5.0);
                if rng.chance(0.75) {
                    let at = self.place(
                        centre,
                        side * (outer + setback),
                        if side < 0.0 {
                            std::f32::consts::PI
                        } else {
                            0.0
                        },
                    );
                    let material = if rng.chance(0.3) {
                        Material::Brick(rng.pick(&WALLS))
                    } else {
                        Material::Facade {
                            wall: rng.pick(&WALLS),
                            salt: rng.int(0, 1000),
                        }
                    };
                    let size = [length, rng.range(8.0, 20.0), rng.range(5.0, 35.0)];
                    building(&mut self.static_parts, at, size, material);
                } else {
                    let mut f = s;
                    while f < s + length - 2.5 {
                        let at = self.place(f, side * (outer + 0.3), 0.0);
                        fence(&mut self.static_parts, at, 2.5);
                        f += 2.5;
                    }
                    if rng.chance(0.4) {
                        // A gated driveway: the boom spans 4 m along the road.
                        let at = self.place(
                            s + length - 5.0,
                            side * (outer + 0.6),
                            -std::f32::consts::FRAC_PI_2,
                        );
                        gate(&mut self.static_parts, at, 4.0);
                        self.counts.barriers += 1;
                    }
                    let at = self.place(centre, side * (outer + setback + 3.0), 0.0);
                    tree(
                        &mut self.static_parts,
                        at,
                        rng.range(2.0, 4.0),
                        rng.range(2.0, 3.5),
                        [0.1, rng.range(0.2, 0.35), 0.05],
                    );
                }
                s += length + rng.range(0.0, 8.0);
            }
            // Sidewalk trees, lamps and signs.
            let mut s = s_min + rng.range(0.0, 10.0);
            while s < s_max {
                if rng.chance(0.55) {
                    let at = self.place(s, side * (outer - 0.6), 0.0);
                    tree(
                        &mut self.static_parts,
                        at,
                        rng.range(1.8, 3.0),
                        rng.range(1.2, 2.4),
                        [rng.range(0.05, 0.15), rng.range(0.15, 0.35), 0.04],
                    );
                }
                s += rng.range(7.0, 14.0);
            }
            let mut s = s_min + rng.range(0.0, 30.0);
            while s < s_max {
                let at = self.place(
                    s,
                    side * (half + 0.6),
                    if side < 0.0 {
                        std::f32::consts::PI
                    } else {
                        0.0
                    },
                );
                street_lamp(&mut self.static_parts, at, rng.range(7.0, 9.0), 1.8);
                if rng.chance(0.3) {
                    let at = self.place(s + 6.0, side * (half + 0.8), std::f32::consts::PI);
                    sign(
                        &mut self.static_parts,
                        at,
                        [
                            rng.range(0.6, 0.9),
                            rng.range(0.05, 0.8),
                            rng.range(0.05, 0.8),
                        ],
                    );
                }
                s += rng.range(25.0, 40.0);
            }
            // One kind of barrier per side.
            match rng.int(0, 3) {
                0 => {
                    let start = self.ego_s + rng.range(10.0, 120.0);
                    let count = rng.int(3, 6);
                    let plastic = rng.chance(0.4);
                    for i in 0..count {
                        let at = self.place(start + 2.05 * i as f32, side * (half + 0.35), 0.0);
                        jersey_barrier(&mut self.static_parts, at, plastic);
                        self.counts.barriers += 1;
                    }
                }
                1 => {
                    let start = self.ego_s + rng.range(0.0, 80.0);
                    let length = rng.range(40.0, 120.0);
                    let mut g = start;
                    while g < start + length {
                        let at = self.place(g, side * (half + 0.3), 0.0);
                        guardrail(&mut self.static_parts, at, 4.0);
                        self.counts.barriers += 1;
                        g += 4.0;
                    }
                }
                2 => {
                    for _ in 0..rng.int(1, 2) {
                        let start = self.ego_s + rng.range(8.0, 150.0);
                        for i in 0..rng.int(3, 8) {
                            let at = self.place(start + 2.5 * i as f32, side * (half - 0.12), 0.0);
                            cone(&mut self.static_parts, at);
                            self.counts.barriers += 1;
                        }
                    }
                }
                _ => {}
            }
            // Parked bicycles and motorcycles on the sidewalk.
            for _ in 0..rng.int(0, 4) {
                let s = rng.range(s_min + 20.0, s_max);
                let d = side * (half + rng.range(1.2, 1.8));
                let heading = rng.range(0.0, std::f32::consts::TAU);
                let kind = if rng.chance(0.6) {
                    ActorKind::Bicycle {
                        frame: colour(&mut rng),
                        rider: None,
                    }
                } else {
                    ActorKind::Motorcycle {
                        paint: rng.pick(&PAINT),
                        rider: None,
                    }
                };
                self.actors.push(Actor {
                    kind,
                    s,
                    d,
                    heading,
                    speed: 0.0,
                    turn_back: 0.0,
                    phase: 0.0,
                });
                self.counts.cycles += 1;
            }
        }
    }

    fn traffic(&mut self, seed: u64, s_min: f32, s_max: f32, duration_s: f32, ego_lane: u32) {
        let road = self.road;
        let half = road.half_width();
        let mut rng = Rng::stream(seed, 20);
        for lane in 0..road.lanes {
            let forward = lane < road.lanes / 2;
            let d = -half + (lane as f32 + 0.5) * road.lane_width;
            let is_ego_lane = forward && lane == ego_lane;
            let speed = if is_ego_lane {
                self.ego_speed + rng.range(0.0, 3.0)
            } else if rng.chance(0.25) {
                0.0
            } else {
                rng.range(3.0, 12.0)
            };
            let heading = if forward { 0.0 } else { std::f32::consts::PI };
            // Cover the range the drive sees, wherever the lane's vehicles move in that time.
            let travel = speed * duration_s;
            let (mut s, end) = if is_ego_lane {
                (self.ego_s + rng.range(10.0, 30.0), s_max)
            } else if forward {
                (s_min - travel, s_max)
            } else {
                (s_min, s_max + travel)
            };
            while s < end {
                let kind = if rng.chance(0.15) {
                    let rider = person_style(&mut rng, false);
                    self.counts.cycles += 1;
                    self.counts.riders += 1;
                    ActorKind::Motorcycle {
                        paint: rng.pick(&PAINT),
                        rider: Some(rider),
                    }
                } else {
                    self.counts.cars += 1;
                    ActorKind::Car(car_style(&mut rng))
                };
                self.actors.push(Actor {
                    kind,
                    s,
                    d,
                    heading,
                    speed,
                    turn_back: 0.0,
                    phase: 0.0,
                });
                s += rng.range(9.0, 45.0);
            }
        }
        // Cyclists at the lane edge, in either direction.
        for _ in 0..rng.int(0, 4) {
            let forward = rng.chance(0.6);
            let d = if forward { -(half - 0.5) } else { half - 0.5 };
            let rider = person_style(&mut rng, false);
            self.actors.push(Actor {
                kind: ActorKind::Bicycle {
                    frame: colour(&mut rng),
                    rider: Some(rider),
                },
                s: rng.range(self.ego_s + 5.0, s_max),
                d,
                heading: if forward { 0.0 } else { std::f32::consts::PI },
                speed: rng.range(2.5, 6.0),
                turn_back: 0.0,
                phase: 0.0,
            });
            self.counts.cycles += 1;
            self.counts.riders += 1;
        }
    }

    fn pedestrians(&mut self, seed: u64, s_min: f32, s_max: f32) {
        let road = self.road;
        let half = road.half_width();
        let mut rng = Rng::stream(seed, 30);
        let groups = rng.int(8, 30);
        for _ in 0..groups {
            let side = if rng.chance(0.5) { -1.0 } else { 1.0 };
            let s = rng.range(s_min + 15.0, s_max);
            let d = side * (half + rng.range(1.0, road.sidewalk_width - 1.0));
            let walking = rng.chance(0.6);
            let heading = if rng.chance(0.5) {
                0.0
            } else {
                std::f32::consts::PI
            };
            let speed = if walking { rng.range(0.9, 1.6) } else { 0.0 };
            let members = if rng.chance(0.3) { rng.int(2, 4) } else { 1 };
            for member in 0..members {
                let child = member > 0 && rng.chance(0.25);
                let (ds, dd) = if member == 0 {
                    (0.0, 0.0)
                } else {
                    (rng.range(-1.2, 1.2), rng.range(-0.6, 0.6))
                };
                let limit = half + road.sidewalk_width - 0.8;
                let dd = (d + dd).clamp(-limit, limit) - d;
                self.actors.push(Actor {
                    kind: ActorKind::Pedestrian(person_style(&mut rng, child)),
                    s: s + ds,
                    d: d + dd,
                    heading: if walking {
                        heading
                    } else {
                        rng.range(0.0, std::f32::consts::TAU)
                    },
                    speed,
                    turn_back: 0.0,
                    phase: rng.range(0.0, std::f32::consts::TAU),
                });
                self.counts.pedestrians += 1;
            }
        }
        // Pedestrians on the crossings walk across and turn back at the far curb.
        for crossing in road.crossings {
            for _ in 0..rng.int(0, 3) {
                self.actors.push(Actor {
                    kind: ActorKind::Pedestrian(person_style(&mut rng, false)),
                    s: crossing + rng.range(-1.0, 1.0),
                    d: rng.range(-half, half),
                    heading: if rng.chance(0.5) {
                        std::f32::consts::FRAC_PI_2
                    } else {
                        -std::f32::consts::FRAC_PI_2
                    },
                    speed: rng.range(0.9, 1.5),
                    turn_back: half + 0.6,
                    phase: rng.range(0.0, std::f32::consts::TAU),
                });
                self.counts.pedestrians += 1;
            }
        }
    }

    /// How many objects of each kind the scene holds.
    pub fn counts(&self) -> ObjectCounts {
        self.counts
    }

    /// The ego vehicle's along-road coordinate at `time_s`: it keeps its speed along its own
    /// (curved) path, integrated with the midpoint rule in 1/240 s steps.
    fn ego_s_at(&self, time_s: f64) -> f32 {
        const STEP: f64 = 1.0 / 240.0;
        let rate = |s: f32| {
            let h = 0.05;
            let (a, _) = self.road.to_world(s - h, self.ego_d);
            let (b, _) = self.road.to_world(s + h, self.ego_d);
            self.ego_speed * 2.0 * h / (b - a).norm()
        };
        let mut s = self.ego_s;
        let mut t = 0.0;
        while t < time_s {
            let dt = STEP.min(time_s - t) as f32;
            s += dt * rate(s + 0.5 * dt * rate(s));
            t += STEP;
        }
        s
    }

    /// The ego pose at `time_s` seconds.
    pub fn ego_at(&self, time_s: f64) -> EgoPose {
        let s = self.ego_s_at(time_s);
        let (ground, heading) = self.road.to_world(s, self.ego_d);
        EgoPose {
            position: [f64::from(ground.x), f64::from(ground.y), 0.0],
            heading_rad: f64::from(heading),
            speed_mps: f64::from(self.ego_speed),
            pitch_rad: f64::from(self.pitch),
            camera_height_m: f64::from(self.camera_height),
        }
    }

    /// The world at `time_s` seconds: the static structure plus every actor where it is then.
    pub fn world_at(&self, time_s: f64) -> World {
        let (shapes, surfaces) = self.static_parts.parts();
        let mut builder = WorldBuilder::new(self.road, self.lighting);
        builder.extend_from(shapes, surfaces);
        let t = time_s as f32;
        for actor in &self.actors {
            let mut heading = actor.heading;
            let distance = actor.speed * t;
            let s = actor.s + distance * heading.cos();
            let mut d = actor.d + distance * heading.sin();
            if actor.turn_back > 0.0 {
                // Fold the straight walk into [-limit, limit], turning around at each end.
                let limit = actor.turn_back;
                let period = 4.0 * limit;
                let folded = (d + limit).rem_euclid(period);
                if folded < 2.0 * limit {
                    d = folded - limit;
                } else {
                    d = 3.0 * limit - folded;
                    heading = -heading;
                }
            }
            let at = self.place(s, d, heading);
            match &actor.kind {
                ActorKind::Car(style) => car(&mut builder, at, style),
                ActorKind::Pedestrian(style) => {
                    let stride = (actor.speed > 0.0)
                        .then(|| actor.phase + distance / 0.75 * std::f32::consts::PI);
                    person(&mut builder, at, style, stride);
                }
                ActorKind::Bicycle { frame, rider } => {
                    bicycle(&mut builder, at, *frame, rider.as_ref())
                }
                ActorKind::Motorcycle { paint, rider } => {
                    motorcycle(&mut builder, at, *paint, rider.as_ref())
                }
            }
        }
        builder.build()
    }
}
