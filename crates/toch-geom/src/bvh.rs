//! A compact binary BVH specialised for first-hit and any-hit ray casts on triangles.
//!
//! Why not parry3d's BVH for rays: parry's best-first traversal measured ~2 M rays/s on a
//! 16k-triangle scan, and its slab test on the exact, flat box of an axis-aligned triangle
//! rejected a ray through that triangle's edge. This tree is built as a binary tree with
//! binned SAH, then collapsed into a 4-wide tree whose four child boxes are tested at once
//! with SSE lanes. Triangle corners are laid out in leaf order; traversal is depth-first,
//! nearest child first, with a fixed stack that remembers each entry distance. Slab tests
//! are conservative (Ize 2013): box exits are scaled by `1 + 2γ₃`, so no ray that hits a
//! triangle is culled by rounding. With the watertight triangle test this makes ray
//! casts watertight.
//!
//! Refitting (same topology, moved vertices) recomputes boxes bottom-up in one pass.

use glam::{BVec4A, Vec3, Vec3A, Vec4};

/// Leaves hold at most this many triangles (unless they cannot be split).
const MAX_LEAF: usize = 4;
/// SAH bins per axis.
const BINS: usize = 12;
/// Depth cap: deeper subtrees become leaves; the traversal stack is sized from it.
const MAX_DEPTH: usize = 60;
/// Ize's robust-traversal factor 1 + 2γ₃, γₙ = n·ε/(1 − n·ε) with ε = 2⁻²⁴.
const EXIT_SCALE: f32 = 1.0 + 2.0 * (3.0 * f32::EPSILON * 0.5) / (1.0 - 3.0 * f32::EPSILON * 0.5);

#[derive(Clone, Copy, Debug)]
struct Node {
    min: Vec3A,
    max: Vec3A,
    /// Leaf: index of the first triangle in `tris`; inner: index of the left child (the
    /// right child is `first + 1`).
    first: u32,
    /// Number of triangles for a leaf, 0 for an inner node.
    count: u32,
}

/// A 4-wide node: lane `i` describes child `i`. Lane kinds: `count[i] > 0` is a leaf
/// over `tris[child[i]..child[i] + count[i]]`; `count[i] == 0` with `child[i] != EMPTY`
/// is an inner child (an index into `nodes`); `child[i] == EMPTY` is unused.
#[derive(Clone, Copy, Debug)]
struct Node4 {
    min: [Vec4; 3],
    max: [Vec4; 3],
    child: [u32; 4],
    count: [u32; 4],
}

const EMPTY: u32 = u32::MAX;

/// Ray BVH over a triangle mesh (see the module docs).
#[derive(Clone, Debug)]
pub(crate) struct RayBvh {
    nodes: Vec<Node4>,
    /// Triangle ids in leaf order.
    order: Vec<u32>,
    /// Corners of `order[i]`, in leaf order (for locality in the hot loop).
    tris: Vec<[Vec3; 3]>,
}

/// A ray prepared for the watertight ray-triangle test of Woop, Benthin & Wald (JCGT 2013)
/// and for slab tests.
#[derive(Clone, Copy)]
pub(crate) struct PreparedRay {
    origin: Vec3A,
    /// The dominant axis of the direction; the triangle test is specialised on it.
    kz: usize,
    origin4: [Vec4; 3],
    inv4: [Vec4; 3],
    shear: Vec3,
}

impl PreparedRay {
    /// `dir` must be finite and non-zero (not necessarily unit: `t` is in units of it).
    pub(crate) fn new(origin: Vec3, dir: Vec3) -> Self {
        let ad = dir.abs();
        let kz = if ad.x >= ad.y && ad.x >= ad.z {
            0
        } else if ad.y >= ad.z {
            1
        } else {
            2
        };
        // Woop et al. swap kx and ky when dir[kz] < 0 to keep the winding; a double-sided
        // test accepts either winding and the barycentrics are unchanged, so no swap.
        let (kx, ky) = ((kz + 1) % 3, (kz + 2) % 3);
        let inv = dir.recip();
        PreparedRay {
            origin: origin.into(),
            kz,
            origin4: [
                Vec4::splat(origin.x),
                Vec4::splat(origin.y),
                Vec4::splat(origin.z),
            ],
            inv4: [Vec4::splat(inv.x), Vec4::splat(inv.y), Vec4::splat(inv.z)],
            shear: Vec3::new(dir[kx] / dir[kz], dir[ky] / dir[kz], 1.0 / dir[kz]),
        }
    }

    /// Entry distances into the four child boxes of `n`, and the mask of lanes entered
    /// before `max_t`.
    #[inline(always)]
    fn slab4(&self, n: &Node4, max_t: f32) -> (Vec4, u32) {
        let mut near = Vec4::ZERO;
        let mut far = Vec4::splat(f32::INFINITY);
        for k in 0..3 {
            let t0 = (n.min[k] - self.origin4[k]) * self.inv4[k];
            let t1 = (n.max[k] - self.origin4[k]) * self.inv4[k];
            near = near.max(t0.min(t1));
            far = far.min(t0.max(t1));
        }
        let far = far * EXIT_SCALE;
        let hit: BVec4A = near.cmple(far) & near.cmplt(Vec4::splat(max_t));
        (near, hit.bitmask())
    }

    /// Hit distance and barycentrics (on a, b, c) for `0 ≤ t < max_t`; double-sided.
    #[inline(always)]
    pub(crate) fn triangle<const KZ: usize>(
        &self,
        [a, b, c]: [Vec3; 3],
        max_t: f32,
    ) -> Option<(f32, [f32; 3])> {
        // Compile-time axes: indexing a Vec3 by a constant is a plain field access.
        let (kx, ky, kz) = ((KZ + 1) % 3, (KZ + 2) % 3, KZ);
        let s = self.shear;
        let o = Vec3::from(self.origin);
        let (a, b, c) = (a - o, b - o, c - o);
        let ax = a[kx] - s.x * a[kz];
        let ay = a[ky] - s.y * a[kz];
        let bx = b[kx] - s.x * b[kz];
        let by = b[ky] - s.y * b[kz];
        let cx = c[kx] - s.x * c[kz];
        let cy = c[ky] - s.y * c[kz];
        let mut u = cx * by - cy * bx;
        let mut v = ax * cy - ay * cx;
        let mut w = bx * ay - by * ax;
        if u == 0.0 || v == 0.0 || w == 0.0 {
            // On an edge in f32: decide in f64 so that both neighbours agree.
            let (ax, ay, bx, by, cx, cy) = (
                ax as f64, ay as f64, bx as f64, by as f64, cx as f64, cy as f64,
            );
            u = (cx * by - cy * bx) as f32;
            v = (ax * cy - ay * cx) as f32;
            w = (bx * ay - by * ax) as f32;
        }
        if (u < 0.0 || v < 0.0 || w < 0.0) && (u > 0.0 || v > 0.0 || w > 0.0) {
            return None;
        }
        let det = u + v + w;
        if det == 0.0 {
            return None;
        }
        let t = (u * (s.z * a[kz]) + v * (s.z * b[kz]) + w * (s.z * c[kz])) / det;
        if !(t >= 0.0 && t < max_t) {
            return None;
        }
        let inv = 1.0 / det;
        Some((t, [u * inv, v * inv, w * inv]))
    }
}

impl RayBvh {
    pub(crate) fn new(vertices: &[Vec3], faces: &[[u32; 3]]) -> RayBvh {
        let tri = |f: &[u32; 3]| f.map(|k| vertices[k as usize]);
        let centroids: Vec<Vec3> = faces
            .iter()
            .map(|f| {
                let [a, b, c] = tri(f);
                (a + b + c) / 3.0
            })
            .collect();
        let boxes: Vec<(Vec3, Vec3)> = faces
            .iter()
            .map(|f| {
                let [a, b, c] = tri(f);
                (a.min(b).min(c), a.max(b).max(c))
            })
            .collect();
        let mut order: Vec<u32> = (0..faces.len() as u32).collect();
        let mut binary = Vec::with_capacity(2 * faces.len().div_ceil(MAX_LEAF));
        binary.push(Node {
            min: Vec3A::ZERO,
            max: Vec3A::ZERO,
            first: 0,
            count: 0,
        });
        let mut builder = Builder {
            centroids: &centroids,
            boxes: &boxes,
            nodes: &mut binary,
        };
        builder.build(0, &mut order, 0, 0);
        let mut nodes = Vec::with_capacity(binary.len() / 2 + 1);
        collapse(&binary, 0, &mut nodes);
        let tris = order.iter().map(|&t| tri(&faces[t as usize])).collect();
        RayBvh { nodes, order, tris }
    }

    /// Moves the triangles to new vertex positions (same faces) and refits the boxes.
    pub(crate) fn refit(&mut self, vertices: &[Vec3], faces: &[[u32; 3]]) {
        for (slot, &t) in self.tris.iter_mut().zip(&self.order) {
            *slot = faces[t as usize].map(|k| vertices[k as usize]);
        }
        // Children always sit after their parent, so a reverse sweep sees them first.
        for i in (0..self.nodes.len()).rev() {
            let n = self.nodes[i];
            let mut updated = n;
            for lane in 0..4 {
                let (lo, hi) = if n.child[lane] == EMPTY {
                    continue;
                } else if n.count[lane] > 0 {
                    let first = n.child[lane] as usize;
                    leaf_bounds(&self.tris[first..first + n.count[lane] as usize])
                } else {
                    node_bounds(&self.nodes[n.child[lane] as usize])
                };
                set_lane(&mut updated, lane, lo, hi);
            }
            self.nodes[i] = updated;
        }
    }

    /// First hit with `t < max_t`: (triangle id, t, barycentrics).
    #[inline]
    pub(crate) fn first_hit(&self, ray: &PreparedRay, max_t: f32) -> Option<(u32, f32, [f32; 3])> {
        match ray.kz {
            0 => self.first_hit_on::<0>(ray, max_t),
            1 => self.first_hit_on::<1>(ray, max_t),
            _ => self.first_hit_on::<2>(ray, max_t),
        }
    }

    fn first_hit_on<const KZ: usize>(
        &self,
        ray: &PreparedRay,
        max_t: f32,
    ) -> Option<(u32, f32, [f32; 3])> {
        let mut best_t = max_t;
        let mut best: Option<(u32, [f32; 3])> = None;
        self.traverse(ray, &mut best_t, |slot, tri, limit| {
            if let Some((t, bary)) = ray.triangle::<KZ>(*tri, *limit) {
                *limit = t;
                best = Some((slot, bary));
            }
            false
        });
        best.map(|(slot, bary)| (self.order[slot as usize], best_t, bary))
    }

    /// Is anything hit with `t < max_t`? Stops at the first hit found.
    #[inline]
    pub(crate) fn any_hit(&self, ray: &PreparedRay, max_t: f32) -> bool {
        match ray.kz {
            0 => self.any_hit_on::<0>(ray, max_t),
            1 => self.any_hit_on::<1>(ray, max_t),
            _ => self.any_hit_on::<2>(ray, max_t),
        }
    }

    fn any_hit_on<const KZ: usize>(&self, ray: &PreparedRay, max_t: f32) -> bool {
        let mut limit = max_t;
        let mut found = false;
        self.traverse(ray, &mut limit, |_, tri, limit| {
            found = ray.triangle::<KZ>(*tri, *limit).is_some();
            found
        });
        found
    }

    /// Depth-first, nearest child first. `visit(slot, corners, limit)` may lower `limit`;
    /// returning `true` stops the traversal.
    #[inline(always)]
    fn traverse(
        &self,
        ray: &PreparedRay,
        limit: &mut f32,
        mut visit: impl FnMut(u32, &[Vec3; 3], &mut f32) -> bool,
    ) {
        // (node, entry distance); a 4-wide tree pushes at most 3 entries per level.
        let mut stack = [(0u32, 0f32); 3 * MAX_DEPTH + 4];
        let mut top = 1usize;
        while top > 0 {
            top -= 1;
            let (node, entry) = stack[top];
            if entry >= *limit {
                continue;
            }
            let n = &self.nodes[node as usize];
            let (near, mut mask) = ray.slab4(n, *limit);
            // Gather the entered lanes, nearest first (insertion sort of ≤ 4).
            let near = near.to_array();
            let mut lanes = [(0usize, 0f32); 4];
            let mut k = 0;
            while mask != 0 {
                let lane = mask.trailing_zeros() as usize;
                mask &= mask - 1;
                if n.child[lane] == EMPTY {
                    continue;
                }
                let mut j = k;
                while j > 0 && lanes[j - 1].1 > near[lane] {
                    lanes[j] = lanes[j - 1];
                    j -= 1;
                }
                lanes[j] = (lane, near[lane]);
                k += 1;
            }
            // Leaves are intersected now, nearest first; inner children are pushed
            // farthest first so the nearest is popped next.
            for &(lane, d) in &lanes[..k] {
                if n.count[lane] > 0 && d < *limit {
                    let first = n.child[lane] as usize;
                    let tris = &self.tris[first..first + n.count[lane] as usize];
                    for (i, tri) in tris.iter().enumerate() {
                        if visit((first + i) as u32, tri, limit) {
                            return;
                        }
                    }
                }
            }
            for &(lane, d) in lanes[..k].iter().rev() {
                if n.count[lane] == 0 {
                    stack[top] = (n.child[lane], d);
                    top += 1;
                }
            }
        }
    }
}

/// Turns the binary node `b` into a 4-wide node (pulling up grandchildren, largest box
/// first) and appends it, then its inner children, to `out`. Returns its index.
fn collapse(binary: &[Node], b: usize, out: &mut Vec<Node4>) -> u32 {
    let index = out.len();
    out.push(Node4 {
        min: [Vec4::splat(f32::INFINITY); 3],
        max: [Vec4::splat(f32::NEG_INFINITY); 3],
        child: [EMPTY; 4],
        count: [0; 4],
    });
    let root = binary[b];
    let mut members: Vec<usize> = if root.count > 0 {
        vec![b] // a leaf root: one leaf lane
    } else {
        vec![root.first as usize, root.first as usize + 1]
    };
    while members.len() < 4 {
        let Some(pos) = members
            .iter()
            .enumerate()
            .filter(|(_, m)| binary[**m].count == 0)
            .max_by(|(_, x), (_, y)| {
                let ax = half_area(binary[**x].min.into(), binary[**x].max.into());
                let ay = half_area(binary[**y].min.into(), binary[**y].max.into());
                ax.total_cmp(&ay)
            })
            .map(|(i, _)| i)
        else {
            break;
        };
        let m = members.swap_remove(pos);
        members.push(binary[m].first as usize);
        members.push(binary[m].first as usize + 1);
    }
    let mut node = out[index];
    for (lane, &m) in members.iter().enumerate() {
        let c = binary[m];
        set_lane(&mut node, lane, c.min.into(), c.max.into());
        if c.count > 0 {
            node.child[lane] = c.first;
            node.count[lane] = c.count;
        }
    }
    out[index] = node;
    for (lane, &m) in members.iter().enumerate() {
        if binary[m].count == 0 {
            let child = collapse(binary, m, out);
            out[index].child[lane] = child;
        }
    }
    index as u32
}

fn set_lane(n: &mut Node4, lane: usize, lo: Vec3, hi: Vec3) {
    for k in 0..3 {
        n.min[k][lane] = lo[k];
        n.max[k][lane] = hi[k];
    }
}

fn node_bounds(n: &Node4) -> (Vec3, Vec3) {
    let mut lo = Vec3::splat(f32::INFINITY);
    let mut hi = Vec3::splat(f32::NEG_INFINITY);
    for lane in 0..4 {
        if n.child[lane] != EMPTY {
            lo = lo.min(Vec3::new(n.min[0][lane], n.min[1][lane], n.min[2][lane]));
            hi = hi.max(Vec3::new(n.max[0][lane], n.max[1][lane], n.max[2][lane]));
        }
    }
    (lo, hi)
}

fn leaf_bounds(tris: &[[Vec3; 3]]) -> (Vec3, Vec3) {
    tris.iter().fold(
        (Vec3::splat(f32::INFINITY), Vec3::splat(f32::NEG_INFINITY)),
        |(lo, hi), [a, b, c]| (lo.min(*a).min(*b).min(*c), hi.max(*a).max(*b).max(*c)),
    )
}

struct Builder<'a> {
    centroids: &'a [Vec3],
    boxes: &'a [(Vec3, Vec3)],
    nodes: &'a mut Vec<Node>,
}

fn half_area(min: Vec3, max: Vec3) -> f32 {
    let e = (max - min).max(Vec3::ZERO);
    e.x * e.y + e.y * e.z + e.z * e.x
}

impl Builder<'_> {
    /// Builds node `index` over `prims` (a sub-slice of `order` starting at `offset`).
    fn build(&mut self, index: usize, prims: &mut [u32], offset: usize, depth: usize) {
        let (mut min, mut max) = (Vec3::splat(f32::INFINITY), Vec3::splat(f32::NEG_INFINITY));
        let (mut cmin, mut cmax) = (min, max);
        for &p in prims.iter() {
            let (lo, hi) = self.boxes[p as usize];
            min = min.min(lo);
            max = max.max(hi);
            let c = self.centroids[p as usize];
            cmin = cmin.min(c);
            cmax = cmax.max(c);
        }
        let make_leaf = |nodes: &mut Vec<Node>| {
            nodes[index] = Node {
                min: min.into(),
                max: max.into(),
                first: offset as u32,
                count: prims.len() as u32,
            };
        };
        let extent = cmax - cmin;
        if prims.len() <= MAX_LEAF || depth >= MAX_DEPTH || extent.max_element() <= 0.0 {
            make_leaf(self.nodes);
            return;
        }
        // Binned SAH on every axis.
        let mut best: Option<(f32, usize, usize)> = None; // (cost, axis, split bin)
        for axis in 0..3 {
            if extent[axis] <= 0.0 {
                continue;
            }
            let scale = BINS as f32 / extent[axis];
            let bin_of = |p: u32| {
                (((self.centroids[p as usize][axis] - cmin[axis]) * scale) as usize).min(BINS - 1)
            };
            let mut count = [0usize; BINS];
            let mut bmin = [Vec3::splat(f32::INFINITY); BINS];
            let mut bmax = [Vec3::splat(f32::NEG_INFINITY); BINS];
            for &p in prims.iter() {
                let b = bin_of(p);
                count[b] += 1;
                let (lo, hi) = self.boxes[p as usize];
                bmin[b] = bmin[b].min(lo);
                bmax[b] = bmax[b].max(hi);
            }
            // Sweep from the right to get suffix areas, then from the left.
            let mut right_area = [0f32; BINS];
            let mut right_count = [0usize; BINS];
            let (mut lo, mut hi, mut n) = (
                Vec3::splat(f32::INFINITY),
                Vec3::splat(f32::NEG_INFINITY),
                0,
            );
            for b in (1..BINS).rev() {
                lo = lo.min(bmin[b]);
                hi = hi.max(bmax[b]);
                n += count[b];
                right_area[b] = half_area(lo, hi);
                right_count[b] = n;
            }
            let (mut lo, mut hi, mut n) = (
                Vec3::splat(f32::INFINITY),
                Vec3::splat(f32::NEG_INFINITY),
                0,
            );
            for b in 0..BINS - 1 {
                lo = lo.min(bmin[b]);
                hi = hi.max(bmax[b]);
                n += count[b];
                if n == 0 || right_count[b + 1] == 0 {
                    continue;
                }
                let cost =
                    half_area(lo, hi) * n as f32 + right_area[b + 1] * right_count[b + 1] as f32;
                if best.is_none_or(|(c, _, _)| cost < c) {
                    best = Some((cost, axis, b + 1));
                }
            }
        }
        let leaf_cost = half_area(min, max) * prims.len() as f32;
        let mid = match best {
            Some((cost, axis, split)) if cost < leaf_cost || prims.len() > 4 * MAX_LEAF => {
                let scale = BINS as f32 / extent[axis];
                let centroids = self.centroids;
                let left_of = |p: &u32| {
                    ((((centroids[*p as usize][axis] - cmin[axis]) * scale) as usize).min(BINS - 1))
                        < split
                };
                partition(prims, left_of)
            }
            _ => {
                make_leaf(self.nodes);
                return;
            }
        };
        let left = self.nodes.len();
        let blank = Node {
            min: Vec3A::ZERO,
            max: Vec3A::ZERO,
            first: 0,
            count: 0,
        };
        self.nodes.push(blank);
        self.nodes.push(blank);
        self.nodes[index] = Node {
            min: min.into(),
            max: max.into(),
            first: left as u32,
            count: 0,
        };
        let (l, r) = prims.split_at_mut(mid);
        self.build(left, l, offset, depth + 1);
        self.build(left + 1, r, offset + mid, depth + 1);
    }
}

/// In-place partition; returns the number of elements for which `left` holds.
fn partition(xs: &mut [u32], left: impl Fn(&u32) -> bool) -> usize {
    let mut i = 0;
    for j in 0..xs.len() {
        if left(&xs[j]) {
            xs.swap(i, j);
            i += 1;
        }
    }
    i
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::shapes::icosphere;

    fn brute(v: &[Vec3], f: &[[u32; 3]], ray: &PreparedRay) -> Option<(u32, f32)> {
        let mut best: Option<(u32, f32)> = None;
        for (i, t) in f.iter().enumerate() {
            let tri = t.map(|k| v[k as usize]);
            let limit = best.map_or(f32::MAX, |b| b.1);
            let hit = match ray.kz {
                0 => ray.triangle::<0>(tri, limit),
                1 => ray.triangle::<1>(tri, limit),
                _ => ray.triangle::<2>(tri, limit),
            };
            if let Some((d, _)) = hit {
                best = Some((i as u32, d));
            }
        }
        best
    }

    #[test]
    fn matches_brute_force_before_and_after_refit() {
        let m = icosphere(0.05, 3);
        let (v, f) = (m.vertices().to_vec(), m.faces().to_vec());
        let mut bvh = RayBvh::new(&v, &f);
        let check = |bvh: &RayBvh, v: &[Vec3]| {
            for k in 0..500 {
                let a = k as f32 * 0.618;
                let origin = Vec3::new(a.sin(), (a * 1.7).cos(), (a * 0.3).sin()) * 0.08;
                let dir =
                    Vec3::new((a * 2.3).cos(), (a * 0.9).sin(), (a * 1.1).cos()) - origin * 5.0;
                let ray = PreparedRay::new(origin, dir.normalize());
                let got = bvh.first_hit(&ray, f32::MAX).map(|(t, d, _)| (t, d));
                assert_eq!(got, brute(v, &f, &ray), "ray {k}");
                assert_eq!(bvh.any_hit(&ray, f32::MAX), got.is_some());
            }
        };
        check(&bvh, &v);
        let moved: Vec<Vec3> = v
            .iter()
            .map(|p| *p * Vec3::new(1.5, 0.7, 1.0) + Vec3::X * 0.01)
            .collect();
        bvh.refit(&moved, &f);
        check(&bvh, &moved);
    }
}
