//! `toch-cli inspect MESH [--json] [--raw]`.

use std::path::PathBuf;

use anyhow::{Context, Result};
use toch_geom::{CleanStats, MeshReport, clean, read_mesh};

/// Arguments of `inspect`.
#[derive(clap::Args)]
pub struct Args {
    /// The mesh file (.ply, .stl or .obj).
    pub mesh: PathBuf,
    /// Print one JSON object instead of a table.
    #[arg(long)]
    pub json: bool,
    /// Report the mesh as stored, without cleaning (merging identical vertices, dropping
    /// degenerate and duplicated faces).
    #[arg(long)]
    pub raw: bool,
}

pub fn run(args: &Args) -> Result<()> {
    let mesh = read_mesh(&args.mesh)?;
    let (mesh, stats) = if args.raw {
        (mesh, None)
    } else {
        let (m, s) = clean(&mesh)
            .with_context(|| format!("{}: no face survives cleaning", args.mesh.display()))?;
        (m, Some(s))
    };
    let report = MeshReport::of(&mesh);
    if args.json {
        let mut value = serde_json::to_value(&report)?;
        if let (Some(obj), Some(s)) = (value.as_object_mut(), stats) {
            obj.insert("cleaning".into(), serde_json::to_value(s)?);
        }
        let doc = crate::common::json_document("inspect", &[("mesh", &args.mesh)], value);
        println!("{}", serde_json::to_string(&doc)?);
    } else {
        print_table(&args.mesh, &report, stats);
    }
    Ok(())
}

fn print_table(path: &std::path::Path, r: &MeshReport, stats: Option<CleanStats>) {
    let yes = |b: bool| if b { "yes" } else { "no" };
    let ext = r.extents();
    println!("{}", path.display());
    println!("  vertices          {}", r.vertices);
    println!("  faces             {}", r.faces);
    println!("  edges             {}", r.edges);
    println!("  watertight        {}", yes(r.watertight));
    println!("  winding consistent {}", yes(r.winding_consistent));
    println!("  manifold          {}", yes(r.manifold));
    println!("  boundary loops    {}", r.boundary_loops);
    println!("  components        {}", r.components);
    println!("  euler             {}", r.euler);
    match r.genus {
        Some(g) => println!("  genus             {g}"),
        None => println!("  genus             - (not a closed manifold)"),
    }
    println!(
        "  area              {:.6} m² ({:.2} cm²)",
        r.area_m2,
        r.area_m2 * 1e4
    );
    if r.watertight {
        println!(
            "  volume            {:.9} m³ ({:.2} cm³)",
            r.volume_m3,
            r.volume_m3 * 1e6
        );
    } else {
        println!("  volume            undefined (the mesh is not closed)");
    }
    println!(
        "  bbox min          [{:.5}, {:.5}, {:.5}] m",
        r.bbox_min[0], r.bbox_min[1], r.bbox_min[2]
    );
    println!(
        "  bbox max          [{:.5}, {:.5}, {:.5}] m",
        r.bbox_max[0], r.bbox_max[1], r.bbox_max[2]
    );
    println!(
        "  extents           {:.1} × {:.1} × {:.1} cm",
        ext.x * 100.0,
        ext.y * 100.0,
        ext.z * 100.0
    );
    match stats {
        Some(s) => println!(
            "  cleaning          merged {} vertices, dropped {} degenerate + {} duplicated faces, {} unused vertices",
            s.merged_vertices, s.degenerate_faces, s.duplicate_faces, s.unreferenced_vertices
        ),
        None => println!("  cleaning          none (--raw)"),
    }
}
