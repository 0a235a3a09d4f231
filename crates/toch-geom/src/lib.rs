//! Triangle meshes and the spatial queries the TOCH pipeline needs.
//!
//! `toch-geom` is the bottom layer of toch-rs. It owns:
//! - [`Mesh`], an indexed triangle mesh with validated invariants, and its measures;
//! - file I/O for PLY, STL and OBJ ([`io`]), with clear errors on bad input;
//! - [`clean`], the exact repair that closes raw scans (YCB, GRAB);
//! - [`MeshReport`], topology and measures (watertight, manifold, Euler, volume…);
//! - [`sample_surface`], seeded area-weighted sampling with normals;
//! - [`MeshBvh`], first-hit ray casts, inside tests, closest points (TOCH's Proj_Y) and
//!   signed distance on parry3d's BVH, refittable for deforming meshes;
//! - [`winding_number`], the exact reference inside test for any mesh;
//! - [`voxelize`], solid voxelisation for intersection volumes;
//! - [`SdfGrid`], a sampled signed distance field for smooth penetration penalties;
//! - [`kabsch_rotation`], the best-fit rotation between corresponding point sets.
//!
//! It knows nothing of hands, fields or networks, and does no printing or argument
//! parsing: those belong to the crates above it.
//!
//! Units: metres, unless a name says otherwise. Geometry is stored in f32 (ample at hand
//! scale: f32 resolves ~0.03 µm at 0.3 m); whole-mesh sums (area, volume) run in f64.
//!
//! ```
//! use toch_geom::{shapes, MeshBvh, sample_surface};
//! use glam::Vec3;
//!
//! let ball = shapes::icosphere(0.04, 3); // a 4 cm ball
//! let bvh = MeshBvh::new(&ball).unwrap();
//! assert!(bvh.contains(Vec3::ZERO));
//! let hit = bvh.ray_cast(Vec3::new(0.0, 0.0, -0.1), Vec3::Z, 1.0).unwrap();
//! assert!((hit.distance - 0.06).abs() < 1e-3);
//! let samples = sample_surface(&ball, 100, 42).unwrap();
//! assert_eq!(samples.points.len(), 100);
//! ```

mod align;
mod bvh;
mod clean;
mod error;
pub mod io;
mod mesh;
mod query;
mod sample;
mod sdf;
pub mod shapes;
mod topology;
mod voxel;
mod winding;

pub use align::kabsch_rotation;
pub use clean::{CleanStats, clean, weld_compact, weld_identical};
pub use error::{GeomError, Result};
pub use glam;
pub use io::{read_mesh, write_mesh};
pub use mesh::{Aabb, Mesh};
pub use query::{ClosestPoint, MeshBvh, RayHit, RayMesh, barycentric, from_barycentric};
pub use sample::{SurfaceSamples, sample_surface};
pub use sdf::SdfGrid;
pub use topology::MeshReport;
pub use voxel::{VoxelGrid, VoxelGridSpec, voxelize};
pub use winding::winding_number;
