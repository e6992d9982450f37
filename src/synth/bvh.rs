//! Ray-casting geometry: axis-aligned boxes, vertical cylinders and spheres in a binary
//! bounding-volume hierarchy, plus the ground plane z = 0.

use std::cell::Cell;

mod tile;
pub use tile::{pyramid_planes, RayTile, TILE_RAYS};

pub type V3 = [f32; 3];

#[inline]
pub fn sub(a: V3, b: V3) -> V3 {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}
#[inline]
pub fn dot(a: V3, b: V3) -> f32 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}
#[inline]
pub fn add_scaled(a: V3, d: V3, t: f32) -> V3 {
    [a[0] + d[0] * t, a[1] + d[1] * t, a[2] + d[2] * t]
}

#[derive(Debug, Clone, Copy)]
pub enum Shape {
    Aabb {
        min: V3,
        max: V3,
    },
    /// Vertical cylinder with axis (x, y), radius r, from z0 to z1 (capped).
    Cylinder {
        x: f32,
        y: f32,
        r: f32,
        z0: f32,
        z1: f32,
    },
    Sphere {
        c: V3,
        r: f32,
    },
}

impl Shape {
    pub fn bounds(&self) -> (V3, V3) {
        match *self {
            Shape::Aabb { min, max } => (min, max),
            Shape::Cylinder { x, y, r, z0, z1 } => ([x - r, y - r, z0], [x + r, y + r, z1]),
            Shape::Sphere { c, r } => (
                [c[0] - r, c[1] - r, c[2] - r],
                [c[0] + r, c[1] + r, c[2] + r],
            ),
        }
    }

    /// Nearest hit in (tmin, tmax): (t, outward normal).
    #[inline]
    pub fn intersect(&self, o: V3, d: V3, inv: V3, tmin: f32, tmax: f32) -> Option<(f32, V3)> {
        match *self {
            Shape::Aabb { min, max } => {
                let mut t0 = tmin;
                let mut t1 = tmax;
                let mut axis = 0usize;
                let mut sign = 1.0f32;
                for a in 0..3 {
                    let ta = (min[a] - o[a]) * inv[a];
                    let tb = (max[a] - o[a]) * inv[a];
                    let (lo, hi, s) = if ta < tb {
                        (ta, tb, -1.0)
                    } else {
                        (tb, ta, 1.0)
                    };
                    if lo > t0 {
                        t0 = lo;
                        axis = a;
                        sign = s;
                    }
                    t1 = t1.min(hi);
                    if t0 > t1 {
                        return None;
                    }
                }
                if t0 <= tmin {
                    return None; // origin inside or behind: no front-face hit
                }
                let mut n = [0.0; 3];
                n[axis] = sign;
                Some((t0, n))
            }
            Shape::Cylinder { x, y, r, z0, z1 } => {
                let ox = o[0] - x;
                let oy = o[1] - y;
                let a = d[0] * d[0] + d[1] * d[1];
                let mut best: Option<(f32, V3)> = None;
                if a > 1e-12 {
                    let b = ox * d[0] + oy * d[1];
                    let c = ox * ox + oy * oy - r * r;
                    let disc = b * b - a * c;
                    if disc >= 0.0 {
                        let t = (-b - disc.sqrt()) / a;
                        if t > tmin && t < tmax {
                            let z = o[2] + d[2] * t;
                            if z >= z0 && z <= z1 {
                                best = Some((t, [(ox + d[0] * t) / r, (oy + d[1] * t) / r, 0.0]));
                            }
                        }
                    }
                }
                // Top cap.
                if d[2].abs() > 1e-12 {
                    let t = (z1 - o[2]) / d[2];
                    if t > tmin && t < best.map_or(tmax, |b| b.0) {
                        let (px, py) = (ox + d[0] * t, oy + d[1] * t);
                        if px * px + py * py <= r * r {
                            best = Some((t, [0.0, 0.0, 1.0]));
                        }
                    }
                }
                best
            }
            Shape::Sphere { c, r } => {
                let oc = sub(o, c);
                let b = dot(oc, d);
                let cc = dot(oc, oc) - r * r;
                let disc = b * b - cc;
                if disc < 0.0 {
                    return None;
                }
                let t = -b - disc.sqrt();
                if t > tmin && t < tmax {
                    let p = add_scaled(oc, d, t);
                    Some((t, [p[0] / r, p[1] / r, p[2] / r]))
                } else {
                    None
                }
            }
        }
    }
}

#[derive(Debug, Clone, Copy)]
struct Node {
    min: V3,
    max: V3,
    /// Leaf: first primitive index and count (count > 0). Inner: left child = this + 1,
    /// right child = `first`, count = 0.
    first: u32,
    count: u32,
}

/// A bounding-volume hierarchy over shapes; `hit` returns (t, normal, shape index).
pub struct Bvh {
    nodes: Vec<Node>,
    order: Vec<u32>,
    shapes: Vec<Shape>,
}

#[inline(always)]
fn fmin(a: f32, b: f32) -> f32 {
    if a < b {
        a
    } else {
        b
    }
}

#[inline(always)]
fn fmax(a: f32, b: f32) -> f32 {
    if a > b {
        a
    } else {
        b
    }
}

/// Entry distance of the ray into a box, if it enters before `tmax`. `oi` = origin × inv.
#[inline(always)]
fn slab(min: V3, max: V3, inv: V3, oi: V3, tmax: f32) -> Option<f32> {
    let tx0 = min[0] * inv[0] - oi[0];
    let tx1 = max[0] * inv[0] - oi[0];
    let ty0 = min[1] * inv[1] - oi[1];
    let ty1 = max[1] * inv[1] - oi[1];
    let tz0 = min[2] * inv[2] - oi[2];
    let tz1 = max[2] * inv[2] - oi[2];
    let t0 = fmax(
        fmax(fmin(tx0, tx1), fmin(ty0, ty1)),
        fmax(fmin(tz0, tz1), 0.0),
    );
    let t1 = fmin(
        fmin(fmax(tx0, tx1), fmax(ty0, ty1)),
        fmin(fmax(tz0, tz1), tmax),
    );
    (t0 <= t1).then_some(t0)
}

impl Bvh {
    pub fn build(shapes: Vec<Shape>) -> Bvh {
        let mut order: Vec<u32> = (0..shapes.len() as u32).collect();
        let bounds: Vec<(V3, V3)> = shapes.iter().map(Shape::bounds).collect();
        let mut nodes = Vec::with_capacity(2 * shapes.len().max(1));
        if !shapes.is_empty() {
            Self::build_rec(&bounds, &mut order, 0, shapes.len(), &mut nodes);
        }
        Bvh {
            nodes,
            order,
            shapes,
        }
    }

    fn build_rec(
        bounds: &[(V3, V3)],
        order: &mut [u32],
        lo: usize,
        hi: usize,
        nodes: &mut Vec<Node>,
    ) -> usize {
        let mut min = [f32::INFINITY; 3];
        let mut max = [f32::NEG_INFINITY; 3];
        for &i in &order[lo..hi] {
            let (a, b) = bounds[i as usize];
            for k in 0..3 {
                min[k] = min[k].min(a[k]);
                max[k] = max[k].max(b[k]);
            }
        }
        let idx = nodes.len();
        nodes.push(Node {
            min,
            max,
            first: lo as u32,
            count: (hi - lo) as u32,
        });
        if hi - lo <= 2 {
            return idx;
        }
        let Some((_axis, mid)) = Self::sah_split(bounds, order, lo, hi) else {
            return idx;
        };
        Self::build_rec(bounds, order, lo, mid, nodes);
        let right = Self::build_rec(bounds, order, mid, hi, nodes);
        nodes[idx].first = right as u32;
        nodes[idx].count = 0;
        idx
    }

    /// Surface-area-heuristic split over sorted centroids on each axis; sorts
    /// `order[lo..hi]` along the chosen axis and returns (axis, split index), or `None`
    /// when keeping a leaf is cheaper.
    fn sah_split(
        bounds: &[(V3, V3)],
        order: &mut [u32],
        lo: usize,
        hi: usize,
    ) -> Option<(usize, usize)> {
        fn area(min: V3, max: V3) -> f32 {
            let e = [
                (max[0] - min[0]).max(0.0),
                (max[1] - min[1]).max(0.0),
                (max[2] - min[2]).max(0.0),
            ];
            e[0] * e[1] + e[1] * e[2] + e[2] * e[0]
        }
        let n = hi - lo;
        let mut best: Option<(f32, usize, usize)> = None;
        let mut right_area = vec![0f32; n];
        for axis in 0..3 {
            let key = |i: u32| {
                let (a, b) = bounds[i as usize];
                a[axis] + b[axis]
            };
            order[lo..hi].sort_by(|&a, &b| key(a).total_cmp(&key(b)).then(a.cmp(&b)));
            let (mut rmin, mut rmax) = ([f32::INFINITY; 3], [f32::NEG_INFINITY; 3]);
            for k in (1..n).rev() {
                let (a, b) = bounds[order[lo + k] as usize];
                for j in 0..3 {
                    rmin[j] = rmin[j].min(a[j]);
                    rmax[j] = rmax[j].max(b[j]);
                }
                right_area[k] = area(rmin, rmax);
            }
            let (mut lmin, mut lmax) = ([f32::INFINITY; 3], [f32::NEG_INFINITY; 3]);
            for k in 1..n {
                let (a, b) = bounds[order[lo + k - 1] as usize];
                for j in 0..3 {
                    lmin[j] = lmin[j].min(a[j]);
                    lmax[j] = lmax[j].max(b[j]);
                }
                let cost = area(lmin, lmax) * k as f32 + right_area[k] * (n - k) as f32;
                if best.is_none_or(|b| cost < b.0) {
                    best = Some((cost, axis, lo + k));
                }
            }
        }
        let (cost, axis, mid) = best?;
        // Leaf cost: every primitive tested against the whole box (traversal ≈ 1 test).
        let (mut min, mut max) = ([f32::INFINITY; 3], [f32::NEG_INFINITY; 3]);
        for &i in &order[lo..hi] {
            let (a, b) = bounds[i as usize];
            for j in 0..3 {
                min[j] = min[j].min(a[j]);
                max[j] = max[j].max(b[j]);
            }
        }
        if n <= 4 && cost >= area(min, max) * n as f32 {
            return None;
        }
        let key = |i: u32| {
            let (a, b) = bounds[i as usize];
            a[axis] + b[axis]
        };
        order[lo..hi].sort_by(|&a, &b| key(a).total_cmp(&key(b)).then(a.cmp(&b)));
        Some((axis, mid))
    }

    /// Nearest hit along o + t·d, t in (1e-4, tmax). Children are visited near-first.
    pub fn hit(&self, o: V3, d: V3, tmax: f32) -> Option<(f32, V3, usize)> {
        self.traverse(o, d, tmax, false)
    }

    /// Whether anything lies along o + t·d for t in (1e-4, tmax) (shadow rays: stops at
    /// the first hit).
    pub fn occluded(&self, o: V3, d: V3, tmax: f32) -> bool {
        self.traverse(o, d, tmax, true).is_some()
    }

    fn traverse(&self, o: V3, d: V3, tmax: f32, any: bool) -> Option<(f32, V3, usize)> {
        let inv = tile::safe_inv(d);
        let oi = [o[0] * inv[0], o[1] * inv[1], o[2] * inv[2]];
        let limit = Cell::new(tmax);
        let mut best: Option<(f32, V3, usize)> = None;
        self.walk(
            |node| slab(node.min, node.max, inv, oi, limit.get()),
            |entry| entry <= limit.get(),
            |bvh, shapes| {
                for &si in shapes {
                    let shape = &bvh.shapes[si as usize];
                    if let Some((t, n)) = shape.intersect(o, d, inv, 1e-4, limit.get()) {
                        limit.set(t);
                        best = Some((t, n, si as usize));
                        if any {
                            return false;
                        }
                    }
                }
                true
            },
        );
        best
    }

    /// Front-to-back walk: `visit(node)` gives a node's sort key (smaller first) or `None`
    /// to skip it; `keep(key)` re-checks a node when it is popped (leaves met meanwhile may
    /// have ruled it out); `leaf(bvh, shapes)` handles a leaf and returns whether to go on.
    fn walk(
        &self,
        visit: impl Fn(&Node) -> Option<f32>,
        keep: impl Fn(f32) -> bool,
        mut leaf: impl FnMut(&Bvh, &[u32]) -> bool,
    ) {
        let Some(root) = self.nodes.first() else {
            return;
        };
        let Some(key) = visit(root) else {
            return;
        };
        let mut stack = [(0u32, key); 64];
        let mut sp = 1usize;
        while sp > 0 {
            sp -= 1;
            let (ni, key) = stack[sp];
            if !keep(key) {
                continue;
            }
            let node = &self.nodes[ni as usize];
            if node.count > 0 {
                let shapes = &self.order[node.first as usize..(node.first + node.count) as usize];
                if !leaf(self, shapes) {
                    return;
                }
                continue;
            }
            let (l, r) = (ni + 1, node.first);
            let kl = visit(&self.nodes[l as usize]);
            let kr = visit(&self.nodes[r as usize]);
            if sp + 2 > stack.len() {
                continue; // unreachable for trees of < 2^60 leaves; never overflow
            }
            // Far child below, near child on top.
            match (kl, kr) {
                (Some(a), Some(b)) => {
                    let (near, far) = if a <= b {
                        ((l, a), (r, b))
                    } else {
                        ((r, b), (l, a))
                    };
                    stack[sp] = far;
                    stack[sp + 1] = near;
                    sp += 2;
                }
                (Some(a), None) => {
                    stack[sp] = (l, a);
                    sp += 1;
                }
                (None, Some(b)) => {
                    stack[sp] = (r, b);
                    sp += 1;
                }
                (None, None) => {}
            }
        }
    }
}
