//! Axis-angle rotations with exact, smooth behaviour at zero and near π.

use glam::{DMat3, DVec3};

/// `[v]×`, the cross-product matrix.
pub fn skew(v: DVec3) -> DMat3 {
    DMat3::from_cols(
        DVec3::new(0.0, v.z, -v.y),
        DVec3::new(-v.z, 0.0, v.x),
        DVec3::new(v.y, -v.x, 0.0),
    )
}

/// (sin φ / φ, (1 − cos φ) / φ², (φ − sin φ) / φ³) for φ = |θ|, by Taylor series near 0
/// so that every coefficient is accurate to f64 rounding and smooth through θ = 0.
fn coefficients(theta: DVec3) -> (f64, f64, f64) {
    let t2 = theta.length_squared();
    if t2 < 1e-6 {
        // Series to the t2² terms: truncation error < 1e-6³/5040 relative.
        let a = 1.0 - t2 / 6.0 + t2 * t2 / 120.0;
        let b = 0.5 - t2 / 24.0 + t2 * t2 / 720.0;
        let c = 1.0 / 6.0 - t2 / 120.0 + t2 * t2 / 5040.0;
        (a, b, c)
    } else {
        let t = t2.sqrt();
        let (s, co) = t.sin_cos();
        (s / t, (1.0 - co) / t2, (t - s) / (t2 * t))
    }
}

/// Rodrigues' formula: `R = I + a [θ]× + b [θ]×²`.
pub fn rodrigues(theta: DVec3) -> DMat3 {
    let (a, b, _) = coefficients(theta);
    let k = skew(theta);
    DMat3::IDENTITY + k * a + (k * k) * b
}

/// The left Jacobian of SO(3): `d exp([θ + δ]×) = [J_l(θ) δ]× exp([θ]×)` to first order.
/// `J_l = I + b [θ]× + c [θ]×²`.
pub fn left_jacobian(theta: DVec3) -> DMat3 {
    let (_, b, c) = coefficients(theta);
    let k = skew(theta);
    DMat3::IDENTITY + k * b + (k * k) * c
}

/// The axis-angle vector of a rotation matrix (the inverse of [`rodrigues`]), robust near
/// 0 and π (through the unit quaternion, with the angle kept in [0, π]).
pub fn rotation_vector(r: DMat3) -> DVec3 {
    let q = glam::DQuat::from_mat3(&r).normalize();
    let q = if q.w < 0.0 { -q } else { q };
    let v = DVec3::new(q.x, q.y, q.z);
    let s = v.length();
    if s < 1e-12 {
        return v * 2.0;
    }
    v * (2.0 * s.atan2(q.w) / s)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rotation_vector_inverts_rodrigues_near_zero_and_pi() {
        for theta in [
            DVec3::ZERO,
            DVec3::new(1e-9, 0.0, -1e-9),
            DVec3::new(0.3, -0.2, 0.9),
            DVec3::new(0.0, std::f64::consts::PI - 1e-6, 0.0),
        ] {
            let back = rotation_vector(rodrigues(theta));
            assert!((back - theta).length() < 1e-8, "{theta:?} -> {back:?}");
        }
    }

    #[test]
    fn rotations_are_orthonormal_and_exact_at_zero() {
        assert_eq!(rodrigues(DVec3::ZERO), DMat3::IDENTITY);
        for theta in [
            DVec3::new(1e-9, -2e-9, 0.0),
            DVec3::new(0.3, -0.2, 0.9),
            DVec3::new(0.0, 0.0, std::f64::consts::PI - 1e-7),
        ] {
            let r = rodrigues(theta);
            let err = (r.transpose() * r - DMat3::IDENTITY).to_cols_array();
            assert!(err.iter().all(|e| e.abs() < 1e-14), "{theta:?}");
            assert!((r.determinant() - 1.0).abs() < 1e-14);
            // R θ = θ (the axis is fixed)
            assert!((r * theta - theta).length() < 1e-14);
        }
        // Across the series/closed-form switch the formulas agree.
        let t = DVec3::new(0.0, 0.0, 1e-3);
        let below = rodrigues(t * 0.999_999);
        let above = rodrigues(t * 1.000_001);
        assert!((below.x_axis - above.x_axis).length() < 1e-8);
    }

    #[test]
    fn left_jacobian_matches_finite_differences() {
        for theta in [
            DVec3::new(0.3, -0.2, 0.9),
            DVec3::new(1e-8, 0.0, 0.0),
            DVec3::new(3.1, 0.05, -0.02),
        ] {
            let r = rodrigues(theta);
            let jl = left_jacobian(theta);
            for a in 0..3 {
                let mut e = DVec3::ZERO;
                e[a] = 1.0;
                let h = 1e-6;
                let d = (rodrigues(theta + e * h) - rodrigues(theta - e * h)) * (0.5 / h);
                let analytic = skew(jl * e) * r;
                let diff = (d - analytic).to_cols_array();
                assert!(
                    diff.iter().all(|x| x.abs() < 1e-8),
                    "{theta:?} axis {a}: {diff:?}"
                );
            }
        }
    }
}
