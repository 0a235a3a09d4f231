//! Loaders: official MANO pickles (Python 2, chumpy, scipy), Python-3 re-pickles,
//! `.npz` conversions, and this project's own model files (`.npz` with extra keys).

use std::path::Path;

use glam::DVec3;
use toch_formats::{AllowList, Array, Npz, Value, array_of, ndarray_of, read_pickle};

use crate::error::{ManoError, Result};
use crate::model::{HandModel, HandModelParts, Side};

/// Options for loading a model file.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct LoadOptions {
    /// The side, when the file does not say (MANO pickles do not; their file name does).
    pub side: Option<Side>,
    /// Fix the known `MANO_LEFT.pkl` bug (its shape blend shapes are the right hand's):
    /// negate the x component of `shapedirs` on left models. On by default; turn it off
    /// to reproduce code that used the file as shipped.
    pub fix_left_shapedirs: bool,
}

impl Default for LoadOptions {
    fn default() -> Self {
        LoadOptions {
            side: None,
            fix_left_shapedirs: true,
        }
    }
}

/// Fingertip vertices of MANO (manopth's choice for the right hand: thumb 745, index
/// 317, middle 444, ring 556, pinky 673).
pub const MANO_FINGERTIPS: [u32; 5] = [745, 317, 444, 556, 673];

/// The open wrist boundary loop of MANO's topology (as used by TOCH's seal).
pub const MANO_WRIST_RING: [u32; 16] = [
    108, 79, 78, 121, 214, 215, 279, 239, 234, 92, 38, 122, 118, 117, 119, 120,
];

/// The globals an official or re-saved MANO pickle may name.
pub fn mano_allow_list() -> AllowList {
    AllowList::numpy().with([
        ("chumpy.ch", "Ch"),
        ("chumpy.reordering", "Select"),
        ("scipy.sparse.csc", "csc_matrix"),
        ("scipy.sparse._csc", "csc_matrix"),
        ("scipy.sparse._csc", "csc_array"),
        ("scipy.sparse.csr", "csr_matrix"),
        ("scipy.sparse._csr", "csr_matrix"),
    ])
}

/// A dense f64 array with its shape.
struct Dense {
    shape: Vec<usize>,
    data: Vec<f64>,
}

fn dense(a: &Array) -> Result<Dense, String> {
    Ok(Dense {
        shape: a.shape.clone(),
        data: a.to_f64().map_err(|e| e.to_string())?,
    })
}

/// A raw model in MANO key names, before validation.
#[derive(Default)]
struct Raw {
    v_template: Option<Dense>,
    shapedirs: Option<Dense>,
    posedirs: Option<Dense>,
    j_regressor: Option<Vec<(u32, u32, f64)>>,
    j_regressor_shape: Option<(usize, usize)>,
    weights: Option<Dense>,
    kintree: Option<Vec<i64>>,
    faces: Option<Vec<i64>>,
    hands_components: Option<Dense>,
    hands_mean: Option<Dense>,
    joints: Option<Dense>,
    side: Option<Side>,
    name: Option<String>,
    fingertips: Option<Vec<i64>>,
    wrist_ring: Option<Vec<i64>>,
}

impl HandModel {
    /// Loads a model, choosing the reader by extension: `.pkl` (MANO pickles) or `.npz`.
    pub fn load(path: impl AsRef<Path>, opts: LoadOptions) -> Result<HandModel> {
        let path = path.as_ref();
        let ext = path
            .extension()
            .and_then(|e| e.to_str())
            .map(str::to_ascii_lowercase);
        match ext.as_deref() {
            Some("pkl") | Some("pickle") => Self::load_pickle(path, opts),
            Some("npz") => Self::load_npz(path, opts),
            _ => Err(ManoError::InvalidModel {
                path: path.display().to_string(),
                message: "unknown model format (expected .pkl or .npz)".into(),
            }),
        }
    }

    /// Loads an official MANO pickle or a re-saved variant.
    pub fn load_pickle(path: impl AsRef<Path>, opts: LoadOptions) -> Result<HandModel> {
        let path = path.as_ref();
        let bytes = std::fs::read(path).map_err(|e| ManoError::Format {
            path: path.display().to_string(),
            source: toch_formats::FormatError::Io {
                path: path.display().to_string(),
                error: e,
            },
        })?;
        Self::from_pickle_bytes(
            &bytes,
            &path.display().to_string(),
            side_from_name(path),
            opts,
        )
    }

    /// Reads a MANO pickle from memory; `name` is used in messages and as the model name.
    pub fn from_pickle_bytes(
        bytes: &[u8],
        name: &str,
        side_hint: Option<Side>,
        opts: LoadOptions,
    ) -> Result<HandModel> {
        let fmt = |e: toch_formats::FormatError| ManoError::Format {
            path: name.to_string(),
            source: e,
        };
        let invalid = |m: String| ManoError::InvalidModel {
            path: name.to_string(),
            message: m,
        };
        let root = read_pickle(bytes, &mano_allow_list()).map_err(fmt)?;
        if !matches!(root, Value::Dict(_)) {
            return Err(invalid(format!(
                "the pickle holds a {}, not a dict",
                root.kind()
            )));
        }
        let mut raw = Raw::default();
        let field = |key: &str| root.get(key);
        let arr = |key: &str| -> Result<Option<Dense>> {
            match field(key) {
                None => Ok(None),
                Some(v) => chumpy_value(v)
                    .map(Some)
                    .map_err(|e| invalid(format!("`{key}`: {e}"))),
            }
        };
        raw.v_template = arr("v_template")?;
        raw.shapedirs = arr("shapedirs")?;
        raw.posedirs = arr("posedirs")?;
        raw.weights = arr("weights")?;
        raw.hands_components = arr("hands_components")?;
        raw.hands_mean = arr("hands_mean")?;
        raw.joints = arr("J")?;
        raw.kintree = arr("kintree_table")?.map(|d| d.data.iter().map(|x| *x as i64).collect());
        raw.faces = arr("f")?.map(|d| d.data.iter().map(|x| *x as i64).collect());
        if let Some(reg) = field("J_regressor") {
            let (shape, trip) =
                sparse_or_dense(reg).map_err(|e| invalid(format!("`J_regressor`: {e}")))?;
            raw.j_regressor = Some(trip);
            raw.j_regressor_shape = Some(shape);
        }
        if let Some(bs) = field("bs_type").and_then(Value::as_text)
            && bs != "lrotmin"
        {
            return Err(invalid(format!(
                "bs_type {bs:?} is not supported (only lrotmin)"
            )));
        }
        // This project's extra keys, as in `.npz` models (a MANO-layout model that is not
        // MANO-sized names its fingertips; official MANO has none of these keys).
        let ints = |key: &str| -> Result<Option<Vec<i64>>> {
            Ok(arr(key)?.map(|d| d.data.iter().map(|x| *x as i64).collect()))
        };
        raw.fingertips = ints("fingertips")?;
        raw.wrist_ring = ints("wrist_ring")?;
        raw.side = side_hint;
        raw.name = Some(
            field("name")
                .and_then(Value::as_text)
                .unwrap_or_else(|| name.to_string()),
        );
        build(raw, name, opts)
    }

    /// Loads an `.npz` model: MANO key names (dense `J_regressor`), optionally with this
    /// project's extra keys `side`, `name`, `fingertips`, `wrist_ring`.
    pub fn load_npz(path: impl AsRef<Path>, opts: LoadOptions) -> Result<HandModel> {
        let path = path.as_ref();
        let name = path.display().to_string();
        let npz = Npz::read(path).map_err(|e| ManoError::Format {
            path: name.clone(),
            source: e,
        })?;
        Self::from_npz(&npz, &name, side_from_name(path), opts)
    }

    /// Reads a model from an in-memory `.npz` archive.
    pub fn from_npz(
        npz: &Npz,
        name: &str,
        side_hint: Option<Side>,
        opts: LoadOptions,
    ) -> Result<HandModel> {
        let invalid = |m: String| ManoError::InvalidModel {
            path: name.to_string(),
            message: m,
        };
        let arr = |key: &str| -> Result<Option<Dense>> {
            match npz.get(key) {
                None => Ok(None),
                Some(a) => dense(a)
                    .map(Some)
                    .map_err(|e| invalid(format!("`{key}`: {e}"))),
            }
        };
        let ints = |key: &str| -> Result<Option<Vec<i64>>> {
            match npz.get(key) {
                None => Ok(None),
                Some(a) => a
                    .to_i64()
                    .map(Some)
                    .map_err(|e| invalid(format!("`{key}`: {e}"))),
            }
        };
        let text = |key: &str| npz.get(key).and_then(|a| a.to_text().ok());
        let mut raw = Raw {
            v_template: arr("v_template")?,
            shapedirs: arr("shapedirs")?,
            posedirs: arr("posedirs")?,
            weights: arr("weights")?,
            hands_components: arr("hands_components")?,
            hands_mean: arr("hands_mean")?,
            joints: arr("J")?,
            kintree: ints("kintree_table")?,
            faces: ints("f")?,
            fingertips: ints("fingertips")?,
            wrist_ring: ints("wrist_ring")?,
            ..Raw::default()
        };
        if let Some(reg) = arr("J_regressor")? {
            if reg.shape.len() != 2 {
                return Err(invalid(format!("`J_regressor` has shape {:?}", reg.shape)));
            }
            let (r, c) = (reg.shape[0], reg.shape[1]);
            raw.j_regressor_shape = Some((r, c));
            raw.j_regressor = Some(
                (0..r * c)
                    .filter(|k| reg.data[*k] != 0.0)
                    .map(|k| ((k / c) as u32, (k % c) as u32, reg.data[k]))
                    .collect(),
            );
        }
        raw.side = match text("side") {
            Some(s) => Some(Side::parse(&s).ok_or_else(|| invalid(format!("unknown side {s:?}")))?),
            None => side_hint,
        };
        raw.name = Some(text("name").unwrap_or_else(|| name.to_string()));
        build(raw, name, opts)
    }
}

fn side_from_name(path: &Path) -> Option<Side> {
    let n = path.file_name()?.to_str()?.to_ascii_uppercase();
    if n.contains("LEFT") {
        Some(Side::Left)
    } else if n.contains("RIGHT") {
        Some(Side::Right)
    } else {
        None
    }
}

/// The value of a MANO field: an ndarray, a chumpy `Ch` (its `x`), or a chumpy `Select`
/// (`flatten(a)[idxs]` reshaped to `preferred_shape`).
fn chumpy_value(v: &Value) -> Result<Dense, String> {
    if let Value::Build { obj, state } = v
        && let Value::Object { class, .. } = obj.as_ref()
    {
        match class.as_global() {
            Some(("chumpy.ch", "Ch")) => {
                let x = state.get("x").ok_or("chumpy Ch without `x`")?;
                return chumpy_value(x);
            }
            Some(("chumpy.reordering", "Select")) => {
                let a = chumpy_value(state.get("a").ok_or("chumpy Select without `a`")?)?;
                let idxs = array_of(state.get("idxs").ok_or("chumpy Select without `idxs`")?)
                    .and_then(|i| i.to_i64())
                    .map_err(|e| format!("Select.idxs: {e}"))?;
                let shape: Vec<usize> = state
                    .get("preferred_shape")
                    .and_then(Value::as_seq)
                    .ok_or("chumpy Select without `preferred_shape`")?
                    .iter()
                    .map(|d| {
                        d.as_int()
                            .and_then(|i| usize::try_from(i).ok())
                            .ok_or("bad preferred_shape")
                    })
                    .collect::<Result<_, _>>()?;
                let n: usize = shape.iter().product();
                if n != idxs.len() {
                    return Err(format!(
                        "Select: preferred_shape {shape:?} holds {n} values, idxs has {}",
                        idxs.len()
                    ));
                }
                let data = idxs
                    .iter()
                    .map(|&i| {
                        usize::try_from(i)
                            .ok()
                            .and_then(|i| a.data.get(i).copied())
                            .ok_or_else(|| format!("Select index {i} out of range"))
                    })
                    .collect::<Result<_, _>>()?;
                return Ok(Dense { shape, data });
            }
            Some((m, n)) => return Err(format!("unsupported object {m}.{n}")),
            None => {}
        }
    }
    let a = array_of(v).map_err(|e| e.to_string())?;
    dense(&a)
}

/// A scipy sparse matrix (csc/csr; `data`, `indices`, `indptr`, `_shape`) or a dense
/// array, as (shape, (row, col, value) triplets). Duplicates are kept (they add up).
/// A matrix shape and its non-zero (row, column, value) entries.
type Triplets = ((usize, usize), Vec<(u32, u32, f64)>);

fn sparse_or_dense(v: &Value) -> Result<Triplets, String> {
    if let Value::Build { obj, state } = v
        && let Value::Object { class, .. } = obj.as_ref()
        && let Some((module, name)) = class.as_global()
        && module.starts_with("scipy.sparse")
    {
        let get = |k: &str| state.get(k).ok_or_else(|| format!("{name} without `{k}`"));
        let data = array_of(get("data")?)
            .and_then(|a| a.to_f64())
            .map_err(|e| e.to_string())?;
        let indices = array_of(get("indices")?)
            .and_then(|a| a.to_i64())
            .map_err(|e| e.to_string())?;
        let indptr = array_of(get("indptr")?)
            .and_then(|a| a.to_i64())
            .map_err(|e| e.to_string())?;
        let shape_v = state
            .get("_shape")
            .or_else(|| state.get("shape"))
            .ok_or("sparse matrix without a shape")?;
        let dims: Vec<usize> = shape_v
            .as_seq()
            .ok_or("sparse shape is not a tuple")?
            .iter()
            .map(|d| {
                d.as_int()
                    .and_then(|i| usize::try_from(i).ok())
                    .ok_or("bad sparse shape")
            })
            .collect::<Result<_, _>>()?;
        if dims.len() != 2 || data.len() != indices.len() {
            return Err("inconsistent sparse matrix".into());
        }
        let csc = name.starts_with("csc");
        let major = if csc { dims[1] } else { dims[0] };
        if indptr.len() != major + 1 {
            return Err(format!(
                "indptr has {} entries, expected {}",
                indptr.len(),
                major + 1
            ));
        }
        let mut out = Vec::with_capacity(data.len());
        for outer in 0..major {
            let (a, b) = (indptr[outer], indptr[outer + 1]);
            if a < 0 || b < a || b as usize > data.len() {
                return Err("indptr is not monotone".into());
            }
            for k in a as usize..b as usize {
                let inner = indices[k];
                let minor = if csc { dims[0] } else { dims[1] };
                if inner < 0 || inner as usize >= minor {
                    return Err(format!("sparse index {inner} out of range"));
                }
                let (r, c) = if csc {
                    (inner as u32, outer as u32)
                } else {
                    (outer as u32, inner as u32)
                };
                out.push((r, c, data[k]));
            }
        }
        return Ok(((dims[0], dims[1]), out));
    }
    let a = match ndarray_of(v).map_err(|e| e.to_string())? {
        toch_formats::PyArray::Data(a) => a,
        _ => return Err("object array".into()),
    };
    let d = dense(&a)?;
    if d.shape.len() != 2 {
        return Err(format!("shape {:?}", d.shape));
    }
    let c = d.shape[1];
    let trip = (0..d.data.len())
        .filter(|k| d.data[*k] != 0.0)
        .map(|k| ((k / c) as u32, (k % c) as u32, d.data[k]))
        .collect();
    Ok(((d.shape[0], c), trip))
}

fn build(raw: Raw, name: &str, opts: LoadOptions) -> Result<HandModel> {
    let invalid = |m: String| ManoError::InvalidModel {
        path: name.to_string(),
        message: m,
    };
    let need = |o: Option<Dense>, key: &str| o.ok_or_else(|| invalid(format!("missing `{key}`")));
    let vt = need(raw.v_template, "v_template")?;
    if vt.shape.len() != 2 || vt.shape[1] != 3 {
        return Err(invalid(format!(
            "`v_template` has shape {:?}, expected (V, 3)",
            vt.shape
        )));
    }
    let v = vt.shape[0];
    let v_template: Vec<DVec3> = vt
        .data
        .chunks_exact(3)
        .map(|c| DVec3::new(c[0], c[1], c[2]))
        .collect();
    let kintree = raw
        .kintree
        .ok_or_else(|| invalid("missing `kintree_table`".into()))?;
    if kintree.len() % 2 != 0 || kintree.is_empty() {
        return Err(invalid("`kintree_table` must be 2 × J".into()));
    }
    let j = kintree.len() / 2;
    // Row 0 holds the parents; the root's sentinel (2^32 − 1, −1, ...) becomes −1.
    let parents: Vec<i32> = kintree[..j]
        .iter()
        .enumerate()
        .map(|(k, p)| if k == 0 { -1 } else { *p as i32 })
        .collect();
    if kintree[j..]
        .iter()
        .enumerate()
        .any(|(k, id)| *id != k as i64)
    {
        return Err(invalid("`kintree_table` row 1 must be 0..J".into()));
    }
    let sd = need(raw.shapedirs, "shapedirs")?;
    if sd.shape.len() != 3 || sd.shape[0] != v || sd.shape[1] != 3 {
        return Err(invalid(format!(
            "`shapedirs` has shape {:?}, expected ({v}, 3, S)",
            sd.shape
        )));
    }
    let s = sd.shape[2];
    let mut shapedirs = sd.data;
    let side = raw.side.or(opts.side).unwrap_or(Side::Right);
    let mut fixed_left = false;
    if side == Side::Left
        && opts.fix_left_shapedirs
        && shapedirs_x_mirrored(&v_template, &shapedirs, s)
    {
        for i in 0..v {
            for b in 0..s {
                shapedirs[i * 3 * s + b] *= -1.0;
            }
        }
        fixed_left = true;
    }
    let np = 9 * (j - 1);
    let posedirs = match raw.posedirs {
        Some(p) => {
            if p.shape != [v, 3, np] {
                return Err(invalid(format!(
                    "`posedirs` has shape {:?}, expected ({v}, 3, {np})",
                    p.shape
                )));
            }
            p.data
        }
        None => vec![0.0; v * 3 * np],
    };
    let weights = need(raw.weights, "weights")?;
    if weights.shape != [v, j] {
        return Err(invalid(format!(
            "`weights` has shape {:?}, expected ({v}, {j})",
            weights.shape
        )));
    }
    let j_regressor = raw
        .j_regressor
        .ok_or_else(|| invalid("missing `J_regressor`".into()))?;
    if raw.j_regressor_shape != Some((j, v)) {
        return Err(invalid(format!(
            "`J_regressor` has shape {:?}, expected ({j}, {v})",
            raw.j_regressor_shape
        )));
    }
    let faces_raw = raw.faces.ok_or_else(|| invalid("missing `f`".into()))?;
    if faces_raw.len() % 3 != 0 {
        return Err(invalid("`f` must be F × 3".into()));
    }
    let faces = faces_raw
        .chunks_exact(3)
        .map(|c| {
            let idx = |x: i64| u32::try_from(x).ok().filter(|k| (*k as usize) < v);
            match (idx(c[0]), idx(c[1]), idx(c[2])) {
                (Some(a), Some(b), Some(cc)) => Ok([a, b, cc]),
                _ => Err(invalid(format!("face {c:?} is out of range"))),
            }
        })
        .collect::<Result<Vec<_>>>()?;
    let n_art = 3 * (j - 1);
    let pca_components = match raw.hands_components {
        Some(c) => {
            if c.shape.len() != 2 || c.shape[1] != n_art {
                return Err(invalid(format!(
                    "`hands_components` has shape {:?}",
                    c.shape
                )));
            }
            c.data
        }
        None => vec![],
    };
    let pca_mean = match raw.hands_mean {
        Some(m) => {
            if m.data.len() != n_art {
                return Err(invalid(format!(
                    "`hands_mean` has {} values, expected {n_art}",
                    m.data.len()
                )));
            }
            m.data
        }
        None => vec![0.0; n_art],
    };
    let official = is_official_mano(v, j);
    let fingertips = match raw.fingertips {
        Some(t) if t.len() == 5 => {
            let mut out = [0u32; 5];
            for (o, x) in out.iter_mut().zip(&t) {
                *o = u32::try_from(*x).map_err(|_| invalid("bad fingertip id".into()))?;
            }
            out
        }
        Some(_) => return Err(invalid("`fingertips` must list 5 vertices".into())),
        None if official => MANO_FINGERTIPS,
        None => {
            return Err(invalid(
                "missing `fingertips` (only MANO-sized models have defaults)".into(),
            ));
        }
    };
    let wrist_ring = match raw.wrist_ring {
        Some(r) => Some(
            r.iter()
                .map(|x| u32::try_from(*x).map_err(|_| invalid("bad wrist ring id".into())))
                .collect::<Result<Vec<_>>>()?,
        ),
        None if official => Some(MANO_WRIST_RING.to_vec()),
        None => None,
    };
    let mut model = HandModel::new(HandModelParts {
        name: raw.name.unwrap_or_else(|| name.to_string()),
        side,
        v_template,
        faces,
        shapedirs,
        num_betas: s,
        posedirs,
        j_regressor,
        weights: weights.data,
        parents,
        pca_components,
        pca_mean,
        fingertips,
        wrist_ring,
    })?;
    if fixed_left {
        model.warnings.push(
            "left-hand shapedirs had the right hand's x sign (the known MANO_LEFT bug): fixed on load".into(),
        );
    }
    if let Some(jd) = raw.joints
        && jd.data.len() == 3 * j
    {
        let worst = model
            .joints_template()
            .iter()
            .zip(jd.data.chunks_exact(3))
            .map(|(a, b)| (*a - DVec3::new(b[0], b[1], b[2])).length())
            .fold(0.0, f64::max);
        if worst > 1e-5 {
            model.warnings.push(format!(
                "stored `J` differs from J_regressor · v_template by up to {worst:.2e} m"
            ));
        }
    }
    Ok(model)
}

/// Detects the MANO_LEFT bug from the data alone: the first shape component of a hand
/// model is (mostly) a change of size, so its x and y displacements both correlate
/// positively with the template's centred x and y coordinates. In the buggy left file the
/// x displacements are the right hand's and the x correlation is negative while y's is
/// positive. Returns true only when both correlations are clearly signed (|r| > 0.3).
pub(crate) fn shapedirs_x_mirrored(v_template: &[DVec3], shapedirs: &[f64], s: usize) -> bool {
    if s == 0 || v_template.len() < 3 {
        return false;
    }
    let n = v_template.len() as f64;
    let mean: DVec3 = v_template.iter().copied().sum::<DVec3>() / n;
    let corr = |axis: usize| {
        let (mut sxy, mut sxx, mut syy) = (0.0, 0.0, 0.0);
        for (i, v) in v_template.iter().enumerate() {
            let x = v[axis] - mean[axis];
            let y = shapedirs[i * 3 * s + axis * s];
            sxy += x * y;
            sxx += x * x;
            syy += y * y;
        }
        if sxx == 0.0 || syy == 0.0 {
            0.0
        } else {
            sxy / (sxx * syy).sqrt()
        }
    };
    let (cx, cy) = (corr(0), corr(1));
    cx < -0.3 && cy > 0.3
}

/// Official MANO's sizes: 778 vertices, 16 joints (the only place these numbers appear).
fn is_official_mano(v: usize, j: usize) -> bool {
    v == 778 && j == 16
}
