//! The built-in hand: an open, MIT-licensed human hand in the MANO structure, embedded in
//! the binary so that everything runs without a MANO licence and without a network.
//!
//! Source: the WebXR generic hand (npm `@webxr-input-profiles/assets` 1.0.20,
//! `dist/profiles/generic-hand/right.glb`, MIT License, Copyright (c) 2019 Amazon; the left
//! model is the right one mirrored, so both share one topology),
//! converted by `cargo xtask import-hand` (see `fixtures/hand/README.md`): 1,159 vertices,
//! 2,314 faces, a closed surface (no wrist ring to seal), MANO's 16 joints and kinematic
//! tree, skin weights folded from the glTF skin, an exact sparse joint regressor, and ten
//! orthogonal shape directions (β = 1 is about one standard deviation of adult variation):
//!
//! | β | direction | β = 1 changes it by |
//! |---|---|---|
//! | 0 | overall size (about the wrist) | 6 % |
//! | 1 | palm width | 5 % |
//! | 2 | palm length | 5 % |
//! | 3–7 | thumb, index, middle, ring, pinky length | 6 % each |
//! | 8 | thickness (dorsal–palmar) | 8 % |
//! | 9 | finger girth | 8 % |
//!
//! Each direction is orthogonalised against the ones before it, so e.g. "palm width"
//! means palm width beyond what overall size explains. No pose blend shapes; the pose
//! "PCA" basis is the identity (45 components) with a zero mean.

use toch_formats::Npz;

use crate::error::{ManoError, Result};
use crate::load::LoadOptions;
use crate::model::{HandModel, Side};

const RIGHT: &[u8] = include_bytes!("../../../fixtures/hand/builtin_right.npz");
const LEFT: &[u8] = include_bytes!("../../../fixtures/hand/builtin_left.npz");

impl HandModel {
    /// The built-in hand for `side`.
    pub fn builtin(side: Side) -> Result<HandModel> {
        let bytes = match side {
            Side::Right => RIGHT,
            Side::Left => LEFT,
        };
        let name = format!("builtin:{}", side.as_str());
        let npz = Npz::from_bytes(bytes).map_err(|e| ManoError::Format {
            path: name.clone(),
            source: e,
        })?;
        HandModel::from_npz(&npz, &name, Some(side), LoadOptions::default())
    }

    /// `"builtin"` (right hand unless `side` says otherwise) or a model file path.
    pub fn from_spec(spec: &str, side: Option<Side>, opts: LoadOptions) -> Result<HandModel> {
        if spec == "builtin" {
            return HandModel::builtin(side.unwrap_or(Side::Right));
        }
        let model = HandModel::load(spec, LoadOptions { side, ..opts })?;
        if let Some(s) = side
            && model.side() != s
        {
            return Ok(model.mirrored());
        }
        Ok(model)
    }
}
