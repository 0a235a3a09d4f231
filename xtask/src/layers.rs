//! The crate layering rule, enforced on `cargo metadata`.
//!
//! Keep this table identical to the graph in `docs/ARCHITECTURE.md`.

use std::collections::BTreeSet;

use anyhow::{Context, Result, bail};

/// Each workspace crate and the workspace crates it may depend on (any dependency kind,
/// dev-dependencies included: a test must not reach upwards either). Planned crates are
/// listed so the rule is fixed before they exist.
pub const ALLOWED: &[(&str, &[&str])] = &[
    ("toch-formats", &[]),
    ("toch-geom", &["toch-formats"]),
    ("toch-mano", &["toch-geom", "toch-formats"]),
    ("toch-field", &["toch-geom", "toch-mano", "toch-formats"]),
    (
        "toch-fit",
        &["toch-geom", "toch-mano", "toch-field", "toch-formats"],
    ),
    ("toch-net", &["toch-geom", "toch-field", "toch-formats"]),
    (
        "toch-data",
        &["toch-geom", "toch-mano", "toch-field", "toch-formats"],
    ),
    (
        "toch-eval",
        &["toch-geom", "toch-mano", "toch-field", "toch-formats"],
    ),
    (
        "toch",
        &[
            "toch-geom",
            "toch-formats",
            "toch-mano",
            "toch-field",
            "toch-fit",
            "toch-net",
            "toch-data",
            "toch-eval",
        ],
    ),
    (
        "toch-cli",
        &[
            "toch",
            "toch-geom",
            "toch-formats",
            "toch-mano",
            "toch-field",
            "toch-fit",
            "toch-net",
            "toch-data",
            "toch-eval",
        ],
    ),
    (
        "toch-py",
        &[
            "toch",
            "toch-geom",
            "toch-formats",
            "toch-mano",
            "toch-field",
            "toch-fit",
            "toch-net",
            "toch-eval",
        ],
    ),
];

/// The automation crate may use anything.
const UNRESTRICTED: &[&str] = &["xtask"];

pub fn check() -> Result<()> {
    let meta = cargo_metadata::MetadataCommand::new()
        .no_deps()
        .exec()
        .context("cargo metadata failed")?;
    let members: BTreeSet<String> = meta
        .workspace_packages()
        .iter()
        .map(|p| p.name.to_string())
        .collect();
    let mut problems = Vec::new();
    for pkg in meta.workspace_packages() {
        let name = pkg.name.to_string();
        if UNRESTRICTED.contains(&name.as_str()) {
            continue;
        }
        let Some((_, allowed)) = ALLOWED.iter().find(|(n, _)| *n == name) else {
            problems.push(format!(
                "{name} is not in the layer graph (add it to xtask/src/layers.rs and docs/ARCHITECTURE.md)"
            ));
            continue;
        };
        for dep in &pkg.dependencies {
            if members.contains(&dep.name) && !allowed.contains(&dep.name.as_str()) {
                problems.push(format!(
                    "{name} -> {} ({:?} dependency) is not an allowed edge",
                    dep.name, dep.kind
                ));
            }
        }
    }
    if !problems.is_empty() {
        bail!("layer check failed:\n  {}", problems.join("\n  "));
    }
    eprintln!("check-layers: {} crates, all edges allowed", members.len());
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The table itself must be acyclic and only point downwards (to crates listed earlier).
    #[test]
    fn graph_points_downwards() {
        for (i, (name, deps)) in ALLOWED.iter().enumerate() {
            for d in *deps {
                let j = ALLOWED
                    .iter()
                    .position(|(n, _)| n == d)
                    .unwrap_or_else(|| panic!("{name} allows unknown {d}"));
                assert!(j < i, "{name} -> {d} points upwards");
            }
        }
    }
}
