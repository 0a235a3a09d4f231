//! `cargo xtask fuzz`: writes seed corpora from the committed fixtures and runs every
//! cargo-fuzz target in `fuzz/` for a fixed time (docs/FUZZING.md).

use std::path::{Path, PathBuf};
use std::process::Command;

use anyhow::{Context, Result, bail};
use glam::{DVec3, Vec3};
use toch_field::{FieldComputer, FieldConfig, FieldShard, ObjectPoints, Sequence, SparseField};
use toch_formats::{Array, Npz};
use toch_geom::Mesh;
use toch_geom::io::{PlyEncoding, write_obj, write_ply};
use toch_mano::{HandModel, Side};

/// Every target in `fuzz/fuzz_targets/`, in the order they run.
pub const TARGETS: &[&str] = &[
    "pickle", "npy", "npz", "ply", "stl", "obj", "sequence", "mano", "grab",
];

/// Writes the seeds, then runs each of `targets` (all when empty) for `seconds`.
pub fn run(targets: &[String], seconds: u64, seeds_only: bool) -> Result<()> {
    let chosen: Vec<&str> = if targets.is_empty() {
        TARGETS.to_vec()
    } else {
        for t in targets {
            if !TARGETS.contains(&t.as_str()) {
                bail!("unknown fuzz target `{t}` (have: {})", TARGETS.join(", "));
            }
        }
        targets.iter().map(String::as_str).collect()
    };
    let seeds = Path::new("fuzz/seeds");
    write_seeds(seeds)?;
    if seeds_only {
        return Ok(());
    }
    for t in chosen {
        let corpus = Path::new("fuzz/corpus").join(t);
        std::fs::create_dir_all(&corpus)?;
        let mut dirs = vec![corpus, seeds.join(t)];
        let regressions = Path::new("fixtures/fuzz").join(t);
        if regressions.is_dir() {
            dirs.push(regressions);
        }
        eprintln!("\n==> fuzzing `{t}` for {seconds} s");
        let status = Command::new("cargo")
            .args(["+nightly", "fuzz", "run", "-O", t])
            .args(&dirs)
            .args([
                "--",
                &format!("-max_total_time={seconds}"),
                // A reader must not allocate far beyond its input, nor take a second.
                "-rss_limit_mb=2048",
                "-malloc_limit_mb=512",
                "-timeout=10",
                "-max_len=4194304",
            ])
            .current_dir("fuzz")
            .status()
            .context("cannot run `cargo +nightly fuzz` (install cargo-fuzz)")?;
        if !status.success() {
            bail!("fuzz target `{t}` found a failure: see fuzz/artifacts/{t}/");
        }
    }
    Ok(())
}

fn copy_matching(from: &Path, to: &Path, ext: &str) -> Result<()> {
    for e in std::fs::read_dir(from).with_context(|| from.display().to_string())? {
        let p = e?.path();
        if p.extension().is_some_and(|x| x == ext) {
            std::fs::copy(&p, to.join(p.file_name().unwrap_or_default()))?;
        }
    }
    Ok(())
}

fn tetrahedron() -> Result<Mesh> {
    Ok(Mesh::new(
        vec![
            Vec3::ZERO,
            Vec3::new(0.05, 0.0, 0.0),
            Vec3::new(0.0, 0.05, 0.0),
            Vec3::new(0.0, 0.0, 0.05),
        ],
        vec![[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]],
    )?)
}

fn stl_binary(mesh: &Mesh) -> Vec<u8> {
    let mut b = vec![0u8; 80];
    b.extend_from_slice(&(mesh.num_faces() as u32).to_le_bytes());
    for f in 0..mesh.num_faces() {
        let n = mesh.face_normal(f).unwrap_or(Vec3::Z);
        for v in std::iter::once(n).chain(mesh.triangle(f)) {
            for c in v.to_array() {
                b.extend_from_slice(&c.to_le_bytes());
            }
        }
        b.extend_from_slice(&[0, 0]);
    }
    b
}

fn stl_ascii(mesh: &Mesh) -> String {
    let mut s = String::from("solid seed\n");
    for f in 0..mesh.num_faces() {
        let n = mesh.face_normal(f).unwrap_or(Vec3::Z);
        s += &format!("facet normal {} {} {}\n outer loop\n", n.x, n.y, n.z);
        for v in mesh.triangle(f) {
            s += &format!("  vertex {} {} {}\n", v.x, v.y, v.z);
        }
        s += " endloop\nendfacet\n";
    }
    s + "endsolid seed\n"
}

/// A four-frame sequence of the built-in hand near the GRAB fixture's cube, its field on
/// 48 object points and the dataset shard holding both.
fn small_sequence_files(dir: &Path) -> Result<()> {
    let model = HandModel::builtin(Side::Right)?;
    let cube = toch_geom::read_mesh(
        "fixtures/golden/data/GRAB/tools/object_meshes/contact_meshes/cube.ply",
    )?;
    let cube = toch_geom::clean(&cube).map(|(m, _)| m).unwrap_or(cube);
    let frames = 4;
    let pose_len = 3 * (model.num_joints() - 1);
    let seq = Sequence {
        hand_global_orient: (0..frames)
            .map(|t| DVec3::new(0.1 * t as f64, 0.2, 0.0))
            .collect(),
        hand_pose: (0..frames)
            .map(|t| vec![0.05 * t as f64; pose_len])
            .collect(),
        hand_transl: (0..frames)
            .map(|t| DVec3::new(0.0, 0.01 * t as f64, 0.06))
            .collect(),
        hand_betas: vec![0.0; model.num_betas()],
        side: Side::Right,
        obj_global_orient: vec![DVec3::ZERO; frames],
        obj_transl: vec![DVec3::ZERO; frames],
        fps: 30.0,
        hand_verts: None,
        hand_joints: None,
        contact: Some(Array::from_u8(&[frames, 2], &[0, 1, 1, 0, 0, 0, 1, 1])?),
        object_name: Some("cube".into()),
    };
    seq.write(dir.join("sequence.npz"))?;
    let points = ObjectPoints::sample(&cube, 48, 7)?;
    let fc = FieldComputer::new(&cube, &points, &model, FieldConfig::default())?;
    let field = fc.compute(&seq.hand_vertices_object_frame(&model)?)?;
    field.write(dir.join("field.npz"))?;
    let sparse = SparseField::from_field(&field);
    FieldShard {
        object: "cube".into(),
        sequence: "sequence.npz".into(),
        first_frame: 0,
        mirrored: false,
        clean: sparse.clone(),
        noisy: vec![sparse],
        windows: vec![0],
        window: frames,
    }
    .write(dir.join("shard.npz"))?;
    Ok(())
}

fn write_seeds(root: &Path) -> Result<()> {
    let dir = |t: &str| -> Result<PathBuf> {
        let d = root.join(t);
        std::fs::create_dir_all(&d)?;
        Ok(d)
    };
    let formats = Path::new("fixtures/golden/formats");
    copy_matching(formats, &dir("pickle")?, "pkl")?;
    let npy = dir("npy")?;
    copy_matching(formats, &npy, "npy")?;
    let arrays = [
        (
            "f4",
            Array::from_f32(&[2, 3], &[1.0, 2.0, 3.0, 4.0, 5.0, 6.0])?,
        ),
        ("f8", Array::from_f64(&[3], &[0.5, -1.0, 1e300])?),
        ("i8", Array::from_i64(&[2, 2], &[1, -2, 3, i64::MAX])?),
        ("i4", Array::from_i32(&[1], &[7])?),
        ("u1", Array::from_u8(&[0], &[])?),
        ("text", Array::from_text("hand")),
    ];
    let mut z = Npz::new();
    for (name, a) in &arrays {
        std::fs::write(npy.join(format!("{name}.npy")), toch_formats::write_npy(a))?;
        z.insert(*name, a.clone());
    }
    std::fs::write(dir("npz")?.join("arrays.npz"), z.to_bytes()?)?;

    let tet = tetrahedron()?;
    let ply = dir("ply")?;
    for (name, enc) in [
        ("ascii", PlyEncoding::Ascii),
        ("binary_le", PlyEncoding::BinaryLittleEndian),
    ] {
        write_ply(
            ply.join(format!("tet_{name}.ply")),
            &tet,
            enc,
            &["seed".to_string()],
        )?;
    }
    std::fs::copy(
        "fixtures/golden/data/GRAB/tools/object_meshes/contact_meshes/cube.ply",
        ply.join("cube.ply"),
    )?;
    let stl = dir("stl")?;
    std::fs::write(stl.join("tet_binary.stl"), stl_binary(&tet))?;
    std::fs::write(stl.join("tet_ascii.stl"), stl_ascii(&tet))?;
    let obj = dir("obj")?;
    write_obj(obj.join("tet.obj"), &tet)?;
    std::fs::write(
        obj.join("quads.obj"),
        "# quads, texture/normal indices, negative indices\nv 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\n\
         v 0 0 1\nvt 0 0\nvn 0 0 1\nf 1/1/1 2/1/1 3/1/1 4/1/1\nf -1 -2 -3\ng part\no obj\ns off\n",
    )?;
    small_sequence_files(&dir("sequence")?)?;
    let mano = dir("mano")?;
    std::fs::copy(
        "fixtures/hand/builtin_right.npz",
        mano.join("builtin_right.npz"),
    )?;
    std::fs::copy(
        "fixtures/golden/mano/mano_py3.pkl",
        mano.join("mano_py3.pkl"),
    )?;
    let grab = dir("grab")?;
    std::fs::copy(
        "fixtures/golden/data/GRAB/grab/s2/cube_pass_1.npz",
        grab.join("cube_pass_1.npz"),
    )?;
    eprintln!("seed corpora written to {}", root.display());
    Ok(())
}

/// The fuzz harnesses themselves, compiled into the workspace's tests so that every
/// committed input (the regression files in `fixtures/fuzz/<target>/`, one per failure
/// fuzzing found, and the fixtures the seeds come from) is replayed by `cargo xtask ci`.
#[cfg(test)]
#[path = "../../fuzz/src/lib.rs"]
mod harness;

#[cfg(test)]
mod tests {
    use super::*;

    fn harness_for(target: &str) -> fn(&[u8]) {
        match target {
            "pickle" => harness::pickle,
            "npy" => harness::npy,
            "npz" => harness::npz,
            "ply" => harness::ply,
            "stl" => harness::stl,
            "obj" => harness::obj,
            "sequence" => harness::sequence,
            "mano" => harness::mano,
            "grab" => harness::grab,
            other => panic!("no harness for `{other}`"),
        }
    }

    fn root() -> PathBuf {
        Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
    }

    #[test]
    fn every_target_has_a_harness_and_a_fuzz_target() {
        for t in TARGETS {
            let _ = harness_for(t);
            let file = root().join(format!("fuzz/fuzz_targets/{t}.rs"));
            let text = std::fs::read_to_string(&file).unwrap();
            assert!(
                text.contains(&format!("toch_fuzz::{t}(")),
                "{}",
                file.display()
            );
        }
    }

    /// Each regression input once made a harness panic, hang or over-allocate.
    #[test]
    fn fuzz_regressions_do_not_panic() {
        let mut n = 0;
        for t in TARGETS {
            let dir = root().join("fixtures/fuzz").join(t);
            let Ok(entries) = std::fs::read_dir(&dir) else {
                continue;
            };
            for e in entries {
                let p = e.unwrap().path();
                let bytes = std::fs::read(&p).unwrap();
                eprintln!("replaying {}", p.display());
                harness_for(t)(&bytes);
                n += 1;
            }
        }
        assert!(n >= 2, "the committed regressions are missing ({n} found)");
    }

    /// Truncating a valid file at every length is the cheapest hostile input of all.
    #[test]
    fn truncated_seeds_do_not_panic() {
        let tet = tetrahedron().unwrap();
        let cases: Vec<(&str, Vec<u8>)> = vec![
            ("stl", stl_binary(&tet)),
            ("stl", stl_ascii(&tet).into_bytes()),
            (
                "pickle",
                std::fs::read(root().join("fixtures/golden/formats/array_i8_3d_p2.pkl")).unwrap(),
            ),
            (
                "npy",
                toch_formats::write_npy(&Array::from_f64(&[2, 2], &[1.0, 2.0, 3.0, 4.0]).unwrap()),
            ),
            (
                "ply",
                std::fs::read(
                    root().join(
                        "fixtures/golden/data/GRAB/tools/object_meshes/contact_meshes/cube.ply",
                    ),
                )
                .unwrap(),
            ),
        ];
        for (t, bytes) in cases {
            for len in 0..bytes.len() {
                harness_for(t)(&bytes[..len]);
            }
        }
    }
}
