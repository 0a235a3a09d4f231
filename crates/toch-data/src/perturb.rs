//! Synthetic tracking errors: the paper's protocols T, R and B, drawn i.i.d. per frame as
//! in the paper or temporally correlated like a real tracker's drift and jitter.
//!
//! The official code drew one noisy copy offline and reused it for every epoch; here every
//! call draws afresh from its seed, so training can resample noise each epoch.
//!
//! **Pose noise.** The paper perturbs the 24 unwhitened MANO PCA coefficients (σ = 0.3 or
//! 0.5), i.e. the articulated axis-angle pose moves by `Σ_k z_k C_k` with `z_k ~ N(0, σ²)`.
//! For a model whose basis is a real PCA (MANO) that is what happens. For a model without
//! one (the built-in hand's basis is the identity), the noise is isotropic axis-angle noise
//! with the same total variance: MANO's components are orthonormal, so 24 coefficients of
//! variance σ² spread 24σ² over the 45 pose dimensions, and the equivalent per-component
//! σ is `σ·√(24/45)` (0.219 rad for σ = 0.3, 0.365 for 0.5). See
//! [`equivalent_axis_angle_sigma`].

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};
use toch_field::Sequence;
use toch_mano::HandModel;

use crate::error::{DataError, Result};

/// The paper's named protocols.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub enum Protocol {
    /// Translation only (σ 0.01 m by default; the paper also uses 0.02).
    T,
    /// Articulated pose only (σ 0.3 on 24 PCA coefficients; the paper also uses 0.5).
    R,
    /// Both (0.01 m and 0.3), plus the official 0.05 rad on the root orientation.
    B,
}

impl Protocol {
    /// Parses `T`, `R` or `B` (case-insensitive).
    pub fn parse(s: &str) -> Option<Protocol> {
        match s.to_ascii_uppercase().as_str() {
            "T" => Some(Protocol::T),
            "R" => Some(Protocol::R),
            "B" => Some(Protocol::B),
            _ => None,
        }
    }
}

/// How noise evolves over time.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub enum NoiseMode {
    /// Independent per frame (the paper).
    Iid,
    /// Tracker-like: a slowly drifting part (first-order autoregressive, correlation time
    /// `correlation_s` seconds) plus per-frame jitter carrying `jitter_fraction` of the
    /// variance. The marginal standard deviation per frame equals the i.i.d. mode's.
    Correlated {
        /// Correlation time of the drift, seconds.
        correlation_s: f64,
        /// Share of the variance that is white jitter, in [0, 1].
        jitter_fraction: f64,
    },
}

/// Correlation time of [`PerturbConfig::drifting`], seconds: ρ = exp(−1/(30 fps · τ)) =
/// 0.9 per frame.
pub const DRIFT_CORRELATION_S: f64 = 0.316_374;

/// Noise levels.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct PerturbConfig {
    /// Per-axis σ of the hand translation, metres.
    pub transl_sigma_m: f64,
    /// Per-component σ added to the root axis-angle, radians.
    pub orient_sigma_rad: f64,
    /// σ of each of `pca_components` PCA coefficients (see the module docs for models
    /// without a PCA basis).
    pub pose_sigma_pca: f64,
    /// Number of PCA coefficients perturbed (24 as in GRAB/TOCH).
    pub pca_components: usize,
    /// Time structure.
    pub mode: NoiseMode,
}

impl PerturbConfig {
    /// A named protocol; `level` overrides its main σ (metres for T, PCA σ for R, both
    /// scaled proportionally for B).
    pub fn protocol(p: Protocol, level: Option<f64>) -> PerturbConfig {
        let base = PerturbConfig {
            transl_sigma_m: 0.0,
            orient_sigma_rad: 0.0,
            pose_sigma_pca: 0.0,
            pca_components: 24,
            mode: NoiseMode::Iid,
        };
        match p {
            Protocol::T => PerturbConfig {
                transl_sigma_m: level.unwrap_or(0.01),
                ..base
            },
            Protocol::R => PerturbConfig {
                pose_sigma_pca: level.unwrap_or(0.3),
                ..base
            },
            Protocol::B => {
                let s = level.map_or(1.0, |l| l / 0.01);
                PerturbConfig {
                    transl_sigma_m: 0.01 * s,
                    orient_sigma_rad: 0.05,
                    pose_sigma_pca: 0.3 * s,
                    ..base
                }
            }
        }
    }

    /// The same σ as tracker-like drift: first-order autoregressive with ρ = 0.9 per frame
    /// at 30 fps ([`DRIFT_CORRELATION_S`]) and no white jitter, so the marginal σ per
    /// frame is unchanged but smoothing cannot remove it.
    pub fn drifting(self) -> PerturbConfig {
        PerturbConfig {
            mode: NoiseMode::Correlated {
                correlation_s: DRIFT_CORRELATION_S,
                jitter_fraction: 0.0,
            },
            ..self
        }
    }

    /// `T`, `R` or `B` at their default levels (i.i.d., the paper's), or the same with a
    /// trailing `c` for [`PerturbConfig::drifting`] (`Bc`); case-insensitive.
    pub fn parse_protocol(s: &str) -> Option<PerturbConfig> {
        match s.strip_suffix(['c', 'C']) {
            Some(n) if !n.is_empty() => {
                Some(PerturbConfig::protocol(Protocol::parse(n)?, None).drifting())
            }
            _ => Some(PerturbConfig::protocol(Protocol::parse(s)?, None)),
        }
    }

    fn validate(&self) -> Result<()> {
        let ok = |v: f64| v.is_finite() && v >= 0.0;
        if !(ok(self.transl_sigma_m) && ok(self.orient_sigma_rad) && ok(self.pose_sigma_pca)) {
            return Err(DataError::Invalid(
                "noise levels must be finite and non-negative".into(),
            ));
        }
        if let NoiseMode::Correlated {
            correlation_s,
            jitter_fraction,
        } = self.mode
            && !(correlation_s.is_finite()
                && correlation_s > 0.0
                && (0.0..=1.0).contains(&jitter_fraction))
        {
            return Err(DataError::Invalid(
                "correlated noise needs correlation_s > 0 and jitter_fraction in [0, 1]".into(),
            ));
        }
        Ok(())
    }
}

/// Per-component axis-angle σ equivalent to σ on `k` orthonormal PCA coefficients over a
/// pose of `dims` values (same total variance).
pub fn equivalent_axis_angle_sigma(pca_sigma: f64, k: usize, dims: usize) -> f64 {
    pca_sigma * (k as f64 / dims.max(1) as f64).sqrt()
}

/// Does `model` carry a real pose-PCA basis (not the identity placeholder)?
pub fn has_pose_pca(model: &HandModel) -> bool {
    let n = model.articulated_len();
    let k = model.num_pca_components();
    let c = &model.parts().pca_components;
    if k == 0 {
        return false;
    }
    let identity = (0..k).all(|r| {
        (0..n).all(|col| {
            let want = if r == col { 1.0 } else { 0.0 };
            (c[r * n + col] - want).abs() < 1e-9
        })
    });
    !identity
}

/// A unit-variance noise process per channel, i.i.d. or correlated.
struct UnitNoise {
    rng: ChaCha8Rng,
    state: Vec<f64>,
    rho: f64,
    jitter: f64,
    started: bool,
}

impl UnitNoise {
    fn new(channels: usize, mode: NoiseMode, fps: f64, rng: ChaCha8Rng) -> UnitNoise {
        let (rho, jitter) = match mode {
            NoiseMode::Iid => (0.0, 1.0),
            NoiseMode::Correlated {
                correlation_s,
                jitter_fraction,
            } => ((-1.0 / (fps * correlation_s)).exp(), jitter_fraction),
        };
        UnitNoise {
            rng,
            state: vec![0.0; channels],
            rho,
            jitter,
            started: false,
        }
    }

    fn next(&mut self) -> Vec<f64> {
        let (rho, jf) = (self.rho, self.jitter);
        let started = self.started;
        self.started = true;
        let mut out = Vec::with_capacity(self.state.len());
        for s in self.state.iter_mut() {
            let e: f64 = StandardNormal.sample(&mut self.rng);
            *s = if started {
                rho * *s + (1.0 - rho * rho).sqrt() * e
            } else {
                e
            };
            let w: f64 = StandardNormal.sample(&mut self.rng);
            out.push((1.0 - jf).sqrt() * *s + jf.sqrt() * w);
        }
        out
    }
}

/// A noisy copy of `seq` (world frame, same model). Hand vertices and joints are
/// recomputed when the input carries them; generator contact labels are dropped (they
/// describe the clean hand).
pub fn perturb(
    seq: &Sequence,
    model: &HandModel,
    config: &PerturbConfig,
    seed: u64,
) -> Result<Sequence> {
    config.validate()?;
    seq.validate(Some(model))?;
    let n = model.articulated_len();
    let pca = has_pose_pca(model);
    let k = if pca {
        config.pca_components.min(model.num_pca_components())
    } else {
        n
    };
    let pose_sigma = if pca {
        config.pose_sigma_pca
    } else {
        equivalent_axis_angle_sigma(config.pose_sigma_pca, config.pca_components, n)
    };
    let mut noise = UnitNoise::new(6 + k, config.mode, seq.fps, ChaCha8Rng::seed_from_u64(seed));
    let comps = &model.parts().pca_components;
    let mut out = seq.clone();
    for f in 0..seq.len() {
        let z = noise.next();
        for a in 0..3 {
            out.hand_transl[f][a] += config.transl_sigma_m * z[a];
            out.hand_global_orient[f][a] += config.orient_sigma_rad * z[3 + a];
        }
        let pose = &mut out.hand_pose[f];
        if pca {
            for (c, zc) in z[6..].iter().enumerate() {
                for (i, p) in pose.iter_mut().enumerate() {
                    *p += pose_sigma * zc * comps[c * n + i];
                }
            }
        } else {
            for (p, zc) in pose.iter_mut().zip(&z[6..]) {
                *p += pose_sigma * zc;
            }
        }
    }
    out.contact = None;
    // Posed vertices and joints of the input would describe the clean hand: re-pose them.
    if seq.hand_verts.is_some() || seq.hand_joints.is_some() {
        out = out.with_posed_hand(model)?;
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use glam::DVec3;
    use toch_mano::Side;

    fn still(t: usize, model: &HandModel) -> Sequence {
        Sequence {
            hand_global_orient: vec![DVec3::ZERO; t],
            hand_pose: vec![vec![0.0; model.articulated_len()]; t],
            hand_transl: vec![DVec3::ZERO; t],
            hand_betas: vec![],
            side: model.side(),
            obj_global_orient: vec![DVec3::ZERO; t],
            obj_transl: vec![DVec3::ZERO; t],
            fps: 30.0,
            hand_verts: None,
            hand_joints: None,
            contact: None,
            object_name: None,
        }
    }

    fn std(v: impl Iterator<Item = f64>) -> f64 {
        let v: Vec<f64> = v.collect();
        (v.iter().map(|x| x * x).sum::<f64>() / v.len() as f64).sqrt()
    }

    #[test]
    fn protocols_hit_their_sigmas_and_touch_only_their_parameters() {
        let model = HandModel::builtin(Side::Right).unwrap();
        let seq = still(4000, &model);
        let t = perturb(&seq, &model, &PerturbConfig::protocol(Protocol::T, None), 1).unwrap();
        let st = std(t.hand_transl.iter().flat_map(|v| v.to_array()));
        assert!((st - 0.01).abs() < 0.0005, "{st}");
        assert!(t.hand_pose.iter().flatten().all(|&p| p == 0.0));
        let r = perturb(
            &seq,
            &model,
            &PerturbConfig::protocol(Protocol::R, Some(0.5)),
            1,
        )
        .unwrap();
        let sp = std(r.hand_pose.iter().flatten().copied());
        let want = equivalent_axis_angle_sigma(0.5, 24, 45);
        assert!((sp - want).abs() < 0.01 * want + 0.003, "{sp} vs {want}");
        assert!(r.hand_transl.iter().all(|v| *v == DVec3::ZERO));
        let b = perturb(&seq, &model, &PerturbConfig::protocol(Protocol::B, None), 1).unwrap();
        let so = std(b.hand_global_orient.iter().flat_map(|v| v.to_array()));
        assert!((so - 0.05).abs() < 0.003, "{so}");
    }

    #[test]
    fn protocol_names_parse_with_their_drifting_forms() {
        let b = PerturbConfig::protocol(Protocol::B, None);
        assert_eq!(PerturbConfig::parse_protocol("b"), Some(b));
        let bc = PerturbConfig::parse_protocol("Bc").unwrap();
        assert_eq!(bc.transl_sigma_m, b.transl_sigma_m);
        let NoiseMode::Correlated {
            correlation_s,
            jitter_fraction,
        } = bc.mode
        else {
            panic!("{bc:?}")
        };
        // ρ = 0.9 per frame at 30 fps.
        assert!(((-1.0 / (30.0 * correlation_s)).exp() - 0.9).abs() < 1e-6);
        assert_eq!(jitter_fraction, 0.0);
        for bad in ["", "c", "X", "Bcc", "BB"] {
            assert_eq!(PerturbConfig::parse_protocol(bad), None, "{bad}");
        }
    }

    #[test]
    fn correlated_noise_keeps_its_sigma_but_varies_slowly() {
        let model = HandModel::builtin(Side::Right).unwrap();
        let seq = still(6000, &model);
        let mut cfg = PerturbConfig::protocol(Protocol::T, None);
        let iid = perturb(&seq, &model, &cfg, 3).unwrap();
        cfg.mode = NoiseMode::Correlated {
            correlation_s: 0.5,
            jitter_fraction: 0.2,
        };
        let cor = perturb(&seq, &model, &cfg, 3).unwrap();
        let s = std(cor.hand_transl.iter().map(|v| v.x));
        assert!((s - 0.01).abs() < 0.0015, "{s}");
        let step = |q: &Sequence| std(q.hand_transl.windows(2).map(|w| w[1].x - w[0].x));
        assert!(
            step(&cor) < 0.6 * step(&iid),
            "{} {}",
            step(&cor),
            step(&iid)
        );
    }

    #[test]
    fn same_seed_same_noise_new_seed_new_noise() {
        let model = HandModel::builtin(Side::Left).unwrap();
        let seq = still(10, &model);
        let cfg = PerturbConfig::protocol(Protocol::B, None);
        let a = perturb(&seq, &model, &cfg, 9).unwrap();
        assert_eq!(
            a.hand_pose,
            perturb(&seq, &model, &cfg, 9).unwrap().hand_pose
        );
        assert_ne!(
            a.hand_pose,
            perturb(&seq, &model, &cfg, 10).unwrap().hand_pose
        );
        let bad = PerturbConfig {
            transl_sigma_m: f64::NAN,
            ..cfg
        };
        assert!(perturb(&seq, &model, &bad, 1).is_err());
    }

    #[test]
    fn a_real_pca_basis_is_used_as_such() {
        // A MANO-layout model with a random orthonormal basis: pose noise lies in the span
        // of the first 24 components.
        let mut parts = HandModel::builtin(Side::Right).unwrap().parts().clone();
        let n = 45;
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let mut basis: Vec<Vec<f64>> = Vec::new();
        while basis.len() < n {
            let mut v: Vec<f64> = (0..n).map(|_| StandardNormal.sample(&mut rng)).collect();
            for b in &basis {
                let d: f64 = v.iter().zip(b).map(|(x, y)| x * y).sum();
                v.iter_mut().zip(b).for_each(|(x, y)| *x -= d * y);
            }
            let l = v.iter().map(|x| x * x).sum::<f64>().sqrt();
            basis.push(v.into_iter().map(|x| x / l).collect());
        }
        parts.pca_components = basis.iter().flatten().copied().collect();
        let model = HandModel::new(parts).unwrap();
        assert!(has_pose_pca(&model));
        let seq = still(50, &model);
        let out = perturb(&seq, &model, &PerturbConfig::protocol(Protocol::R, None), 2).unwrap();
        for p in &out.hand_pose {
            // No energy on components 24..45.
            for b in &basis[24..] {
                let d: f64 = p.iter().zip(b).map(|(x, y)| x * y).sum();
                assert!(d.abs() < 1e-9);
            }
        }
    }
}
