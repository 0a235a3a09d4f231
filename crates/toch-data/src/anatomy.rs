//! Anatomical joint coordinates for MANO-ordered hands: per-joint flexion and abduction
//! axes derived from the model's rest pose, and joint limits.
//!
//! MANO and the built-in hand share MANO's joint order (wrist; index, middle, pinky, ring,
//! thumb, three joints each), so one table of limits serves both. The axes are computed
//! from each model's own bind-pose joints (for the chosen shape), so "flex the index MCP by
//! 60°" means the same motion on any MANO-ordered model:
//! - palm normal `n` = side · (index₁ − pinky₁) × (middle₁ − wrist), pointing out of the palm;
//! - a joint's flexion axis = (bone direction to its child) × `n`, so positive flexion
//!   rotates the bone toward the palm side (right-hand rule);
//! - abduction is a rotation about `n` (MCP and thumb base only).
//!
//! Axis-angle of a joint = flexion·axis + abduction·n. Rotations in MANO are expressed in
//! the rest-pose frame carried by the parent, so axes from the rest pose stay valid for any
//! pose of the ancestors.

use glam::DVec3;
use toch_mano::{HandModel, HandParams, Side};

use crate::error::{DataError, Result};

/// The five digits, in the order used by fingertip lists (thumb first).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Digit {
    /// Thumb (MANO joints 13, 14, 15).
    Thumb,
    /// Index finger (1, 2, 3).
    Index,
    /// Middle finger (4, 5, 6).
    Middle,
    /// Ring finger (10, 11, 12).
    Ring,
    /// Little finger (7, 8, 9).
    Pinky,
}

impl Digit {
    /// All digits, thumb first (the fingertip order of `HandModel::fingertips`).
    pub const ALL: [Digit; 5] = [
        Digit::Thumb,
        Digit::Index,
        Digit::Middle,
        Digit::Ring,
        Digit::Pinky,
    ];

    /// The digit's three MANO joints, proximal to distal.
    pub fn joints(self) -> [usize; 3] {
        match self {
            Digit::Thumb => [13, 14, 15],
            Digit::Index => [1, 2, 3],
            Digit::Middle => [4, 5, 6],
            Digit::Ring => [10, 11, 12],
            Digit::Pinky => [7, 8, 9],
        }
    }

    /// Position in [`Digit::ALL`].
    pub fn index(self) -> usize {
        Digit::ALL.iter().position(|&d| d == self).unwrap_or(0)
    }
}

/// Range of one anatomical coordinate, radians.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Range {
    /// Smallest value.
    pub min: f64,
    /// Largest value.
    pub max: f64,
}

impl Range {
    const fn deg(min: f64, max: f64) -> Range {
        Range {
            min: min * std::f64::consts::PI / 180.0,
            max: max * std::f64::consts::PI / 180.0,
        }
    }

    /// `v` clamped into the range.
    pub fn clamp(&self, v: f64) -> f64 {
        v.clamp(self.min, self.max)
    }
}

/// Limits of one articulated joint: flexion and abduction.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct JointLimit {
    /// Flexion (positive toward the palm).
    pub flex: Range,
    /// Abduction about the palm normal (zero range for hinge joints).
    pub abduct: Range,
}

/// Anatomical limits for the 15 articulated joints in MANO order (index 0 = MANO joint 1),
/// active ranges of motion rounded from the hand-biomechanics literature (e.g. Hume et al.
/// 1990; Cobos et al. 2008): finger MCP −20…90° flexion, ±15° abduction (±20° index and
/// little finger); PIP 0…110°; DIP 0…80°; thumb CMC −15…70° toward the palm with ±30°
/// abduction, thumb MCP −10…60°, thumb IP −15…80°.
pub fn joint_limits() -> [JointLimit; 15] {
    let mcp = |a: f64| JointLimit {
        flex: Range::deg(-20.0, 90.0),
        abduct: Range::deg(-a, a),
    };
    let hinge = |lo: f64, hi: f64| JointLimit {
        flex: Range::deg(lo, hi),
        abduct: Range::deg(0.0, 0.0),
    };
    let pip = hinge(0.0, 110.0);
    let dip = hinge(0.0, 80.0);
    [
        mcp(20.0), // index
        pip,
        dip,
        mcp(15.0), // middle
        pip,
        dip,
        mcp(20.0), // pinky
        pip,
        dip,
        mcp(15.0), // ring
        pip,
        dip,
        JointLimit {
            flex: Range::deg(-15.0, 70.0),
            abduct: Range::deg(-30.0, 30.0),
        }, // thumb CMC
        hinge(-10.0, 60.0),
        hinge(-15.0, 80.0),
    ]
}

/// A pose in anatomical coordinates: flexion and abduction per articulated joint (MANO
/// order, index 0 = MANO joint 1), radians.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct AnatomicalPose {
    /// Flexion per joint.
    pub flex: [f64; 15],
    /// Abduction per joint.
    pub abduct: [f64; 15],
}

impl AnatomicalPose {
    /// The pose with every coordinate clamped to [`joint_limits`].
    pub fn clamped(&self) -> AnatomicalPose {
        let mut out = *self;
        for (k, lim) in joint_limits().iter().enumerate() {
            out.flex[k] = lim.flex.clamp(out.flex[k]);
            out.abduct[k] = lim.abduct.clamp(out.abduct[k]);
        }
        out
    }

    /// Linear blend `self + s (other − self)`.
    pub fn lerp(&self, other: &AnatomicalPose, s: f64) -> AnatomicalPose {
        let mut out = *self;
        for k in 0..15 {
            out.flex[k] += s * (other.flex[k] - self.flex[k]);
            out.abduct[k] += s * (other.abduct[k] - self.abduct[k]);
        }
        out
    }
}

/// Axes and body segments of one hand model with one shape.
#[derive(Debug, Clone)]
pub struct HandAnatomy {
    /// Unit palm normal in the rest pose, pointing out of the palm.
    pub palm_normal: DVec3,
    /// Unit direction from the wrist toward the middle finger, orthogonal to the palm normal.
    pub finger_direction: DVec3,
    /// The palm's centre at joint depth: mean of the wrist and the four finger MCP joints.
    pub palm_centre: DVec3,
    /// Rest-pose joints for this shape.
    pub joints: Vec<DVec3>,
    /// Unit flexion axis per articulated joint (MANO order, index 0 = joint 1).
    pub flex_axes: [DVec3; 15],
    /// Vertices of each joint's segment (largest skinning weight), indexed by joint.
    pub segments: Vec<Vec<u32>>,
    /// The shape these axes were derived for.
    pub betas: Vec<f64>,
    /// +1 when positive abduction moves a finger toward the thumb, −1 otherwise.
    pub toward_thumb: f64,
}

impl HandAnatomy {
    /// Derives the axes from `model` with shape `betas`. Fails for models that are not
    /// MANO-ordered (16 joints).
    pub fn new(model: &HandModel, betas: &[f64]) -> Result<HandAnatomy> {
        if model.num_joints() != 16 {
            return Err(DataError::Invalid(format!(
                "grasp synthesis needs a MANO-ordered hand (16 joints); `{}` has {}",
                model.name(),
                model.num_joints()
            )));
        }
        let mut rest = HandParams::rest(model);
        rest.betas = betas.to_vec();
        let out = model.forward(&rest)?;
        let j = out.joints.clone();
        let side = if model.side() == Side::Right {
            1.0
        } else {
            -1.0
        };
        let palm_normal = ((j[1] - j[7]).cross(j[4] - j[0]) * side).normalize();
        let f = j[4] - j[0];
        let finger_direction = (f - palm_normal * f.dot(palm_normal)).normalize();
        let palm_centre = (j[0] + j[1] + j[4] + j[7] + j[10]) / 5.0;
        let tips = model.fingertips();
        let mut flex_axes = [DVec3::X; 15];
        for digit in Digit::ALL {
            let js = digit.joints();
            let tip = out.vertices[tips[digit.index()] as usize];
            for (k, &jk) in js.iter().enumerate() {
                let child = if k + 1 < 3 { j[js[k + 1]] } else { tip };
                let bone = (child - j[jk]).normalize();
                let axis = bone.cross(palm_normal);
                if !axis.is_finite() || axis.length() < 1e-6 {
                    return Err(DataError::Invalid(format!(
                        "`{}`: joint {jk}'s bone is parallel to the palm normal",
                        model.name()
                    )));
                }
                flex_axes[jk - 1] = axis.normalize();
            }
        }
        let mut segments = vec![Vec::new(); 16];
        for v in 0..model.num_vertices() {
            let (best, _) = (0..16).fold((0, f64::MIN), |acc, jj| {
                let w = model.weight(v, jj);
                if w > acc.1 { (jj, w) } else { acc }
            });
            segments[best].push(v as u32);
        }
        if !palm_normal.is_finite() || !finger_direction.is_finite() {
            return Err(DataError::Invalid(format!(
                "`{}`: degenerate palm (coincident joints)",
                model.name()
            )));
        }
        let toward_thumb = palm_normal
            .cross(finger_direction)
            .dot(j[1] - j[7])
            .signum();
        Ok(HandAnatomy {
            betas: betas.to_vec(),
            toward_thumb,
            palm_normal,
            finger_direction,
            palm_centre,
            joints: j,
            flex_axes,
            segments,
        })
    }

    /// MANO axis-angle articulation (45 values) of an anatomical pose.
    pub fn axis_angle(&self, pose: &AnatomicalPose) -> Vec<f64> {
        let mut out = Vec::with_capacity(45);
        for k in 0..15 {
            let v = self.flex_axes[k] * pose.flex[k] + self.palm_normal * pose.abduct[k];
            out.extend_from_slice(&v.to_array());
        }
        out
    }

    /// Vertices of a digit (its three segments).
    pub fn digit_vertices(&self, digit: Digit) -> Vec<u32> {
        digit
            .joints()
            .iter()
            .flat_map(|&j| self.segments[j].iter().copied())
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use toch_mano::Articulation;

    #[test]
    fn flexion_moves_fingertips_toward_the_palm_on_both_sides() {
        for side in [Side::Right, Side::Left] {
            let model = HandModel::builtin(side).unwrap();
            let a = HandAnatomy::new(&model, &[]).unwrap();
            let rest = model.forward(&HandParams::rest(&model)).unwrap();
            let mut pose = AnatomicalPose::default();
            for k in 0..15 {
                pose.flex[k] = 0.5;
            }
            let mut p = HandParams::rest(&model);
            p.articulation = Articulation::AxisAngle(a.axis_angle(&pose));
            let bent = model.forward(&p).unwrap();
            for (d, &tip) in model.fingertips().iter().enumerate() {
                let t = tip as usize;
                let moved = (bent.vertices[t] - rest.vertices[t]).dot(a.palm_normal);
                assert!(moved > 0.01, "{side:?} digit {d}: {moved}");
            }
        }
    }

    #[test]
    fn limits_clamp_and_segments_cover_every_vertex() {
        let model = HandModel::builtin(Side::Right).unwrap();
        let a = HandAnatomy::new(&model, &[]).unwrap();
        let n: usize = a.segments.iter().map(Vec::len).sum();
        assert_eq!(n, model.num_vertices());
        assert!(Digit::ALL.iter().all(|&d| !a.digit_vertices(d).is_empty()));
        let mut p = AnatomicalPose::default();
        p.flex[1] = 3.0;
        p.abduct[1] = 1.0;
        let c = p.clamped();
        assert!((c.flex[1] - 110f64.to_radians()).abs() < 1e-12);
        assert_eq!(c.abduct[1], 0.0);
    }
}
