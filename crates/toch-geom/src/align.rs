//! Best-fit rotations between corresponding point sets (Kabsch).

use glam::{DMat3, DVec3};

/// The rotation `R` minimising Σ |R xᵢ − yᵢ|² for point pairs already centred on a
/// common origin, or `None` when the points do not span enough to fix one (fewer than
/// two independent directions). A reflection is never returned: if the best orthogonal
/// map is improper, its weakest axis is flipped.
pub fn kabsch_rotation(x: &[DVec3], y: &[DVec3]) -> Option<DMat3> {
    // H = Σ x yᵀ; R = argmax tr(R H) is the polar factor of Hᵀ, found by Newton's
    // iteration R ← (R + R⁻ᵀ)/2 (robust, no SVD dependency).
    let mut h = DMat3::ZERO;
    for (p, q) in x.iter().zip(y) {
        h += DMat3::from_cols(*p * q.x, *p * q.y, *p * q.z);
    }
    let mut r = h.transpose();
    if r.determinant().abs() < 1e-18 {
        return None;
    }
    for _ in 0..30 {
        let next = (r + r.inverse().transpose()) * 0.5;
        let done = (next - r).to_cols_array().iter().all(|d| d.abs() < 1e-13);
        r = next;
        if done {
            break;
        }
    }
    if r.determinant() < 0.0 {
        r *= DMat3::from_diagonal(DVec3::new(1.0, 1.0, -1.0));
    }
    Some(r)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn recovers_a_rotation() {
        let r = DMat3::from_euler(glam::EulerRot::XYZ, 0.3, -1.1, 2.0);
        let x = [
            DVec3::new(1.0, 0.2, 0.0),
            DVec3::new(-0.3, 1.0, 0.5),
            DVec3::new(0.1, -0.4, 1.0),
            DVec3::new(-0.8, -0.8, -1.5),
        ];
        let y: Vec<DVec3> = x.iter().map(|p| r * *p).collect();
        let got = kabsch_rotation(&x, &y).unwrap();
        for (a, b) in got.to_cols_array().iter().zip(r.to_cols_array()) {
            assert!((a - b).abs() < 1e-10, "{got:?} vs {r:?}");
        }
        assert!(kabsch_rotation(&[DVec3::X], &[DVec3::Y]).is_none());
    }
}
