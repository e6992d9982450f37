//! Ray-casting geometry: axis-aligned boxes, vertical cylinders and spheres in a binary
//! bounding-volume hierarchy, plus the ground plane z = 0.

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
    Aabb { min: V3, max: V3 },
    /// Vertical cylinder with axis (x, y), radius r, from z0 to z1 (capped).
    Cylinder { x: f32, y: f32, r: f32, z0: f32, z1: f32 },
    Sphere { c: V3, r: f32 },
}

impl Shape {
    pub fn bounds(&self) -> (V3, V3) {
        match *self {
            Shape::Aabb { min, max } => (min, max),
            Shape::Cylinder { x, y, r, z0, z1 } => ([x - r, y - r, z0], [x + r, y + r, z1]),
            Shape::Sphere { c, r } => ([c[0] - r, c[1] - r, c[2] - r], [c[0] + r, c[1] + r, c[2] + r]),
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
                    let (lo, hi, s) = if ta < tb { (ta, tb, -1.0) } else { (tb, ta, 1.0) };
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

#[inline]
fn slab(min: V3, max: V3, o: V3, inv: V3, tmax: f32) -> Option<f32> {
    let mut t0 = 0.0f32;
    let mut t1 = tmax;
    for a in 0..3 {
        let ta = (min[a] - o[a]) * inv[a];
        let tb = (max[a] - o[a]) * inv[a];
        t0 = t0.max(ta.min(tb));
        t1 = t1.min(ta.max(tb));
    }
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
        Bvh { nodes, order, shapes }
    }

    fn build_rec(bounds: &[(V3, V3)], order: &mut [u32], lo: usize, hi: usize, nodes: &mut Vec<Node>) -> usize {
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
        nodes.push(Node { min, max, first: lo as u32, count: (hi - lo) as u32 });
        if hi - lo <= 4 {
            return idx;
        }
        let ext = [max[0] - min[0], max[1] - min[1], max[2] - min[2]];
        let axis = (0..3).max_by(|&a, &b| ext[a].total_cmp(&ext[b])).unwrap_or(0);
        let centre = |i: u32| {
            let (a, b) = bounds[i as usize];
            a[axis] + b[axis]
        };
        order[lo..hi].sort_by(|&a, &b| centre(a).total_cmp(&centre(b)).then(a.cmp(&b)));
        let mid = (lo + hi) / 2;
        Self::build_rec(bounds, order, lo, mid, nodes);
        let right = Self::build_rec(bounds, order, mid, hi, nodes);
        nodes[idx].first = right as u32;
        nodes[idx].count = 0;
        idx
    }

    /// Nearest hit along o + t·d, t in (1e-4, tmax).
    pub fn hit(&self, o: V3, d: V3, tmax: f32) -> Option<(f32, V3, usize)> {
        if self.nodes.is_empty() {
            return None;
        }
        let inv = [1.0 / d[0], 1.0 / d[1], 1.0 / d[2]];
        let mut best: Option<(f32, V3, usize)> = None;
        let mut limit = tmax;
        let mut stack = [0u32; 64];
        let mut sp = 1usize;
        while sp > 0 {
            sp -= 1;
            let ni = stack[sp];
            let node = self.nodes[ni as usize];
            if slab(node.min, node.max, o, inv, limit).is_none() {
                continue;
            }
            if node.count > 0 {
                for &si in &self.order[node.first as usize..(node.first + node.count) as usize] {
                    if let Some((t, n)) = self.shapes[si as usize].intersect(o, d, inv, 1e-4, limit) {
                        limit = t;
                        best = Some((t, n, si as usize));
                    }
                }
            } else if sp + 2 <= stack.len() {
                stack[sp] = node.first;
                stack[sp + 1] = ni + 1;
                sp += 2;
            }
        }
        best
    }
}
