//! Hold averaging: an object-centric motion prior applied to the input before fitting.
//!
//! A hand that carries an object keeps (nearly) the same pose relative to it, and an
//! object that moves is (in GRAB-like captures) carried: objects are not thrown, they
//! rest until a hand lifts them. The object's pose comes from its own tracker or mocap
//! and is far more accurate than the hand's, so the frames where the object moves are
//! known without looking at the hand. In those frames the tracked hand, expressed in the
//! object's frame, is the held pose plus tracking noise, and averaging it over the hold
//! removes noise that temporal smoothing in the world cannot: a slowly drifting error
//! (a tracker's) is smooth, so a smoother keeps it, but it varies over a hold of a second
//! or more while the held pose does not.
//!
//! [`hold_segments`] finds the frames where the object moves (merging short pauses and
//! padding each run, because a hand grips before it lifts and lets go after it sets
//! down); [`average_holds`] replaces, in those frames, the hand's root orientation, root
//! position and articulation in the object's frame by their Gaussian-weighted average over
//! the segment, and maps them back to the world. Frames outside the segments, the shape
//! and the object are left exactly as they were.
//!
//! What it assumes, and when to turn it off: the hand does not move relative to the
//! object while the object moves. In-hand manipulation (turning a cup in the fingers)
//! breaks that; the window ([`HoldConfig::window_s`]) bounds how far back and ahead the
//! average reaches, but a fast regrasp is averaged away.

use std::ops::Range;

use glam::{DMat3, DVec3};
use rayon::prelude::*;
use toch_field::Sequence;
use toch_mano::HandModel;
use toch_mano::rotation::{rodrigues, rotation_vector};

use crate::error::{FitError, Result};

/// Settings of [`hold_segments`] and [`average_holds`].
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct HoldConfig {
    /// The object moves in a frame when a point [`HoldConfig::lever_m`] from its origin
    /// moves faster than this into or out of the frame, m/s (default 0.015: 0.5 mm a
    /// frame at 30 fps, above the jitter of an object tracker and below any lift).
    pub min_object_speed_m_s: f64,
    /// Lever arm that turns the object's angular speed into a speed, metres (default
    /// 0.05, the size of a hand-held object).
    pub lever_m: f64,
    /// Runs of moving frames separated by at most this many seconds of rest are one hold
    /// (default 0.3 s: an object set down and lifted again at once stays in hand).
    pub merge_gap_s: f64,
    /// Each hold starts this many seconds before the object first moves (default
    /// 0.25 s: the hand has closed on the object before it lifts it, and a smooth lift
    /// starts slower than the speed threshold; chosen on the validation object, where
    /// 0.15–0.3 s trade drift under tracker-like noise against the approach frames, and
    /// 0.6 s reaches into the approach and costs 5 mm).
    pub pad_before_s: f64,
    /// Each hold ends this many seconds after the object last moves (default 0.25 s: a
    /// smooth set-down ends slower than the speed threshold). A hand may open as soon as
    /// the object rests, so a shorter pad would suit a quick release; on the validation
    /// object 0.1 s lowered the approach frames' error by 0.5 mm under i.i.d. noise but
    /// left 0.9 mm more drift, so the default is symmetric.
    pub pad_after_s: f64,
    /// σ of the Gaussian window of the average, seconds (default 1.0); `None`: one
    /// average over the whole segment. The window lets a slow change of grip through.
    pub window_s: Option<f64>,
}

impl Default for HoldConfig {
    fn default() -> Self {
        HoldConfig {
            min_object_speed_m_s: 0.015,
            lever_m: 0.05,
            merge_gap_s: 0.3,
            pad_before_s: 0.25,
            pad_after_s: 0.25,
            window_s: Some(1.0),
        }
    }
}

impl HoldConfig {
    fn validate(&self) -> Result<()> {
        let named = [
            ("min_object_speed_m_s", self.min_object_speed_m_s),
            ("lever_m", self.lever_m),
            ("merge_gap_s", self.merge_gap_s),
            ("pad_before_s", self.pad_before_s),
            ("pad_after_s", self.pad_after_s),
        ];
        for (name, v) in named {
            if !v.is_finite() || v < 0.0 {
                return Err(FitError::Mismatch(format!(
                    "hold averaging: {name} must be finite and at least 0, not {v}"
                )));
            }
        }
        if let Some(w) = self.window_s
            && (!w.is_finite() || w <= 0.0)
        {
            return Err(FitError::Mismatch(format!(
                "hold averaging: window_s must be finite and above 0, not {w}"
            )));
        }
        Ok(())
    }
}

/// What [`average_holds`] did. Serialised as `{"segments": [[start, end], …], "frames":
/// n}` (half-open frame ranges).
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub struct HoldReport {
    /// The frames averaged, as half-open ranges in order.
    pub segments: Vec<Range<usize>>,
}

impl HoldReport {
    /// Number of frames averaged.
    pub fn frames(&self) -> usize {
        self.segments.iter().map(|s| s.len()).sum()
    }
}

impl serde::Serialize for HoldReport {
    fn serialize<S: serde::Serializer>(&self, s: S) -> std::result::Result<S::Ok, S::Error> {
        use serde::ser::SerializeStruct;
        let segments: Vec<[usize; 2]> = self.segments.iter().map(|r| [r.start, r.end]).collect();
        let mut st = s.serialize_struct("HoldReport", 2)?;
        st.serialize_field("segments", &segments)?;
        st.serialize_field("frames", &self.frames())?;
        st.end()
    }
}

/// Segments shorter than this are left alone: an average over two frames removes little
/// noise, and such a run is more likely a tracker glitch of the object than a hold.
const MIN_SEGMENT_FRAMES: usize = 3;

/// The frames in which the object is held by this module's rule (see [`HoldConfig`]):
/// where it moves, with short rests merged and each run padded; half-open ranges, in
/// order, disjoint.
pub fn hold_segments(seq: &Sequence, config: &HoldConfig) -> Result<Vec<Range<usize>>> {
    config.validate()?;
    let t = seq.len();
    if t < 2 || !(seq.fps.is_finite() && seq.fps > 0.0) {
        return Ok(Vec::new());
    }
    // Speed of the step from frame f − 1 to f (m/s) marks both frames.
    let mut moving = vec![false; t];
    for f in 1..t {
        let step = (seq.obj_transl[f] - seq.obj_transl[f - 1]).length();
        let turn = rotation_vector(seq.object_rotation(f - 1).transpose() * seq.object_rotation(f))
            .length();
        if (step + config.lever_m * turn) * seq.fps > config.min_object_speed_m_s {
            moving[f - 1] = true;
            moving[f] = true;
        }
    }
    let frames = |s: f64| (s * seq.fps).round() as usize;
    let (gap, before, after) = (
        frames(config.merge_gap_s),
        frames(config.pad_before_s),
        frames(config.pad_after_s),
    );
    let mut runs: Vec<Range<usize>> = Vec::new();
    let mut f = 0;
    while f < t {
        if !moving[f] {
            f += 1;
            continue;
        }
        let start = f;
        while f < t && moving[f] {
            f += 1;
        }
        match runs.last_mut() {
            Some(last) if start - last.end <= gap => last.end = f,
            _ => runs.push(start..f),
        }
    }
    let mut out: Vec<Range<usize>> = Vec::new();
    for r in runs {
        let r = r.start.saturating_sub(before)..(r.end + after).min(t);
        match out.last_mut() {
            Some(last) if r.start <= last.end => last.end = r.end,
            _ => out.push(r),
        }
    }
    out.retain(|r| r.len() >= MIN_SEGMENT_FRAMES);
    Ok(out)
}

/// `seq` with the hand averaged in the object's frame over each of its
/// [`hold_segments`] (see the module docs). Posed vertices and joints, when the input
/// carries them, are recomputed for the averaged frames' sake; everything else is
/// unchanged, and frames outside the segments keep their values to the bit.
pub fn average_holds(
    seq: &Sequence,
    model: &HandModel,
    config: &HoldConfig,
) -> Result<(Sequence, HoldReport)> {
    seq.validate(Some(model))?;
    if model.side() != seq.side {
        return Err(FitError::Mismatch(format!(
            "hold averaging: the sequence is a {} hand, the model a {} hand",
            seq.side.as_str(),
            model.side().as_str()
        )));
    }
    let segments = hold_segments(seq, config)?;
    let mut out = seq.clone();
    if segments.is_empty() {
        return Ok((out, HoldReport { segments }));
    }
    let root = model.root_joint(&seq.hand_betas)?;
    // The hand's root rotation and translation in the object's frame, per frame.
    let (rel_rot, rel_transl): (Vec<DMat3>, Vec<DVec3>) = (0..seq.len())
        .map(|f| {
            let p = seq
                .hand_params(f)
                .to_frame(seq.object_rotation(f), seq.obj_transl[f], root);
            (rodrigues(p.global_orient), p.transl)
        })
        .unzip();
    let sigma = config.window_s.map(|s| s * seq.fps);
    for seg in &segments {
        let averaged: Vec<(DVec3, DVec3, Vec<f64>)> = seg
            .clone()
            .into_par_iter()
            .map(|f| {
                // Gaussian weights over the segment, cut at 3 σ.
                let (lo, hi) = match sigma {
                    Some(s) => {
                        let reach = (3.0 * s).ceil() as usize;
                        (
                            f.saturating_sub(reach).max(seg.start),
                            (f + reach + 1).min(seg.end),
                        )
                    }
                    None => (seg.start, seg.end),
                };
                let w: Vec<f64> = (lo..hi)
                    .map(|g| match sigma {
                        Some(s) => (-0.5 * ((g as f64 - f as f64) / s).powi(2)).exp(),
                        None => 1.0,
                    })
                    .collect();
                let total: f64 = w.iter().sum();
                let r = weighted_rotation_mean(&rel_rot[lo..hi], &w, rel_rot[f]);
                let transl = rel_transl[lo..hi]
                    .iter()
                    .zip(&w)
                    .map(|(t, w)| *t * *w)
                    .sum::<DVec3>()
                    / total;
                let mut pose = vec![0.0; seq.hand_pose[f].len()];
                for (p, w) in seq.hand_pose[lo..hi].iter().zip(&w) {
                    for (acc, v) in pose.iter_mut().zip(p) {
                        *acc += w * v;
                    }
                }
                pose.iter_mut().for_each(|p| *p /= total);
                (rotation_vector(r), transl, pose)
            })
            .collect();
        for (f, (orient, transl, pose)) in seg.clone().zip(averaged) {
            let mut p = seq.hand_params(f);
            p.global_orient = orient;
            p.transl = transl;
            let world = p.from_frame(seq.object_rotation(f), seq.obj_transl[f], root);
            out.hand_global_orient[f] = world.global_orient;
            out.hand_transl[f] = world.transl;
            out.hand_pose[f] = pose;
        }
    }
    if seq.hand_verts.is_some() || seq.hand_joints.is_some() {
        out = out.with_posed_hand(model)?;
    }
    Ok((out, HoldReport { segments }))
}

/// The weighted Karcher (geodesic least-squares) mean of rotations close to each other,
/// by Gauss–Newton steps in the tangent space from `start`.
fn weighted_rotation_mean(rots: &[DMat3], weights: &[f64], start: DMat3) -> DMat3 {
    let total: f64 = weights.iter().sum();
    let mut mean = start;
    for _ in 0..10 {
        let inv = mean.transpose();
        let step = rots
            .iter()
            .zip(weights)
            .map(|(r, w)| rotation_vector(inv * *r) * *w)
            .sum::<DVec3>()
            / total;
        mean *= rodrigues(step);
        if step.length() < 1e-12 {
            break;
        }
    }
    mean
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;
    use rand_distr::{Distribution, Normal};
    use toch_mano::Side;

    /// A hand rigidly held by an object that rests for `rest` frames, moves (turning and
    /// translating) for `moving` frames and rests again for `rest` frames, at 30 fps.
    fn carried(model: &HandModel, rest: usize, moving: usize) -> Sequence {
        let t = 2 * rest + moving;
        let root = model.root_joint(&[0.0; 10]).unwrap();
        let held = {
            let mut p = toch_mano::HandParams::rest(model);
            p.global_orient = DVec3::new(0.3, -0.2, 0.1);
            p.transl = DVec3::new(0.02, 0.05, -0.01);
            p
        };
        let mut seq = Sequence {
            hand_global_orient: Vec::new(),
            hand_pose: Vec::new(),
            hand_transl: Vec::new(),
            hand_betas: vec![0.0; 10],
            side: model.side(),
            obj_global_orient: Vec::new(),
            obj_transl: Vec::new(),
            fps: 30.0,
            hand_verts: None,
            hand_joints: None,
            contact: None,
            object_name: None,
        };
        for f in 0..t {
            let s = (f.clamp(rest, rest + moving) - rest) as f64 / moving as f64;
            let (orient, transl) = (
                DVec3::new(0.0, 0.8 * s, 0.2 * s),
                DVec3::new(0.1 * s, 0.3 * s, 0.0),
            );
            let w = held.from_frame(rodrigues(orient), transl, root);
            seq.hand_global_orient.push(w.global_orient);
            seq.hand_transl.push(w.transl);
            seq.hand_pose.push(
                (0..model.articulated_len())
                    .map(|k| 0.01 * k as f64)
                    .collect(),
            );
            seq.obj_global_orient.push(orient);
            seq.obj_transl.push(transl);
        }
        seq
    }

    fn model() -> HandModel {
        HandModel::builtin(Side::Right).unwrap()
    }

    #[test]
    fn holds_are_the_moving_frames_padded_with_pauses_merged() {
        let model = model();
        let seq = carried(&model, 20, 40);
        let cfg = HoldConfig::default();
        // The object moves from frame 20 to 60 (both ends of each step count); 0.25 s at
        // 30 fps pads 8 frames on each side.
        assert_eq!(hold_segments(&seq, &cfg).unwrap(), vec![12..69]);
        let no_pad = HoldConfig {
            pad_before_s: 0.0,
            pad_after_s: 0.0,
            ..cfg
        };
        assert_eq!(hold_segments(&seq, &no_pad).unwrap(), vec![20..61]);
        // A pause of 5 frames in the middle is merged; one of 20 frames is not.
        for (pause, merged) in [(5, true), (20, false)] {
            let mut s = seq.clone();
            let mid = 40;
            for f in mid..s.len() {
                let g = f.saturating_sub(pause).max(mid);
                s.obj_transl[f] = seq.obj_transl[g];
                s.obj_global_orient[f] = seq.obj_global_orient[g];
            }
            let segs = hold_segments(&s, &no_pad).unwrap();
            assert_eq!(segs.len(), if merged { 1 } else { 2 }, "{pause}: {segs:?}");
        }
        // An object at rest is never held.
        let mut still = seq.clone();
        still.obj_transl = vec![DVec3::ZERO; seq.len()];
        still.obj_global_orient = vec![DVec3::ZERO; seq.len()];
        assert!(hold_segments(&still, &cfg).unwrap().is_empty());
    }

    #[test]
    fn a_noise_free_hold_is_a_fixed_point() {
        let model = model();
        let seq = carried(&model, 15, 50);
        let (out, report) = average_holds(&seq, &model, &HoldConfig::default()).unwrap();
        assert_eq!(report.segments, vec![7..74]);
        for f in 0..seq.len() {
            assert!(
                (out.hand_transl[f] - seq.hand_transl[f]).length() < 1e-9,
                "{f}"
            );
            assert!(
                (rodrigues(out.hand_global_orient[f]) - rodrigues(seq.hand_global_orient[f]))
                    .abs_diff_eq(DMat3::ZERO, 1e-9),
                "{f}"
            );
            for (a, b) in out.hand_pose[f].iter().zip(&seq.hand_pose[f]) {
                assert!((a - b).abs() < 1e-12);
            }
        }
    }

    /// Drift-like noise on the hand (slow, so a smoother would keep it) is reduced in
    /// the held frames and left alone elsewhere.
    #[test]
    fn averaging_removes_noise_in_the_held_frames_only() {
        let model = model();
        let clean = carried(&model, 20, 90);
        let mut noisy = clean.clone();
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        let n = Normal::new(0.0, 1.0).unwrap();
        let (rho, sigma) = (0.9_f64, 0.01);
        let mut state = [0.0_f64; 6];
        for f in 0..noisy.len() {
            for s in state.iter_mut() {
                *s = rho * *s + (1.0 - rho * rho).sqrt() * n.sample(&mut rng);
            }
            noisy.hand_transl[f] += DVec3::new(state[0], state[1], state[2]) * sigma;
            noisy.hand_global_orient[f] += DVec3::new(state[3], state[4], state[5]) * 0.05;
        }
        let cfg = HoldConfig::default();
        let (out, report) = average_holds(&noisy, &model, &cfg).unwrap();
        let held: Vec<usize> = report.segments.iter().flat_map(|s| s.clone()).collect();
        let rms = |s: &Sequence, frames: &[usize]| {
            let root = model.root_joint(&s.hand_betas).unwrap();
            let e: f64 = frames
                .iter()
                .map(|&f| {
                    // Error of the root joint's position (the root rotation turns about it).
                    (root + s.hand_transl[f] - (root + clean.hand_transl[f])).length_squared()
                })
                .sum();
            (e / frames.len() as f64).sqrt()
        };
        let (before, after) = (rms(&noisy, &held), rms(&out, &held));
        assert!(after < 0.6 * before, "{before} -> {after}");
        for f in (0..noisy.len()).filter(|f| !held.contains(f)) {
            assert_eq!(out.hand_transl[f], noisy.hand_transl[f]);
            assert_eq!(out.hand_global_orient[f], noisy.hand_global_orient[f]);
            assert_eq!(out.hand_pose[f], noisy.hand_pose[f]);
        }
    }

    #[test]
    fn bad_settings_and_the_wrong_side_are_refused() {
        let model = model();
        let seq = carried(&model, 5, 20);
        for bad in [
            HoldConfig {
                min_object_speed_m_s: f64::NAN,
                ..HoldConfig::default()
            },
            HoldConfig {
                pad_after_s: -1.0,
                ..HoldConfig::default()
            },
            HoldConfig {
                window_s: Some(0.0),
                ..HoldConfig::default()
            },
        ] {
            let e = average_holds(&seq, &model, &bad).unwrap_err().to_string();
            assert!(e.contains("hold averaging"), "{e}");
        }
        let left = HandModel::builtin(Side::Left).unwrap();
        assert!(average_holds(&seq, &left, &HoldConfig::default()).is_err());
    }
}
