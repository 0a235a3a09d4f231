//! Topological and metric summary of a mesh: what `toch-cli inspect` prints.

use std::collections::HashMap;

use glam::Vec3;

use crate::mesh::Mesh;

/// A summary of a mesh's topology and measures.
///
/// Definitions (they match trimesh's where trimesh has the same notion):
/// - `watertight`: every edge is shared by exactly two faces.
/// - `winding_consistent`: every edge shared by two faces is traversed in opposite
///   directions by them.
/// - `manifold`: no edge has more than two faces, and the faces around every vertex form
///   a single fan (no "bow-tie" vertices).
/// - `boundary_loops`: connected components of the edges that have exactly one face.
/// - `euler`: V − E + F over the vertices that faces use.
/// - `components`: face-connected components (faces sharing an edge).
/// - `genus`: (2·components − euler) / 2, only for closed manifold meshes.
/// - `volume_m3`: the divergence-theorem volume, meaningful only when watertight.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct MeshReport {
    /// Number of vertices stored.
    pub vertices: usize,
    /// Number of faces.
    pub faces: usize,
    /// Number of distinct undirected edges.
    pub edges: usize,
    /// Every edge has exactly two faces.
    pub watertight: bool,
    /// Two-face edges are traversed in opposite directions.
    pub winding_consistent: bool,
    /// Edge- and vertex-manifold.
    pub manifold: bool,
    /// Number of boundary loops (0 for a closed mesh).
    pub boundary_loops: usize,
    /// Euler characteristic V − E + F (referenced vertices only).
    pub euler: i64,
    /// Face-connected components.
    pub components: usize,
    /// Genus of a closed manifold mesh, else `None`.
    pub genus: Option<i64>,
    /// Surface area in m².
    pub area_m2: f64,
    /// Enclosed (signed) volume in m³.
    pub volume_m3: f64,
    /// Bounding-box minimum, metres.
    pub bbox_min: [f32; 3],
    /// Bounding-box maximum, metres.
    pub bbox_max: [f32; 3],
}

struct EdgeUse {
    faces: u32,
    /// +1 for each use as (lo→hi), −1 for each use as (hi→lo).
    direction_sum: i32,
}

impl MeshReport {
    /// Computes the report of `mesh` (as it is: clean it first to see the cleaned mesh).
    pub fn of(mesh: &Mesh) -> MeshReport {
        let faces = mesh.faces();
        let mut edges: HashMap<(u32, u32), EdgeUse> = HashMap::with_capacity(faces.len() * 3 / 2);
        for f in faces {
            for k in 0..3 {
                let (a, b) = (f[k], f[(k + 1) % 3]);
                let (key, dir) = if a < b { ((a, b), 1) } else { ((b, a), -1) };
                let e = edges.entry(key).or_insert(EdgeUse {
                    faces: 0,
                    direction_sum: 0,
                });
                e.faces += 1;
                e.direction_sum += dir;
            }
        }
        let watertight = edges.values().all(|e| e.faces == 2);
        let winding_consistent = edges.values().all(|e| e.faces != 2 || e.direction_sum == 0);
        let edge_manifold = edges.values().all(|e| e.faces <= 2);

        // Face components through shared edges.
        let mut faces_uf = UnionFind::new(faces.len());
        let mut edge_first: HashMap<(u32, u32), u32> = HashMap::with_capacity(edges.len());
        for (fi, f) in faces.iter().enumerate() {
            for k in 0..3 {
                let (a, b) = (f[k], f[(k + 1) % 3]);
                let key = (a.min(b), a.max(b));
                let first = *edge_first.entry(key).or_insert(fi as u32);
                faces_uf.union(first as usize, fi);
            }
        }
        let components = faces_uf.count_roots();

        // Boundary loops: components of the one-face edges.
        let mut used = vec![false; mesh.num_vertices()];
        for f in faces {
            for &k in f {
                used[k as usize] = true;
            }
        }
        let mut boundary_uf = UnionFind::new(mesh.num_vertices());
        let mut on_boundary = vec![false; mesh.num_vertices()];
        for ((a, b), e) in &edges {
            if e.faces == 1 {
                boundary_uf.union(*a as usize, *b as usize);
                on_boundary[*a as usize] = true;
                on_boundary[*b as usize] = true;
            }
        }
        let boundary_loops = {
            let mut roots: Vec<usize> = (0..mesh.num_vertices())
                .filter(|&v| on_boundary[v])
                .map(|v| boundary_uf.find(v))
                .collect();
            roots.sort_unstable();
            roots.dedup();
            roots.len()
        };

        let manifold = edge_manifold && vertices_are_manifold(mesh);
        let v_used = used.iter().filter(|u| **u).count() as i64;
        let euler = v_used - edges.len() as i64 + faces.len() as i64;
        let genus = (watertight && manifold).then(|| (2 * components as i64 - euler).div_euclid(2));
        let bbox = mesh.aabb();
        MeshReport {
            vertices: mesh.num_vertices(),
            faces: faces.len(),
            edges: edges.len(),
            watertight,
            winding_consistent,
            manifold,
            boundary_loops,
            euler,
            components,
            genus,
            area_m2: mesh.area(),
            volume_m3: mesh.signed_volume(),
            bbox_min: bbox.min.to_array(),
            bbox_max: bbox.max.to_array(),
        }
    }

    /// Bounding-box extents in metres.
    pub fn extents(&self) -> Vec3 {
        Vec3::from_array(self.bbox_max) - Vec3::from_array(self.bbox_min)
    }

    /// Why the mesh does not bound a solid (e.g. `2 boundary loops, non-manifold
    /// edges`), or `None` when it is watertight. Solid measures (inside tests, volumes,
    /// intersection volumes) need a closed surface.
    pub fn open_reason(&self) -> Option<String> {
        (!self.watertight).then(|| {
            format!(
                "{} boundary loops{}",
                self.boundary_loops,
                if self.manifold {
                    ""
                } else {
                    ", non-manifold edges"
                }
            )
        })
    }
}

/// True when the faces around every vertex form one fan (connected through the edges at
/// that vertex).
fn vertices_are_manifold(mesh: &Mesh) -> bool {
    // Corners grouped by vertex (CSR layout).
    let n = mesh.num_vertices();
    let mut start = vec![0usize; n + 1];
    for f in mesh.faces() {
        for &k in f {
            start[k as usize + 1] += 1;
        }
    }
    for i in 0..n {
        start[i + 1] += start[i];
    }
    let mut fill = start.clone();
    // For each corner: the two other vertices of its face.
    let mut others = vec![(0u32, 0u32); start[n]];
    for f in mesh.faces() {
        for k in 0..3 {
            let v = f[k] as usize;
            others[fill[v]] = (f[(k + 1) % 3], f[(k + 2) % 3]);
            fill[v] += 1;
        }
    }
    let mut uf = UnionFind::new(0);
    let mut seen: HashMap<u32, usize> = HashMap::new();
    for v in 0..n {
        let corners = &others[start[v]..start[v + 1]];
        if corners.len() <= 1 {
            continue;
        }
        uf.reset(corners.len());
        seen.clear();
        for (i, (b, c)) in corners.iter().enumerate() {
            for w in [b, c] {
                match seen.get(w) {
                    Some(&j) => uf.union(i, j),
                    None => {
                        seen.insert(*w, i);
                    }
                }
            }
        }
        if uf.count_roots() != 1 {
            return false;
        }
    }
    true
}

/// A small union-find with path halving.
struct UnionFind {
    parent: Vec<usize>,
}

impl UnionFind {
    fn new(n: usize) -> Self {
        UnionFind {
            parent: (0..n).collect(),
        }
    }

    fn reset(&mut self, n: usize) {
        self.parent.clear();
        self.parent.extend(0..n);
    }

    fn find(&mut self, mut x: usize) -> usize {
        while self.parent[x] != x {
            self.parent[x] = self.parent[self.parent[x]];
            x = self.parent[x];
        }
        x
    }

    fn union(&mut self, a: usize, b: usize) {
        let (ra, rb) = (self.find(a), self.find(b));
        if ra != rb {
            self.parent[ra.max(rb)] = ra.min(rb);
        }
    }

    fn count_roots(&mut self) -> usize {
        (0..self.parent.len())
            .filter(|&i| self.find(i) == i)
            .count()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::shapes::{cuboid, icosphere};

    #[test]
    fn closed_shapes() {
        for m in [cuboid(Vec3::ONE), icosphere(1.0, 2)] {
            let r = MeshReport::of(&m);
            assert!(r.watertight && r.manifold && r.winding_consistent);
            assert_eq!(
                (r.euler, r.boundary_loops, r.components, r.genus),
                (2, 0, 1, Some(0))
            );
        }
    }

    #[test]
    fn open_box_has_one_loop() {
        let m = cuboid(Vec3::ONE);
        let faces: Vec<_> = m.faces()[2..].to_vec(); // remove the -z face (2 triangles)
        let open = Mesh::new(m.vertices().to_vec(), faces).unwrap();
        let r = MeshReport::of(&open);
        assert!(!r.watertight);
        assert!(r.manifold);
        assert_eq!(r.boundary_loops, 1);
        assert_eq!(r.euler, 1);
        assert_eq!(r.genus, None);
    }

    #[test]
    fn flipped_face_breaks_winding() {
        let m = cuboid(Vec3::ONE);
        let mut faces = m.faces().to_vec();
        faces[0] = [faces[0][0], faces[0][2], faces[0][1]];
        let r = MeshReport::of(&Mesh::new(m.vertices().to_vec(), faces).unwrap());
        assert!(r.watertight);
        assert!(!r.winding_consistent);
    }

    #[test]
    fn bow_tie_is_not_manifold() {
        // Two cubes sharing one corner vertex: closed, edge-manifold, not vertex-manifold.
        let a = cuboid(Vec3::ONE);
        let mut vertices = a.vertices().to_vec();
        let shift = Vec3::ONE; // corner 7 of `a` (+,+,+) meets corner 0 of `b` (−,−,−)
        let offset = vertices.len() as u32;
        vertices.extend(a.vertices().iter().map(|v| *v + shift));
        let mut faces = a.faces().to_vec();
        faces.extend(
            a.faces()
                .iter()
                .map(|f| f.map(|k| if k == 0 { 7 } else { k + offset })),
        );
        let m = Mesh::new(vertices, faces).unwrap();
        let r = MeshReport::of(&m);
        assert!(r.watertight);
        assert!(!r.manifold);
        assert_eq!(r.components, 2);
        assert_eq!(r.genus, None);
    }
}
