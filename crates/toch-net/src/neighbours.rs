//! The input field of each object point's nearest neighbours: what a residual decoder
//! with [`crate::NetConfig::neighbours`] reads beside the field at its own point.
//!
//! Where the tracked hand's field has no correspondence at a point but the truth has one
//! (the rim of a contact the smoothed hand nearly makes), the neighbours' correspondences
//! are a far better start for y and d than anything a per-frame latent can regenerate:
//! y varies smoothly over a contact patch.

use glam::Vec3;
use rayon::prelude::*;

/// The `k` nearest other points of every point of a point set, by Euclidean distance
/// (ties by index, so the table is the same whatever the thread count). Ranks do not
/// change under a similarity transform: the table of the normalised, rotated or mirrored
/// points is the table of the points.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct NeighbourTable {
    k: usize,
    idx: Vec<u32>,
}

impl NeighbourTable {
    /// The table of `points`, with `k` neighbours each (fewer when there are fewer other
    /// points). Brute force: O(n²), about 20 ms for 2,000 points.
    pub fn new(points: &[Vec3], k: usize) -> NeighbourTable {
        let n = points.len();
        let k = k.min(n.saturating_sub(1));
        let idx = points
            .par_iter()
            .enumerate()
            .flat_map_iter(|(i, p)| {
                let mut d: Vec<(f32, u32)> = points
                    .iter()
                    .enumerate()
                    .filter(|&(j, _)| j != i)
                    .map(|(j, q)| ((*q - *p).length_squared(), j as u32))
                    .collect();
                let by = |a: &(f32, u32), b: &(f32, u32)| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1));
                if k < d.len() {
                    d.select_nth_unstable_by(k, by);
                    d.truncate(k);
                }
                d.sort_unstable_by(by);
                d.into_iter().map(|(_, j)| j)
            })
            .collect();
        NeighbourTable { k, idx }
    }

    /// Neighbours per point.
    pub fn k(&self) -> usize {
        self.k
    }

    /// Number of points.
    pub fn len(&self) -> usize {
        self.idx.len().checked_div(self.k).unwrap_or(0)
    }

    /// True when the table has no entries.
    pub fn is_empty(&self) -> bool {
        self.idx.is_empty()
    }

    /// The neighbours of point `i`, nearest first.
    pub fn of(&self, i: usize) -> &[u32] {
        &self.idx[i * self.k..(i + 1) * self.k]
    }
}

/// The neighbours' field at a point, as the decoder reads it: the fraction of `nb` with
/// a correspondence, then their mean y (canonical) and mean d (metres); zeros where none
/// has one. `c`, `y`, `d` are one frame's field at every point.
pub fn neighbour_field(nb: &[u32], c: &[bool], y: &[Vec3], d: &[f32]) -> [f32; 5] {
    let (mut count, mut ys, mut ds) = (0usize, Vec3::ZERO, 0.0f32);
    for &j in nb {
        let j = j as usize;
        if c[j] {
            count += 1;
            ys += y[j];
            ds += d[j];
        }
    }
    if count == 0 {
        return [0.0; 5];
    }
    let m = count as f32;
    let ym = ys / m;
    [m / nb.len() as f32, ym.x, ym.y, ym.z, ds / m]
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn neighbours_are_the_nearest_others_nearest_first() {
        let p: Vec<Vec3> = [0.0f32, 1.0, 3.0, 6.0, 10.0]
            .iter()
            .map(|&x| Vec3::new(x, 0.0, 0.0))
            .collect();
        let t = NeighbourTable::new(&p, 2);
        assert_eq!(t.len(), 5);
        assert_eq!(t.of(0), &[1, 2]);
        assert_eq!(t.of(2), &[1, 0]); // 2 from 1 and 3 from 0 and 3: ties by index
        assert_eq!(t.of(4), &[3, 2]);
        // Ranks survive a similarity transform.
        let r = glam::Mat3::from_axis_angle(Vec3::new(1.0, 2.0, 3.0).normalize(), 0.7);
        let q: Vec<Vec3> = p.iter().map(|x| r * (*x * 0.3) + Vec3::ONE).collect();
        assert_eq!(NeighbourTable::new(&q, 2), t);
        // More neighbours than other points: all of them.
        assert_eq!(NeighbourTable::new(&p[..2], 5).of(1), &[0]);
    }

    #[test]
    fn the_neighbour_field_averages_only_the_correspondences() {
        let c = [true, false, true, false];
        let y = [Vec3::X, Vec3::Y * 9.0, Vec3::Z, Vec3::ONE];
        let d = [0.002, 0.5, -0.004, 0.5];
        let f = neighbour_field(&[0, 1, 2, 3], &c, &y, &d);
        assert_eq!(f, [0.5, 0.5, 0.0, 0.5, -0.001]);
        assert_eq!(neighbour_field(&[1, 3], &c, &y, &d), [0.0; 5]);
    }
}
