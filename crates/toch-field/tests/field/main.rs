//! Field and sequence behaviour on constructed cases (the golden comparison against
//! trimesh is its own target, `golden`).

mod properties;
mod sequence;
mod template_map;
