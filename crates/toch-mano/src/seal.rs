//! Closing the open wrist, for inside tests and ray casts (TOCH's "seal").

use glam::{DVec3, Vec3};
use toch_geom::Mesh;

use crate::model::HandModel;

impl HandModel {
    /// Faces that close the wrist with a fan around one extra vertex (index V): TOCH's
    /// seal, 779 vertices / 1554 faces for MANO. The winding of each new face is taken
    /// from the existing face on the same boundary edge (traversed the other way), so it
    /// is right for either side and either ring direction. `None` if the model has no
    /// wrist ring (its surface is already closed).
    pub fn seal_faces(&self) -> Option<Vec<[u32; 3]>> {
        let ring = self.wrist_ring()?;
        let centre = self.num_vertices() as u32;
        let directed: std::collections::HashSet<(u32, u32)> = self
            .faces()
            .iter()
            .flat_map(|f| [(f[0], f[1]), (f[1], f[2]), (f[2], f[0])])
            .collect();
        let n = ring.len();
        Some(
            (0..n)
                .map(|i| {
                    let (a, b) = (ring[(i + n - 1) % n], ring[i]);
                    if directed.contains(&(a, b)) {
                        [b, a, centre]
                    } else {
                        [a, b, centre]
                    }
                })
                .collect(),
        )
    }

    /// The closed hand surface for posed `vertices`: the fan's centre is the mean of the
    /// posed ring (recomputed per frame, as TOCH does). Without a wrist ring, the mesh as
    /// it is.
    pub fn sealed_mesh(&self, vertices: &[DVec3]) -> toch_geom::Result<Mesh> {
        let mut v: Vec<Vec3> = vertices.iter().map(|p| p.as_vec3()).collect();
        let mut faces = self.faces().to_vec();
        if let (Some(ring), Some(extra)) = (self.wrist_ring(), self.seal_faces()) {
            let c: DVec3 =
                ring.iter().map(|k| vertices[*k as usize]).sum::<DVec3>() / ring.len() as f64;
            v.push(c.as_vec3());
            faces.extend(extra);
        }
        Mesh::new(v, faces)
    }
}
