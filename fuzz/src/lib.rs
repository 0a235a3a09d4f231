//! One harness per reader of untrusted input. Each takes arbitrary bytes and must return
//! without panicking, hanging or allocating more than the input justifies; an `Err` is the
//! expected answer to almost every input. The fuzz targets in `fuzz_targets/` call these,
//! and `cargo xtask fuzz` runs them (docs/FUZZING.md).

use std::path::Path;

use toch_formats::{AllowList, Npz};

/// The decompressed bytes an archive may yield in a harness: far below libFuzzer's
/// `-malloc_limit_mb=512`, so an archive that inflates beyond it must be refused by the
/// cap, not by the fuzzer's allocator (the readers' cap is the same code with a larger
/// limit).
const MAX_NPZ_BYTES: u64 = 128 << 20;

fn archive(data: &[u8]) -> Option<Npz> {
    Npz::from_bytes_with(data, None, MAX_NPZ_BYTES).ok()
}

/// The pickle VM with the numpy allow-list, then the numpy-array decoder on its result.
pub fn pickle(data: &[u8]) {
    if let Ok(v) = toch_formats::read_pickle(data, &AllowList::numpy()) {
        if let Ok(a) = toch_formats::array_of(&v) {
            let _ = a.to_f64();
        }
        let _ = v.keys();
    }
}

/// A single `.npy` array and its conversions.
pub fn npy(data: &[u8]) {
    if let Ok(a) = toch_formats::read_npy(data) {
        let _ = a.to_f64();
        let _ = a.to_i64();
        let _ = a.to_text();
    }
}

/// A zip of `.npy` arrays and the conversion of each.
pub fn npz(data: &[u8]) {
    if let Some(z) = archive(data) {
        for name in z.names() {
            if let Some(a) = z.get(name) {
                let _ = a.to_f64();
            }
        }
        let _ = z.to_bytes();
    }
}

/// After a mesh parses: the checks every command runs on a user's object.
fn mesh_checks(mesh: toch_geom::Mesh) {
    let _ = toch_geom::MeshReport::of(&mesh);
    let _ = mesh.signed_volume();
    if mesh.num_faces() <= 4096 {
        let _ = toch_geom::clean(&mesh);
    }
}

/// PLY, ASCII or binary.
pub fn ply(data: &[u8]) {
    if let Ok(m) = toch_geom::io::read_ply_bytes(data, Path::new("fuzz.ply")) {
        mesh_checks(m);
    }
}

/// STL, ASCII or binary.
pub fn stl(data: &[u8]) {
    if let Ok(m) = toch_geom::io::read_stl_bytes(data, Path::new("fuzz.stl")) {
        mesh_checks(m);
    }
}

/// Wavefront OBJ.
pub fn obj(data: &[u8]) {
    if let Ok(m) = toch_geom::io::read_obj_bytes(data, Path::new("fuzz.obj")) {
        mesh_checks(m);
    }
}

/// The sequence, field and dataset-shard loaders (all `.npz`).
pub fn sequence(data: &[u8]) {
    if let Some(z) = archive(data) {
        if let Ok(s) = toch_field::Sequence::from_npz(&z, "fuzz.npz") {
            let _ = s.validate(None);
        }
        if let Ok(f) = toch_field::TochField::from_npz(&z, "fuzz.npz") {
            for t in 0..f.num_frames().min(64) {
                let _ = f.targets(t);
            }
        }
        let _ = toch_field::FieldShard::from_npz(&z, "fuzz.npz");
    }
}

/// A hand model from the official pickle layout or from `.npz`.
pub fn mano(data: &[u8]) {
    let opts = toch_mano::LoadOptions::default();
    let _ = toch_mano::HandModel::from_pickle_bytes(data, "fuzz.pkl", None, opts);
    if let Some(z) = archive(data) {
        let _ = toch_mano::HandModel::from_npz(&z, "fuzz.npz", None, opts);
    }
}

/// A GRAB sequence archive (npz with pickled dictionaries inside).
pub fn grab(data: &[u8]) {
    if let Some(z) = archive(data) {
        let _ = toch_data::grab::grab_sequence_from_npz(&z, "fuzz.npz");
    }
}
