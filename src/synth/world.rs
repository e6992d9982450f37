//! The procedural street world: a straight street along world x with lanes and markings,
//! kerbs and pavements, cross streets, building rows with facades, parked and moving
//! vehicles, pedestrians, poles and trees under a sky. Everything is drawn from a seed;
//! [`World::scene`] places the moving things at a time and builds the ray-casting BVH.
//!
//! World frame: x along the street, y left, z up (metres). The ego drives along +x.

use super::bvh::{Bvh, Shape, V3};
use super::noise::{fbm, hash01};
use crate::rng::Rng;

/// Surface kinds, with the parameters their procedural texture needs.
#[derive(Debug, Clone, Copy)]
pub enum Material {
    Pavement {
        tint: f32,
    },
    Facade {
        base: V3,
        window: V3,
        floor: f32,
        bay: f32,
        seed: u32,
        shop: bool,
    },
    Paint {
        color: V3,
    },
    Glass,
    Tyre,
    Metal {
        shade: f32,
    },
    Trunk,
    Foliage {
        tint: V3,
        seed: u32,
    },
    Clothes {
        color: V3,
    },
}

impl Material {
    /// LiDAR reflectivity in [0, 1].
    pub fn reflectivity(&self) -> f32 {
        match self {
            Material::Pavement { .. } => 0.25,
            Material::Facade { .. } => 0.35,
            Material::Paint { .. } => 0.55,
            Material::Glass => 0.05,
            Material::Tyre => 0.05,
            Material::Metal { .. } => 0.6,
            Material::Trunk => 0.3,
            Material::Foliage { .. } => 0.4,
            Material::Clothes { .. } => 0.3,
        }
    }
}

/// A vehicle that drives along x at constant speed.
#[derive(Debug, Clone, Copy)]
struct Mover {
    x0: f64,
    y: f64,
    speed: f64,
    length: f32,
    width: f32,
    height: f32,
    color: V3,
    truck: bool,
}

/// Lighting and atmosphere of a world.
#[derive(Debug, Clone, Copy)]
pub struct Sky {
    pub sun: V3,
    pub zenith: V3,
    pub horizon: V3,
    pub exposure: f32,
    /// Distance (m) at which haze reaches 63 %.
    pub haze: f32,
}

/// A drawn world: static layout plus movers.
pub struct World {
    pub seed: u64,
    pub road_half: f32,
    pub lane_width: f32,
    pub lanes: u32,
    pub sidewalk: f32,
    pub kerb: f32,
    /// Cross streets as (centre x, half width).
    pub cross: Vec<(f32, f32)>,
    pub asphalt: f32,
    pub sky: Sky,
    statics: Vec<(Shape, Material)>,
    movers: Vec<Mover>,
    /// Ego start x, lane centre y and speed.
    pub ego_x0: f64,
    pub ego_y: f64,
    pub ego_speed: f64,
}

/// World → pose of the ego at one time: position and yaw.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Pose {
    pub x: f64,
    pub y: f64,
    pub yaw: f64,
}

impl Pose {
    /// The rigid transform world → ego as a row-major 4×4 matrix:
    /// `p_ego = R · p_world + t` with `R = Rz(−yaw)`, `t = −R · (x, y, 0)` — the ego frame's
    /// origin lies on the ground under the ego, x forward, y left, z up.
    pub fn world_to_ego(&self) -> [[f64; 4]; 4] {
        let (s, c) = self.yaw.sin_cos();
        // Rz(−yaw) = [[c, s, 0], [−s, c, 0], [0, 0, 1]].
        let tx = -(c * self.x + s * self.y);
        let ty = -(-s * self.x + c * self.y);
        [
            [c, s, 0.0, tx],
            [-s, c, 0.0, ty],
            [0.0, 0.0, 1.0, 0.0],
            [0.0, 0.0, 0.0, 1.0],
        ]
    }
}

/// The world at one time: geometry ready for ray casting.
pub struct Scene<'w> {
    pub world: &'w World,
    pub bvh: Bvh,
    pub materials: Vec<Material>,
}

impl Scene<'_> {
    /// Street-wise radius around the ego that a scene keeps, metres.
    pub(crate) const RADIUS: f64 = 300.0;
}

const PALETTE: [V3; 10] = [
    [0.72, 0.66, 0.58],
    [0.62, 0.36, 0.28],
    [0.80, 0.78, 0.72],
    [0.45, 0.47, 0.50],
    [0.86, 0.80, 0.62],
    [0.55, 0.60, 0.66],
    [0.68, 0.52, 0.40],
    [0.92, 0.90, 0.86],
    [0.38, 0.30, 0.26],
    [0.70, 0.74, 0.70],
];

const CAR_COLORS: [V3; 9] = [
    [0.85, 0.85, 0.86],
    [0.08, 0.08, 0.09],
    [0.55, 0.56, 0.58],
    [0.65, 0.08, 0.07],
    [0.10, 0.20, 0.50],
    [0.90, 0.90, 0.92],
    [0.30, 0.32, 0.34],
    [0.75, 0.60, 0.15],
    [0.15, 0.35, 0.20],
];

fn aabb(x0: f32, y0: f32, z0: f32, x1: f32, y1: f32, z1: f32) -> Shape {
    Shape::Aabb {
        min: [x0.min(x1), y0.min(y1), z0],
        max: [x0.max(x1), y0.max(y1), z1],
    }
}

impl World {
    /// Street extent along x that worlds populate.
    pub(crate) const X_MIN: f32 = -160.0;
    pub(crate) const X_MAX: f32 = 480.0;

    pub fn generate(seed: u64) -> World {
        let mut r = Rng::fork(seed, 1);
        let lanes = [2u32, 2, 3, 4][r.int(0, 3) as usize];
        let lane_width = r.range(3.0, 3.8) as f32;
        let road_half = lanes as f32 * lane_width / 2.0 + r.range(0.0, 1.5) as f32; // + parking strip
        let sidewalk = r.range(1.8, 5.0) as f32;
        let kerb = r.range(0.10, 0.18) as f32;
        let sun_az = r.range(0.0, std::f64::consts::TAU);
        let sun_el = r.range(0.25, 1.2);
        let sun = [
            (sun_el.cos() * sun_az.cos()) as f32,
            (sun_el.cos() * sun_az.sin()) as f32,
            sun_el.sin() as f32,
        ];
        let overcast = r.range(0.0, 1.0) as f32;
        let sky = Sky {
            sun,
            zenith: [
                0.30 + 0.4 * overcast,
                0.50 + 0.3 * overcast,
                0.85 - 0.1 * overcast,
            ],
            horizon: [0.80 + 0.05 * overcast, 0.85, 0.90],
            exposure: r.range(0.75, 1.25) as f32,
            haze: r.range(250.0, 700.0) as f32,
        };
        let mut w = World {
            seed,
            road_half,
            lane_width,
            lanes,
            sidewalk,
            kerb,
            cross: Vec::new(),
            asphalt: r.range(0.22, 0.36) as f32,
            sky,
            statics: Vec::new(),
            movers: Vec::new(),
            ego_x0: r.range(0.0, 40.0),
            ego_y: 0.0,
            ego_speed: r.range(0.0, 14.0),
        };
        // Ego in one of the right-hand lanes (driving on the right).
        let right_lanes = (lanes / 2).max(1);
        let lane = r.int(0, right_lanes as i64 - 1) as f32;
        w.ego_y = -((lane + 0.5) * lane_width) as f64;
        if lanes == 3 {
            w.ego_y = -(0.5 * lane_width as f64) * r.range(-1.0, 1.0).signum();
        }

        let mut x = Self::X_MIN;
        while x < Self::X_MAX {
            x += r.range(50.0, 160.0) as f32;
            w.cross.push((x, r.range(4.0, 7.5) as f32));
        }
        w.build_statics(&mut r);
        w.build_movers(&mut r);
        w
    }

    fn in_cross(&self, x0: f32, x1: f32) -> bool {
        self.cross.iter().any(|&(c, h)| x1 > c - h && x0 < c + h)
    }

    fn build_statics(&mut self, r: &mut Rng) {
        let (rh, sw, kb) = (self.road_half, self.sidewalk, self.kerb);
        for side in [-1.0f32, 1.0] {
            // Pavement slabs between cross streets (their sides are the kerbs).
            let mut edges = vec![Self::X_MIN];
            for &(c, h) in &self.cross {
                edges.push(c - h);
                edges.push(c + h);
            }
            edges.push(Self::X_MAX);
            let tint = r.range(0.0, 1.0) as f32;
            for seg in edges.chunks(2) {
                if seg.len() == 2 && seg[1] > seg[0] {
                    let far = rh + sw + 40.0;
                    self.statics.push((
                        aabb(seg[0], side * rh, 0.0, seg[1], side * far, kb),
                        Material::Pavement { tint },
                    ));
                }
            }
            // Building row.
            let mut x = Self::X_MIN;
            while x < Self::X_MAX {
                let width = r.range(7.0, 32.0) as f32;
                let gap = if r.chance(0.3) {
                    r.range(1.0, 8.0) as f32
                } else {
                    0.0
                };
                let (x0, x1) = (x + gap, x + gap + width);
                x = x1;
                if self.in_cross(x0 - 1.0, x1 + 1.0) {
                    continue;
                }
                let setback = if r.chance(0.5) {
                    0.0
                } else {
                    r.range(0.0, 4.0) as f32
                };
                let floor = r.range(2.8, 3.8) as f32;
                let floors = r.int(1, 11) as f32;
                let height = floor * floors + r.range(0.0, 1.5) as f32;
                let depth = r.range(8.0, 25.0) as f32;
                let y0 = side * (rh + sw + setback);
                let y1 = side * (rh + sw + setback + depth);
                let base = PALETTE[r.int(0, PALETTE.len() as i64 - 1) as usize];
                let jitter = r.range(0.85, 1.1) as f32;
                let base = [base[0] * jitter, base[1] * jitter, base[2] * jitter];
                let window = [
                    r.range(0.1, 0.3) as f32,
                    r.range(0.15, 0.3) as f32,
                    r.range(0.2, 0.4) as f32,
                ];
                let mat = Material::Facade {
                    base,
                    window,
                    floor,
                    bay: r.range(2.2, 4.5) as f32,
                    seed: r.next_u64() as u32,
                    shop: r.chance(0.4),
                };
                self.statics.push((aabb(x0, y0, kb, x1, y1, height), mat));
            }
            // Background blocks seen through gaps and cross streets.
            let mut x = Self::X_MIN;
            while x < Self::X_MAX + 100.0 {
                let width = r.range(20.0, 60.0) as f32;
                let y0 = side * (rh + sw + r.range(40.0, 90.0) as f32);
                let h = r.range(8.0, 45.0) as f32;
                let mat = Material::Facade {
                    base: PALETTE[r.int(0, PALETTE.len() as i64 - 1) as usize],
                    window: [0.2, 0.22, 0.28],
                    floor: 3.2,
                    bay: 3.5,
                    seed: r.next_u64() as u32,
                    shop: false,
                };
                self.statics
                    .push((aabb(x, y0, 0.0, x + width, y0 + side * 30.0, h), mat));
                x += width + r.range(0.0, 15.0) as f32;
            }
            // Poles with a lamp arm.
            let mut x = Self::X_MIN + r.range(0.0, 20.0) as f32;
            while x < Self::X_MAX {
                if !self.in_cross(x - 1.0, x + 1.0) {
                    let h = r.range(4.5, 9.0) as f32;
                    let rad = r.range(0.07, 0.15) as f32;
                    let y = side * (rh + 0.5);
                    self.statics.push((
                        Shape::Cylinder {
                            x,
                            y,
                            r: rad,
                            z0: kb,
                            z1: h,
                        },
                        Material::Metal { shade: 0.45 },
                    ));
                    if r.chance(0.7) {
                        let arm = r.range(1.0, 2.5) as f32;
                        self.statics.push((
                            aabb(x - 0.1, y, h - 0.25, x + 0.1, y - side * arm, h - 0.05),
                            Material::Metal { shade: 0.4 },
                        ));
                    }
                }
                x += r.range(15.0, 40.0) as f32;
            }
            // Trees.
            let mut x = Self::X_MIN + r.range(0.0, 10.0) as f32;
            while x < Self::X_MAX {
                if r.chance(0.55) && !self.in_cross(x - 3.0, x + 3.0) {
                    let y = side * (rh + sw - r.range(0.6, 1.2) as f32).max(rh + 0.8);
                    let trunk_h = r.range(1.8, 3.5) as f32;
                    let crown = r.range(1.2, 3.0) as f32;
                    self.statics.push((
                        Shape::Cylinder {
                            x,
                            y,
                            r: r.range(0.12, 0.3) as f32,
                            z0: kb,
                            z1: trunk_h + crown * 0.5,
                        },
                        Material::Trunk,
                    ));
                    let tint = [
                        r.range(0.15, 0.35) as f32,
                        r.range(0.35, 0.55) as f32,
                        r.range(0.1, 0.25) as f32,
                    ];
                    self.statics.push((
                        Shape::Sphere {
                            c: [x, y, trunk_h + crown],
                            r: crown,
                        },
                        Material::Foliage {
                            tint,
                            seed: r.next_u64() as u32,
                        },
                    ));
                }
                x += r.range(6.0, 20.0) as f32;
            }
            // Pedestrians on the pavement.
            for _ in 0..r.int(2, 14) {
                let x = r.range(Self::X_MIN as f64, Self::X_MAX as f64) as f32;
                let y = side * (rh + r.range(0.8, sw.max(1.0) as f64) as f32);
                let h = r.range(1.5, 1.9) as f32;
                let color = [
                    r.range(0.1, 0.8) as f32,
                    r.range(0.1, 0.8) as f32,
                    r.range(0.1, 0.8) as f32,
                ];
                self.statics.push((
                    Shape::Cylinder {
                        x,
                        y,
                        r: 0.22,
                        z0: kb,
                        z1: kb + h - 0.25,
                    },
                    Material::Clothes { color },
                ));
                self.statics.push((
                    Shape::Sphere {
                        c: [x, y, kb + h - 0.12],
                        r: 0.12,
                    },
                    Material::Paint {
                        color: [0.75, 0.58, 0.45],
                    },
                ));
            }
            // Parked cars along the kerb.
            let mut x = Self::X_MIN;
            while x < Self::X_MAX {
                let len = r.range(3.8, 5.2) as f32;
                if r.chance(0.55) && !self.in_cross(x - 2.0, x + len + 2.0) {
                    let wid = r.range(1.65, 1.95) as f32;
                    let yc = side * (rh - 0.25 - wid / 2.0);
                    let truck = r.chance(0.12);
                    let h = if truck {
                        r.range(2.2, 3.2)
                    } else {
                        r.range(1.35, 1.7)
                    } as f32;
                    let color = CAR_COLORS[r.int(0, CAR_COLORS.len() as i64 - 1) as usize];
                    push_vehicle(
                        &mut self.statics,
                        x + len / 2.0,
                        yc,
                        len,
                        wid,
                        h,
                        color,
                        truck,
                    );
                }
                x += len + r.range(0.6, 4.0) as f32;
            }
        }
    }

    fn build_movers(&mut self, r: &mut Rng) {
        let n = r.int(3, 14);
        for _ in 0..n {
            let lane = r.int(0, self.lanes as i64 - 1) as f32;
            let y = (lane + 0.5) * self.lane_width - self.lanes as f32 * self.lane_width / 2.0;
            let dir = if y < 0.0 { 1.0 } else { -1.0 };
            let truck = r.chance(0.2);
            self.movers.push(Mover {
                x0: r.range(Self::X_MIN as f64, Self::X_MAX as f64),
                y: y as f64,
                speed: dir * r.range(3.0, 15.0),
                length: if truck {
                    r.range(7.0, 12.0)
                } else {
                    r.range(3.9, 5.0)
                } as f32,
                width: if truck {
                    2.5
                } else {
                    r.range(1.7, 1.95) as f32
                },
                height: if truck {
                    r.range(2.8, 3.6)
                } else {
                    r.range(1.4, 1.7)
                } as f32,
                color: CAR_COLORS[r.int(0, CAR_COLORS.len() as i64 - 1) as usize],
                truck,
            });
        }
    }

    /// Ego pose at time `t` seconds: constant speed along its lane, with a slight yaw
    /// wobble so that cameras are not always street-aligned.
    pub fn ego_pose(&self, t: f64) -> Pose {
        let wobble = 0.03 * (0.7 * t + self.seed as f64 % 7.0).sin();
        Pose {
            x: self.ego_x0 + self.ego_speed * t,
            y: self.ego_y,
            yaw: wobble,
        }
    }

    /// The world at time `t`, with movers placed and those too close to the ego removed.
    /// Only what lies within [`Scene::RADIUS`] of the ego along the street is kept (rays
    /// end at 300 m; haze hides the rest).
    pub fn scene(&self, t: f64) -> Scene<'_> {
        let ego = self.ego_pose(t);
        let near = |s: &Shape| {
            let (lo, hi) = s.bounds();
            hi[0] as f64 > ego.x - Scene::RADIUS && (lo[0] as f64) < ego.x + Scene::RADIUS
        };
        let mut items: Vec<(Shape, Material)> = self
            .statics
            .iter()
            .filter(|(s, _)| near(s))
            .copied()
            .collect();
        for m in &self.movers {
            let span = (Self::X_MAX - Self::X_MIN) as f64;
            let x = Self::X_MIN as f64 + (m.x0 + m.speed * t - Self::X_MIN as f64).rem_euclid(span);
            // Keep clear of the ego car (and of the LiDAR/camera mounts).
            if (x - ego.x).abs() < (m.length as f64) / 2.0 + 4.0 && (m.y - ego.y).abs() < 2.5 {
                continue;
            }
            push_vehicle(
                &mut items, x as f32, m.y as f32, m.length, m.width, m.height, m.color, m.truck,
            );
        }
        let (shapes, materials): (Vec<Shape>, Vec<Material>) = items.into_iter().unzip();
        Scene {
            world: self,
            bvh: Bvh::build(shapes),
            materials,
        }
    }

    /// Albedo of the ground plane (z = 0) at (x, y): asphalt with lane markings and
    /// zebra crossings; kerbside ground beyond the pavements.
    pub fn ground_albedo(&self, x: f32, y: f32) -> V3 {
        let n = fbm(x * 1.7, y * 1.7, self.seed ^ 0x51);
        let fine = hash01((x * 20.0) as i64, (y * 20.0) as i64, 3, self.seed);
        let a = self.asphalt * (0.85 + 0.25 * n) + 0.04 * fine;
        let mut c = [a, a, a * 1.03];
        let ay = y.abs();
        let rh = self.road_half;
        let in_cross = self.cross.iter().find(|&&(cx, h)| (x - cx).abs() < h);
        if ay < rh {
            let paint = 0.82 + 0.08 * fine;
            let white = [paint, paint, paint * 0.97];
            // Edge lines (not across the mouth of a cross street).
            if (ay - (rh - 0.35)).abs() < 0.08 && in_cross.is_none() {
                c = white;
            }
            // Lane separators: dashed 3 m on, 6 m off; centre line double solid.
            let half_w = self.lanes as f32 * self.lane_width / 2.0;
            for k in 1..self.lanes {
                let yk = k as f32 * self.lane_width - half_w;
                let centre = self.lanes.is_multiple_of(2) && k == self.lanes / 2;
                if centre {
                    if ((y - yk).abs() - 0.15).abs() < 0.06 {
                        c = [0.85, 0.75, 0.25];
                    }
                } else if (y - yk).abs() < 0.075 && x.rem_euclid(9.0) < 3.0 {
                    c = white;
                }
            }
            // Zebra crossing before each cross street.
            for &(cx, h) in &self.cross {
                let x0 = cx - h - 4.5;
                if x > x0 && x < x0 + 3.0 && y.rem_euclid(1.2) < 0.6 && ay < rh - 0.5 {
                    c = white;
                }
            }
        } else if in_cross.is_none() {
            // Under or beyond the pavements: earth and grass.
            let g = fbm(x * 0.5, y * 0.5, self.seed ^ 0x77);
            c = [0.25 + 0.1 * g, 0.30 + 0.12 * g, 0.15];
        }
        c
    }
}

#[allow(clippy::too_many_arguments)]
fn push_vehicle(
    out: &mut Vec<(Shape, Material)>,
    xc: f32,
    yc: f32,
    len: f32,
    wid: f32,
    h: f32,
    color: V3,
    truck: bool,
) {
    let (x0, x1) = (xc - len / 2.0, xc + len / 2.0);
    let (y0, y1) = (yc - wid / 2.0, yc + wid / 2.0);
    let paint = Material::Paint { color };
    if truck {
        let cab = len.min(2.4);
        out.push((aabb(x0, y0, 0.45, x1 - cab - 0.1, y1, h), paint));
        out.push((
            aabb(x1 - cab, y0 + 0.05, 0.45, x1, y1 - 0.05, h * 0.8),
            Material::Paint {
                color: [0.8, 0.8, 0.8],
            },
        ));
        out.push((
            aabb(x1 - 0.02, y0 + 0.2, h * 0.45, x1 + 0.02, y1 - 0.2, h * 0.75),
            Material::Glass,
        ));
    } else {
        let belt = 0.25 + 0.5 * (h - 0.25);
        out.push((aabb(x0, y0, 0.28, x1, y1, belt), paint));
        let (c0, c1) = (x0 + 0.22 * len, x1 - 0.25 * len);
        out.push((aabb(c0, y0 + 0.08, belt, c1, y1 - 0.08, h), Material::Glass));
        out.push((
            aabb(
                c0 + 0.15,
                y0 + 0.12,
                h - 0.06,
                c1 - 0.15,
                y1 - 0.12,
                h + 0.001,
            ),
            paint,
        ));
    }
    let wr = 0.33f32;
    for (wx, wy) in [
        (x0 + 0.8, y0 + 0.05),
        (x1 - 0.8, y0 + 0.05),
        (x0 + 0.8, y1 - 0.05),
        (x1 - 0.8, y1 - 0.05),
    ] {
        out.push((
            aabb(wx - wr, wy - 0.12, 0.0, wx + wr, wy + 0.12, 2.0 * wr),
            Material::Tyre,
        ));
    }
}
