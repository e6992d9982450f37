//! Tiles of coherent rays traversing the BVH together: a node is tested once per tile with
//! a conservative bound of all its rays, instead of once per ray. Two kinds of coherence
//! occur in the renderer:
//!
//! - **Primary rays** of one camera tile share the camera's origin and lie inside the
//!   pyramid of the tile's corner rays: a node is visited when its box meets that pyramid and
//!   is nearer than the farthest ray's current hit (t along a unit ray ≥ the box's distance).
//! - **Shadow rays** of a tile share the sun's direction: a node is visited when the segment
//!   `[0, tmax]·s` meets the box grown by the extent of the rays' origins (the Minkowski
//!   difference of the box and the origins' bounding box).
//!
//! Leaves test every still-active ray of the tile with the same [`Shape::intersect`] as the
//! single-ray traversal, so the nearest distance of every ray is exactly the one
//! [`Bvh::hit`] finds (only which of two shapes at exactly equal distance wins may differ),
//! and occlusion is exactly [`Bvh::occluded`]'s.

use std::cell::Cell;

use super::{dot, sub, Bvh, Node, V3};

/// Rays per tile (8×8 pixels).
pub const TILE_RAYS: usize = 64;

/// Up to [`TILE_RAYS`] rays: directions (unit for primary rays), their inverses, the
/// distance limit per ray (in: where the ray stops — ground or range; out: nearest hit) and
/// what was hit.
#[derive(Clone)]
pub struct RayTile {
    pub len: usize,
    pub dir: [V3; TILE_RAYS],
    inv: [V3; TILE_RAYS],
    pub tmax: [f32; TILE_RAYS],
    /// Shape index of the nearest hit (`u32::MAX`: none before `tmax`).
    pub shape: [u32; TILE_RAYS],
    pub normal: [V3; TILE_RAYS],
}

impl Default for RayTile {
    fn default() -> Self {
        RayTile {
            len: 0,
            dir: [[0.0; 3]; TILE_RAYS],
            inv: [[0.0; 3]; TILE_RAYS],
            tmax: [0.0; TILE_RAYS],
            shape: [u32::MAX; TILE_RAYS],
            normal: [[0.0; 3]; TILE_RAYS],
        }
    }
}

/// The single-ray traversal's inverse (axis-parallel rays: a huge finite inverse keeps the
/// slab arithmetic NaN-free).
#[inline]
pub(super) fn safe_inv(d: V3) -> V3 {
    let f = |x: f32| {
        if x.abs() > 1e-20 {
            1.0 / x
        } else {
            1e20f32.copysign(x)
        }
    };
    [f(d[0]), f(d[1]), f(d[2])]
}

impl RayTile {
    /// Clears the tile.
    pub fn clear(&mut self) {
        self.len = 0;
    }

    /// Adds a ray with direction `d` that stops at `tmax`.
    pub fn push(&mut self, d: V3, tmax: f32) {
        let i = self.len;
        assert!(i < TILE_RAYS, "tile is full");
        self.dir[i] = d;
        self.inv[i] = safe_inv(d);
        self.tmax[i] = tmax;
        self.shape[i] = u32::MAX;
        self.len += 1;
    }

    fn limit(&self) -> f32 {
        self.tmax[..self.len]
            .iter()
            .fold(f32::NEG_INFINITY, |m, &t| m.max(t))
    }
}

/// Inward normals of the four side planes through the origin of the pyramid spanned by
/// `corners` (in order around the tile) — a point x is inside when n·(x − o) ≥ 0 for all
/// four. `centre` is a direction inside, used to orient them.
pub fn pyramid_planes(corners: [V3; 4], centre: V3) -> [V3; 4] {
    let mut planes = [[0.0; 3]; 4];
    for k in 0..4 {
        let (a, b) = (corners[k], corners[(k + 1) % 4]);
        let mut n = [
            a[1] * b[2] - a[2] * b[1],
            a[2] * b[0] - a[0] * b[2],
            a[0] * b[1] - a[1] * b[0],
        ];
        if dot(n, centre) < 0.0 {
            n = [-n[0], -n[1], -n[2]];
        }
        planes[k] = n;
    }
    planes
}

impl Bvh {
    /// Nearest hits of a tile of rays from the common origin `o`, all inside the pyramid
    /// `planes` (see [`pyramid_planes`]): fills `tile.tmax`, `tile.shape` and `tile.normal`
    /// exactly as [`Bvh::hit`] per ray would (up to ties).
    pub fn hit_tile(&self, o: V3, planes: &[V3; 4], tile: &mut RayTile) {
        // The farthest any ray of the tile may still reach (squared): boxes beyond it hold
        // nothing nearer than what every ray has already found.
        let limit2 = Cell::new(tile.limit() * tile.limit());
        self.walk(
            |node| {
                // Outside one side plane: every corner of the box is behind it.
                for n in planes {
                    let p = [
                        if n[0] > 0.0 { node.max[0] } else { node.min[0] },
                        if n[1] > 0.0 { node.max[1] } else { node.min[1] },
                        if n[2] > 0.0 { node.max[2] } else { node.min[2] },
                    ];
                    if dot(*n, sub(p, o)) < 0.0 {
                        return None;
                    }
                }
                let d2 = box_distance2(node, o);
                (d2 <= limit2.get()).then_some(d2)
            },
            |d2| d2 <= limit2.get(),
            |bvh, shapes| {
                for &si in shapes {
                    let shape = &bvh.shapes[si as usize];
                    for i in 0..tile.len {
                        if let Some((t, n)) =
                            shape.intersect(o, tile.dir[i], tile.inv[i], 1e-4, tile.tmax[i])
                        {
                            tile.tmax[i] = t;
                            tile.shape[i] = si;
                            tile.normal[i] = n;
                        }
                    }
                }
                limit2.set(tile.limit() * tile.limit());
                true
            },
        );
    }

    /// Occlusion of rays from `origins[i]` along the common direction `d` for t in
    /// (1e-4, `tmax`): `occluded[i]` is set exactly as [`Bvh::occluded`] per ray would.
    pub fn occluded_tile(&self, origins: &[V3], d: V3, tmax: f32, occluded: &mut [bool]) {
        let n = origins.len().min(occluded.len());
        occluded[..n].fill(false);
        if n == 0 {
            return;
        }
        let (mut lo, mut hi) = ([f32::INFINITY; 3], [f32::NEG_INFINITY; 3]);
        for p in &origins[..n] {
            for k in 0..3 {
                lo[k] = lo[k].min(p[k]);
                hi[k] = hi[k].max(p[k]);
            }
        }
        let inv = safe_inv(d);
        let mut open = n;
        self.walk(
            |node| {
                // The segment from 0 along d against the box minus the origins' box.
                let (min, max) = (sub(node.min, hi), sub(node.max, lo));
                let (mut t0, mut t1) = (0.0f32, tmax);
                for k in 0..3 {
                    let (a, b) = (min[k] * inv[k], max[k] * inv[k]);
                    t0 = t0.max(a.min(b));
                    t1 = t1.min(a.max(b));
                }
                (t0 <= t1).then_some(t0)
            },
            |_| true,
            |bvh, shapes| {
                for &si in shapes {
                    let shape = &bvh.shapes[si as usize];
                    for i in 0..n {
                        if !occluded[i] && shape.intersect(origins[i], d, inv, 1e-4, tmax).is_some()
                        {
                            occluded[i] = true;
                            open -= 1;
                        }
                    }
                }
                open > 0
            },
        );
    }
}

/// Squared distance from `o` to the node's box (0 inside).
#[inline]
fn box_distance2(node: &Node, o: V3) -> f32 {
    let mut d2 = 0.0;
    for k in 0..3 {
        let e = (node.min[k] - o[k]).max(0.0).max(o[k] - node.max[k]);
        d2 += e * e;
    }
    d2
}
