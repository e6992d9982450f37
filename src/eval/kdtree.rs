//! A static 3-D k-d tree for nearest-neighbour queries (ICP correspondences and the
//! accuracy/completeness distances): points are permuted in place into an implicit
//! balanced tree — the median of each slice is its node, split on the axis of largest
//! extent — so the tree is one array and a query allocates nothing.

/// A point and its index in the caller's slice.
type Node = ([f32; 3], u32);

pub struct KdTree {
    nodes: Vec<Node>,
    /// The input points by original index (non-finite ones included, never returned).
    by_index: Vec<[f32; 3]>,
    /// Split axis of the node stored at the same position.
    axis: Vec<u8>,
}

fn build(nodes: &mut [Node], axis: &mut [u8]) {
    if nodes.len() <= 1 {
        return;
    }
    let mut lo = [f32::INFINITY; 3];
    let mut hi = [f32::NEG_INFINITY; 3];
    for (p, _) in nodes.iter() {
        for k in 0..3 {
            lo[k] = lo[k].min(p[k]);
            hi[k] = hi[k].max(p[k]);
        }
    }
    let a = (0..3)
        .max_by(|&i, &j| (hi[i] - lo[i]).total_cmp(&(hi[j] - lo[j])))
        .unwrap_or(0);
    let mid = nodes.len() / 2;
    // Ties broken by the original index: the tree does not depend on how the selection
    // algorithm orders equal coordinates.
    nodes.select_nth_unstable_by(mid, |x, y| x.0[a].total_cmp(&y.0[a]).then(x.1.cmp(&y.1)));
    axis[mid] = a as u8;
    let (nl, nr) = nodes.split_at_mut(mid);
    let (al, ar) = axis.split_at_mut(mid);
    build(nl, al);
    build(&mut nr[1..], &mut ar[1..]);
}

impl KdTree {
    /// Builds the tree; non-finite points are dropped (they could never be a nearest
    /// neighbour and would poison the splits).
    pub fn new(points: &[[f32; 3]]) -> KdTree {
        let mut nodes: Vec<Node> = points
            .iter()
            .enumerate()
            .filter(|(_, p)| p.iter().all(|c| c.is_finite()))
            .map(|(i, p)| (*p, i as u32))
            .collect();
        let mut axis = vec![0u8; nodes.len()];
        build(&mut nodes, &mut axis);
        KdTree {
            nodes,
            by_index: points.to_vec(),
            axis,
        }
    }

    pub fn len(&self) -> usize {
        self.nodes.len()
    }

    pub fn is_empty(&self) -> bool {
        self.nodes.is_empty()
    }

    /// The point at index `i` of the slice given to [`KdTree::new`] (what the indices
    /// returned by [`KdTree::nearest`] refer to).
    pub fn point(&self, i: usize) -> [f32; 3] {
        self.by_index[i]
    }

    /// The nearest point to `q`: (index in the slice given to [`KdTree::new`], squared
    /// distance). `None` when the tree is empty or `q` is not finite. Among equidistant
    /// points the lowest index wins, as a brute-force scan would give.
    pub fn nearest(&self, q: [f32; 3]) -> Option<(usize, f32)> {
        if self.nodes.is_empty() || !q.iter().all(|c| c.is_finite()) {
            return None;
        }
        let mut best = (u32::MAX, f32::INFINITY);
        self.search(0, self.nodes.len(), q, &mut best);
        (best.0 != u32::MAX).then_some((best.0 as usize, best.1))
    }

    fn search(&self, lo: usize, hi: usize, q: [f32; 3], best: &mut (u32, f32)) {
        if lo >= hi {
            return;
        }
        let mid = lo + (hi - lo) / 2;
        let (p, i) = self.nodes[mid];
        let d2 = (p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2) + (p[2] - q[2]).powi(2);
        if d2 < best.1 || (d2 == best.1 && i < best.0) {
            *best = (i, d2);
        }
        if hi - lo == 1 {
            return;
        }
        let a = self.axis[mid] as usize;
        let diff = q[a] - p[a];
        let (near, far) = if diff < 0.0 {
            ((lo, mid), (mid + 1, hi))
        } else {
            ((mid + 1, hi), (lo, mid))
        };
        self.search(near.0, near.1, q, best);
        // `<=` so that an equidistant point with a lower index on the far side is found.
        if diff * diff <= best.1 {
            self.search(far.0, far.1, q, best);
        }
    }
}
