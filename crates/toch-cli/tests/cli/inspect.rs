//! `toch-cli inspect` end to end, through the real binary.

use crate::common::{fixture, toch};

#[test]
fn json_report_after_cleaning() {
    let bowl = fixture("024_bowl.ply");
    let out = toch(&["inspect", bowl.to_str().unwrap(), "--json"]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    for key in [
        "vertices",
        "faces",
        "watertight",
        "manifold",
        "boundary_loops",
        "euler",
        "area_m2",
        "volume_m3",
        "bbox_min",
        "bbox_max",
    ] {
        assert!(v.get(key).is_some(), "missing {key}");
    }
    assert_eq!(v["watertight"], true);
    assert_eq!(v["faces"], 16372);
    assert_eq!(v["euler"], 2);
    // trimesh: 33.36 cm³
    let vol = v["volume_m3"].as_f64().unwrap() * 1e6;
    assert!((vol - 33.36).abs() < 0.01, "{vol}");

    let raw = toch(&["inspect", bowl.to_str().unwrap(), "--json", "--raw"]);
    let r: serde_json::Value = serde_json::from_slice(&raw.stdout).unwrap();
    assert_eq!(r["watertight"], false);
    assert_eq!(r["faces"], 16384);
}

#[test]
fn table_output() {
    let out = toch(&["inspect", fixture("013_apple.ply").to_str().unwrap()]);
    assert!(out.status.success());
    let text = String::from_utf8(out.stdout).unwrap();
    assert!(text.contains("watertight        yes"), "{text}");
    assert!(text.contains("volume"), "{text}");
}

#[test]
fn bad_inputs_fail_with_one_line() {
    let dir = tempfile::tempdir().unwrap();
    let truncated = dir.path().join("cut.ply");
    let bytes = std::fs::read(fixture("011_banana.ply")).unwrap();
    std::fs::write(&truncated, &bytes[..bytes.len() / 3]).unwrap();
    let empty = dir.path().join("empty.stl");
    std::fs::write(&empty, b"").unwrap();
    let unknown = dir.path().join("x.fbx");
    std::fs::write(&unknown, b"hello").unwrap();
    for (path, needle) in [
        (truncated, "cut.ply"),
        (empty, "empty.stl"),
        (unknown, "unknown mesh format"),
        (dir.path().join("missing.obj"), "missing.obj"),
    ] {
        let out = toch(&["inspect", path.to_str().unwrap()]);
        assert!(!out.status.success());
        let err = String::from_utf8(out.stderr).unwrap();
        assert_eq!(err.trim_end().lines().count(), 1, "{err}");
        assert!(err.starts_with("error: ") && err.contains(needle), "{err}");
        assert!(!err.contains("panicked"), "{err}");
    }
}
