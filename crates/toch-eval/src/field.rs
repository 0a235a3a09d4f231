//! How well a predicted TOCH field agrees with the ground-truth field on the same object
//! points: what a denoiser recovers, measured on the field itself before any hand is
//! fitted to it.

use toch_field::TochField;

use crate::{EvalError, Result};

/// Correspondence agreement accumulated over frames (and sequences): counts and sums, with
/// the rates derived from them, so several sequences pool into one figure.
#[derive(Debug, Clone, Copy, PartialEq, Default, serde::Serialize)]
pub struct FieldAgreement {
    /// Frames compared.
    pub frames: usize,
    /// Point-frames compared.
    pub point_frames: usize,
    /// Point-frames with a ground-truth correspondence.
    pub truth_positives: usize,
    /// Point-frames with a predicted correspondence.
    pub predicted_positives: usize,
    /// Point-frames with both.
    pub true_positives: usize,
    /// Σ |d̂ − d| over the true positives, metres.
    pub sum_abs_d_m: f64,
    /// Σ (d̂ − d) over the true positives, metres: positive when the predicted
    /// distances put the hand farther out than the truth.
    pub sum_d_m: f64,
    /// Σ ‖ŷ − y‖ over the true positives, in metres on the hand template (canonical
    /// distances divided by the canonical scale).
    pub sum_y_m: f64,
    /// True positives whose ground-truth point is within [`FieldAgreement::NEAR_M`] of
    /// the hand (|d| ≤ 1 cm): the correspondences that decide where the fingers touch.
    pub near_true_positives: usize,
    /// Σ ‖ŷ − y‖ over those, metres on the template.
    pub sum_near_y_m: f64,
    /// Σ (d̂ − d) over those, metres.
    pub sum_near_d_m: f64,
}

impl FieldAgreement {
    /// The ground-truth distance (metres) up to which a correspondence counts as near
    /// contact in [`FieldAgreement::near_y_error_mm`].
    pub const NEAR_M: f32 = 0.01;

    /// Adds the frames of `pred` against `truth` (same points, frames and canonical space).
    pub fn add(&mut self, pred: &TochField, truth: &TochField) -> Result<()> {
        if pred.num_frames() != truth.num_frames() || pred.num_points() != truth.num_points() {
            return Err(EvalError::Mismatch(format!(
                "field of {} frames × {} points against a ground truth of {} × {}",
                pred.num_frames(),
                pred.num_points(),
                truth.num_frames(),
                truth.num_points()
            )));
        }
        if (pred.space.scale - truth.space.scale).abs() > 1e-9 * truth.space.scale.abs()
            || pred.mirrored != truth.mirrored
        {
            return Err(EvalError::Mismatch(
                "the fields live in different canonical spaces or hand frames".into(),
            ));
        }
        let scale = truth.space.scale.abs().max(1e-12);
        for f in 0..truth.num_frames() {
            for i in 0..truth.num_points() {
                let (p, t) = (pred.c[f][i], truth.c[f][i]);
                self.truth_positives += t as usize;
                self.predicted_positives += p as usize;
                if p && t {
                    self.true_positives += 1;
                    let dd = (pred.d[f][i] - truth.d[f][i]) as f64;
                    self.sum_abs_d_m += dd.abs();
                    self.sum_d_m += dd;
                    let y_m = (pred.y[f][i] - truth.y[f][i]).length() as f64 / scale;
                    self.sum_y_m += y_m;
                    if truth.d[f][i].abs() <= Self::NEAR_M {
                        self.near_true_positives += 1;
                        self.sum_near_y_m += y_m;
                        self.sum_near_d_m += dd;
                    }
                }
            }
        }
        self.frames += truth.num_frames();
        self.point_frames += truth.num_frames() * truth.num_points();
        Ok(())
    }

    /// Share of predicted correspondences that are true, %; 0 with no prediction.
    pub fn precision_pct(&self) -> f64 {
        pct(self.true_positives, self.predicted_positives)
    }

    /// Share of true correspondences predicted, %; 0 with no truth.
    pub fn recall_pct(&self) -> f64 {
        pct(self.true_positives, self.truth_positives)
    }

    /// Intersection over union of the correspondence sets, %.
    pub fn iou_pct(&self) -> f64 {
        pct(
            self.true_positives,
            self.truth_positives + self.predicted_positives - self.true_positives,
        )
    }

    /// Mean |d̂ − d| over the true positives, millimetres (NaN with none).
    pub fn d_mae_mm(&self) -> f64 {
        1e3 * self.sum_abs_d_m / self.true_positives as f64
    }

    /// Mean d̂ − d over the true positives, millimetres (NaN with none): the bias of the
    /// distances, positive outward.
    pub fn d_bias_mm(&self) -> f64 {
        1e3 * self.sum_d_m / self.true_positives as f64
    }

    /// Mean ‖ŷ − y‖ over the true positives, millimetres on the template (NaN with none).
    pub fn y_error_mm(&self) -> f64 {
        1e3 * self.sum_y_m / self.true_positives as f64
    }

    /// Mean d̂ − d over the true positives within [`FieldAgreement::NEAR_M`] of the
    /// hand, millimetres (NaN with none).
    pub fn near_d_bias_mm(&self) -> f64 {
        1e3 * self.sum_near_d_m / self.near_true_positives as f64
    }

    /// Mean ‖ŷ − y‖ over the true positives within [`FieldAgreement::NEAR_M`] of the
    /// hand, millimetres on the template (NaN with none).
    pub fn near_y_error_mm(&self) -> f64 {
        1e3 * self.sum_near_y_m / self.near_true_positives as f64
    }
}

fn pct(a: usize, b: usize) -> f64 {
    if b == 0 {
        0.0
    } else {
        100.0 * a as f64 / b as f64
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use glam::Vec3;
    use toch_field::CanonicalSpace;

    fn field(c: &[&[bool]], d: f32, y: Vec3) -> TochField {
        let n = c[0].len();
        TochField {
            points: vec![Vec3::ZERO; n],
            normals: vec![Vec3::Z; n],
            c: c.iter().map(|r| r.to_vec()).collect(),
            d: c.iter()
                .map(|r| r.iter().map(|&b| if b { d } else { 0.0 }).collect())
                .collect(),
            y: c.iter()
                .map(|r| r.iter().map(|&b| if b { y } else { Vec3::ZERO }).collect())
                .collect(),
            cutoff_m: 0.1,
            space: CanonicalSpace {
                scale: 5.0,
                centre: glam::DVec3::ZERO,
            },
            model: "test".into(),
            mirrored: false,
            confidence: None,
        }
    }

    #[test]
    fn counts_rates_and_errors() {
        let truth = field(
            &[&[true, true, false, false], &[true, false, false, false]],
            0.010,
            Vec3::ZERO,
        );
        let pred = field(
            &[&[true, false, true, false], &[true, false, false, false]],
            0.013,
            Vec3::new(0.0, 0.05, 0.0),
        );
        let mut a = FieldAgreement::default();
        a.add(&pred, &truth).unwrap();
        assert_eq!((a.frames, a.point_frames), (2, 8));
        assert_eq!(
            (a.truth_positives, a.predicted_positives, a.true_positives),
            (3, 3, 2)
        );
        assert!((a.precision_pct() - 200.0 / 3.0).abs() < 1e-9);
        assert!((a.recall_pct() - 200.0 / 3.0).abs() < 1e-9);
        assert!((a.iou_pct() - 50.0).abs() < 1e-9);
        assert!((a.d_mae_mm() - 3.0).abs() < 1e-3);
        // 1.3 cm predicted against 1 cm true: 3 mm outward.
        assert!((a.d_bias_mm() - 3.0).abs() < 1e-3);
        // 0.05 canonical units at scale 5 is 1 cm on the template.
        assert!((a.y_error_mm() - 10.0).abs() < 1e-3);
        // Both true positives are 1 cm from the hand: near contact, same error.
        assert_eq!(a.near_true_positives, 2);
        assert!((a.near_y_error_mm() - 10.0).abs() < 1e-3);
        // Moved 3 cm away, the second frame's point leaves the near set.
        let mut far = truth.clone();
        far.d[1][0] = 0.03;
        far.y[1][0] = Vec3::new(0.0, 0.15, 0.0);
        let mut b = FieldAgreement::default();
        b.add(&pred, &far).unwrap();
        assert_eq!((b.true_positives, b.near_true_positives), (2, 1));
        assert!((b.near_y_error_mm() - 10.0).abs() < 1e-3);
        assert!((b.y_error_mm() - 15.0).abs() < 1e-3);
        // The far point's truth (3 cm) is beyond the prediction (1.3 cm): errors of
        // +3 and −17 mm, bias −7, mean absolute 10.
        assert!((b.d_bias_mm() + 7.0).abs() < 1e-3);
        // Only the first frame's point (+3 mm) is near.
        assert!((b.near_d_bias_mm() - 3.0).abs() < 1e-3);
        assert!((b.d_mae_mm() - 10.0).abs() < 1e-3);
        // Pooling a second copy keeps the rates and doubles the counts.
        a.add(&pred, &truth).unwrap();
        assert_eq!(a.true_positives, 4);
        assert!((a.iou_pct() - 50.0).abs() < 1e-9);
        // A field of another shape is refused.
        let short = field(&[&[true, true, false, false]], 0.01, Vec3::ZERO);
        assert!(a.add(&short, &truth).is_err());
    }
}
