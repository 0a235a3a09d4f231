//! A non-learned denoiser: per-point robust temporal consensus of a field.
//!
//! Object points are fixed in the object frame, so each point's `(c, d, y)` over time is a
//! time series; during a stable grasp the true series is nearly constant while a tracker's
//! noise changes it every frame. [`temporal_consensus`] replaces each point's record by the
//! robust consensus of its neighbours in time: `c` by the majority over the window, `d` by
//! its median and `y` by its medoid (the window's own y closest in sum to the others, so
//! it stays on the hand surface, where a per-coordinate median of hits on two fingers
//! would not) over the window's frames that have a correspondence. It is the floor a learned denoiser has to clear, and a cheap mode.

use crate::error::{FieldError, Result};
use crate::field::TochField;

/// Settings of [`temporal_consensus`].
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct ConsensusConfig {
    /// Frames on each side of the window (the window has `2·radius + 1` frames, fewer at
    /// the ends of the sequence).
    pub radius: usize,
    /// Share of the window's frames that must have a correspondence at a point for the
    /// consensus to keep one there, in (0, 1].
    pub min_share: f32,
}

impl Default for ConsensusConfig {
    fn default() -> Self {
        // Chosen on the validation object (docs/TRAINING-HISTORY.md, "The consensus baseline").
        ConsensusConfig {
            radius: 7,
            min_share: 0.5,
        }
    }
}

impl ConsensusConfig {
    /// Refuses a share outside (0, 1] (or NaN).
    pub fn validate(&self) -> Result<()> {
        if !(self.min_share > 0.0 && self.min_share <= 1.0) {
            return Err(FieldError::Mismatch(format!(
                "consensus share must be in (0, 1], not {}",
                self.min_share
            )));
        }
        Ok(())
    }
}

/// The median of `v` (the mean of the two middle values for an even count); `v` is
/// reordered. `v` must not be empty.
fn median(v: &mut [f32]) -> f32 {
    let n = v.len();
    let m = n / 2;
    let (_, hi, _) = v.select_nth_unstable_by(m, f32::total_cmp);
    let hi = *hi;
    if n % 2 == 1 {
        hi
    } else {
        let lo = v[..m].iter().copied().fold(f32::NEG_INFINITY, f32::max);
        0.5 * (lo + hi)
    }
}

/// The element of `v` with the least sum of distances to the others (the first of equals);
/// `v` must not be empty.
fn medoid(v: &[glam::Vec3]) -> glam::Vec3 {
    let cost = |p: &glam::Vec3| v.iter().map(|q| p.distance(*q)).sum::<f32>();
    let mut best = (f32::INFINITY, v[0]);
    for p in v {
        let c = cost(p);
        if c < best.0 {
            best = (c, *p);
        }
    }
    best.1
}

/// The per-point temporal consensus of `field` (see the module docs). Deterministic; the
/// points, cut-off, canonical space and model are kept.
pub fn temporal_consensus(field: &TochField, config: &ConsensusConfig) -> Result<TochField> {
    config.validate()?;
    let (t_len, n) = (field.num_frames(), field.num_points());
    let mut out = field.clone();
    // The consensus replaces the values a confidence would describe.
    out.confidence = None;
    let mut ds = Vec::with_capacity(2 * config.radius + 1);
    let mut ys: Vec<glam::Vec3> = Vec::with_capacity(2 * config.radius + 1);
    for t in 0..t_len {
        let (a, b) = (
            t.saturating_sub(config.radius),
            (t + config.radius + 1).min(t_len),
        );
        let need = (config.min_share * (b - a) as f32).ceil().max(1.0) as usize;
        for i in 0..n {
            ds.clear();
            ys.clear();
            for s in a..b {
                if field.c[s][i] {
                    ds.push(field.d[s][i]);
                    ys.push(field.y[s][i]);
                }
            }
            if ds.len() >= need {
                out.c[t][i] = true;
                out.d[t][i] = median(&mut ds);
                out.y[t][i] = medoid(&ys);
            } else {
                out.c[t][i] = false;
                out.d[t][i] = 0.0;
                out.y[t][i] = glam::Vec3::ZERO;
            }
        }
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::canonical::CanonicalSpace;
    use glam::Vec3;

    fn field(c: Vec<Vec<bool>>, d: Vec<Vec<f32>>) -> TochField {
        let (t, n) = (c.len(), c[0].len());
        let y = (0..t)
            .map(|s| {
                (0..n)
                    .map(|i| Vec3::splat(d[s][i] * c[s][i] as u8 as f32))
                    .collect()
            })
            .collect();
        TochField {
            points: vec![Vec3::ZERO; n],
            normals: vec![Vec3::Z; n],
            c,
            d,
            y,
            cutoff_m: 0.1,
            space: CanonicalSpace {
                scale: 1.0,
                centre: glam::DVec3::ZERO,
            },
            model: "test".into(),
            mirrored: false,
            confidence: None,
        }
    }

    #[test]
    fn median_of_odd_and_even_counts() {
        assert_eq!(median(&mut [3.0, 1.0, 2.0]), 2.0);
        assert_eq!(median(&mut [4.0, 1.0, 3.0, 2.0]), 2.5);
        assert_eq!(median(&mut [5.0]), 5.0);
    }

    #[test]
    fn medoid_stays_on_the_samples() {
        let a = Vec3::new(1.0, 0.0, 0.0);
        let b = Vec3::new(0.0, 1.0, 0.0);
        // Two hits on one finger, one on another: a member of the majority, never a
        // point between them.
        assert_eq!(medoid(&[a, b, a]), a);
        assert_eq!(medoid(&[b]), b);
    }

    #[test]
    fn outliers_and_flicker_are_voted_out() {
        // One point, 7 frames: d is 0.01 except one outlier frame; c flickers off once.
        let c = vec![
            vec![true],
            vec![true],
            vec![false],
            vec![true],
            vec![true],
            vec![true],
            vec![true],
        ];
        let mut d: Vec<Vec<f32>> = c
            .iter()
            .map(|f| vec![if f[0] { 0.01 } else { 0.0 }])
            .collect();
        d[4][0] = 0.09;
        let f = field(c, d);
        let out = temporal_consensus(
            &f,
            &ConsensusConfig {
                radius: 2,
                min_share: 0.5,
            },
        )
        .unwrap();
        assert!(out.c.iter().all(|f| f[0]), "the flicker is filled");
        for s in 0..7 {
            assert!(
                (out.d[s][0] - 0.01).abs() < 1e-6,
                "frame {s}: {}",
                out.d[s][0]
            );
            assert!((out.y[s][0] - Vec3::splat(0.01)).length() < 1e-6);
        }
        // A correspondence present in one frame of five is dropped.
        let c = vec![
            vec![false],
            vec![false],
            vec![true],
            vec![false],
            vec![false],
        ];
        let d = vec![vec![0.0], vec![0.0], vec![0.02], vec![0.0], vec![0.0]];
        let out = temporal_consensus(&field(c, d), &ConsensusConfig::default()).unwrap();
        assert!(out.c.iter().all(|f| !f[0]));
        assert!(out.d.iter().all(|f| f[0] == 0.0));
    }

    #[test]
    fn bad_share_is_refused() {
        let f = field(vec![vec![true]], vec![vec![0.0]]);
        for share in [0.0, -1.0, 1.5, f32::NAN] {
            let cfg = ConsensusConfig {
                radius: 1,
                min_share: share,
            };
            assert!(temporal_consensus(&f, &cfg).is_err(), "{share}");
        }
    }
}
