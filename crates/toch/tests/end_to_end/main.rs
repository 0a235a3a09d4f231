//! The whole pipeline and the fitter on synthetic grasps. One test binary rather than one
//! per file (one link; tests of all modules scheduled together).

mod fit_grasps;
mod hand_models;
mod numerics;
mod pipeline;
