//! Joint orders.
//!
//! [`HandModel::joints_with_tips`](crate::HandModel::joints_with_tips) returns the J model
//! joints followed by the fingertips (thumb, index, middle, ring, pinky). For MANO
//! (J = 16) that is: 0 wrist; 1–3 index (MCP, PIP, DIP); 4–6 middle; 7–9 pinky; 10–12
//! ring; 13–15 thumb (CMC, MCP, IP); 16 thumb tip; 17 index tip; 18 middle tip; 19 ring
//! tip; 20 pinky tip.

/// Indices into `joints_with_tips` (MANO, J = 16) giving the common 21-joint order
/// (OpenPose / manopth / HO-3D / DexYCB): wrist, thumb CMC, MCP, IP, tip, index MCP,
/// PIP, DIP, tip, middle…, ring…, pinky….
pub const MANO_TO_OPENPOSE21: [usize; 21] = [
    0, 13, 14, 15, 16, 1, 2, 3, 17, 4, 5, 6, 18, 10, 11, 12, 19, 7, 8, 9, 20,
];

/// Reorders `joints_with_tips` output (J + 5 points, J = 16) into the 21-joint order.
pub fn to_openpose21<T: Copy>(joints_with_tips: &[T]) -> Option<[T; 21]> {
    if joints_with_tips.len() != 21 {
        return None;
    }
    Some(MANO_TO_OPENPOSE21.map(|i| joints_with_tips[i]))
}
