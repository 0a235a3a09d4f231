//! Python bindings of toch-rs (`import toch`): hand models, meshes, interaction
//! sequences, TOCH fields, refinement and metrics, numpy in and numpy out.
//!
//! A thin layer over the crates (PyO3 with the `numpy` crate, built by maturin): every
//! computation is the crates' own, so a refinement from Python is the CLI's bit for bit.
//! What it adds is the boundary: arrays become the crates' types and back, each crate
//! error becomes a Python exception of its kind (nothing panics across the boundary), and
//! long calls release the GIL. It is not a reimplementation and holds no algorithm.

use std::path::PathBuf;

use candle_core::Device;
use numpy::{
    PyArray1, PyArray2, PyArray3, PyArrayMethods, PyReadonlyArrayDyn, PyUntypedArrayMethods,
};
use pyo3::create_exception;
use pyo3::exceptions::PyException;
use pyo3::prelude::*;
use pyo3::types::{PyDict, PyString};

use glam::DVec3;
use toch_field::Sequence as RsSequence;
use toch_formats::{Array, DType, Npz};
use toch_geom::Mesh as RsMesh;
use toch_mano::{Articulation, HandModel as RsHandModel, HandParams, LoadOptions, PoseMean, Side};

create_exception!(
    toch,
    TochError,
    PyException,
    "Base class of every error raised by toch."
);
create_exception!(
    toch,
    FileFormatError,
    TochError,
    "A file could not be read or written, or is not in the format it claims."
);
create_exception!(
    toch,
    InvalidInputError,
    TochError,
    "Input that was read but is invalid or does not fit the rest (shapes, NaN, sides, ranges)."
);
create_exception!(
    toch,
    HandModelError,
    TochError,
    "A hand model that is not a valid MANO-structured model."
);
create_exception!(
    toch,
    GeometryError,
    TochError,
    "A mesh that cannot be used (open, degenerate, empty)."
);
create_exception!(
    toch,
    NetworkError,
    TochError,
    "The denoising network or its checkpoint failed."
);
create_exception!(toch, FitError, TochError, "The fitter failed.");

// ------------------------------------------------------------------ errors

fn formats_err(e: toch_formats::FormatError) -> PyErr {
    FileFormatError::new_err(e.to_string())
}

fn geom_err(e: toch_geom::GeomError) -> PyErr {
    use toch_geom::GeomError as G;
    let m = e.to_string();
    match e {
        G::Io { .. } | G::Parse { .. } | G::UnknownFormat { .. } => FileFormatError::new_err(m),
        G::InvalidArgument(_) => InvalidInputError::new_err(m),
        _ => GeometryError::new_err(m),
    }
}

fn mano_err(e: toch_mano::ManoError) -> PyErr {
    use toch_mano::ManoError as M;
    let m = e.to_string();
    match e {
        M::Format { .. } => FileFormatError::new_err(m),
        M::InvalidParams(_) => InvalidInputError::new_err(m),
        _ => HandModelError::new_err(m),
    }
}

fn field_err(e: toch_field::FieldError) -> PyErr {
    use toch_field::FieldError as F;
    let m = e.to_string();
    match e {
        F::Format { .. } => FileFormatError::new_err(m),
        F::Mano(e) => mano_err(e),
        F::Geom(e) => geom_err(e),
        _ => InvalidInputError::new_err(m),
    }
}

fn net_err(e: toch_net::NetError) -> PyErr {
    use toch_net::NetError as N;
    let m = e.to_string();
    match e {
        N::Field(e) => field_err(e),
        // A checkpoint that is missing, of another format or whose weights do not fit.
        N::Io { .. } | N::Checkpoint { .. } => FileFormatError::new_err(m),
        _ => NetworkError::new_err(m),
    }
}

fn fit_err(e: toch_fit::FitError) -> PyErr {
    use toch_fit::FitError as F;
    let m = e.to_string();
    match e {
        F::Mismatch(_) => InvalidInputError::new_err(m),
        F::Mano(e) => mano_err(e),
        F::Field(e) => field_err(e),
        #[allow(unreachable_patterns)] // future variants
        _ => FitError::new_err(m),
    }
}

fn pipeline_err(e: toch::TochError) -> PyErr {
    use toch::TochError as T;
    let m = e.to_string();
    match e {
        T::OpenObject(_) => GeometryError::new_err(m),
        T::Mismatch(_) => InvalidInputError::new_err(m),
        T::Field(e) => field_err(e),
        T::Net(e) => net_err(e),
        T::Fit(e) => fit_err(e),
        T::Mano(e) => mano_err(e),
        T::Geom(e) => geom_err(e),
        T::Format(e) => formats_err(e),
    }
}

fn eval_err(e: toch_eval::EvalError) -> PyErr {
    use toch_eval::EvalError as E;
    let m = e.to_string();
    match e {
        E::OpenObject(_) => GeometryError::new_err(m),
        E::Mano(e) => mano_err(e),
        E::Geom(e) => geom_err(e),
        E::Field(e) => field_err(e),
        _ => InvalidInputError::new_err(m),
    }
}

fn invalid(m: impl Into<String>) -> PyErr {
    InvalidInputError::new_err(m.into())
}

// ------------------------------------------------------------------ arrays

/// A Python value as an npy array of its own dtype family (float → f8, integer → i8,
/// bool → u1, str → unicode), for the crates' npz readers.
fn to_npy(py: Python<'_>, key: &str, value: &Bound<'_, PyAny>) -> PyResult<Array> {
    if let Ok(s) = value.cast::<PyString>() {
        return Ok(Array::from_text(&s.to_cow()?));
    }
    let np = py.import("numpy")?;
    let a = np.call_method1("ascontiguousarray", (value,))?;
    let kind: String = a.getattr("dtype")?.getattr("kind")?.extract()?;
    let shape: Vec<usize> = a.getattr("shape")?.extract()?;
    let bad = |e: String| invalid(format!("`{key}`: {e}"));
    match kind.as_str() {
        "f" => {
            let a = a.call_method1("astype", ("float64",))?;
            let r: PyReadonlyArrayDyn<f64> = a.extract()?;
            Array::from_f64(&shape, r.as_slice()?).map_err(|e| bad(e.to_string()))
        }
        "i" | "u" => {
            let a = a.call_method1("astype", ("int64",))?;
            let r: PyReadonlyArrayDyn<i64> = a.extract()?;
            Array::from_i64(&shape, r.as_slice()?).map_err(|e| bad(e.to_string()))
        }
        "b" => {
            let a = a.call_method1("astype", ("uint8",))?;
            let r: PyReadonlyArrayDyn<u8> = a.extract()?;
            Array::from_u8(&shape, r.as_slice()?).map_err(|e| bad(e.to_string()))
        }
        "U" => {
            let s: String = a.call_method0("item")?.extract()?;
            Ok(Array::from_text(&s))
        }
        k => Err(bad(format!(
            "numpy dtype kind `{k}` is not a number or text"
        ))),
    }
}

/// An npy array as a numpy array (numbers) or a str (text).
fn from_npy<'py>(py: Python<'py>, a: &Array) -> PyResult<Bound<'py, PyAny>> {
    let reshape = |v: Bound<'py, PyAny>| v.call_method1("reshape", (a.shape.clone(),));
    match a.dtype {
        DType::Float(_) => {
            reshape(PyArray1::from_vec(py, a.to_f64().map_err(formats_err)?).into_any())
        }
        DType::Int(_) | DType::UInt(_) => {
            reshape(PyArray1::from_vec(py, a.to_i64().map_err(formats_err)?).into_any())
        }
        DType::Bool => reshape(
            PyArray1::from_vec(py, a.data.iter().map(|b| *b != 0).collect::<Vec<bool>>())
                .into_any(),
        ),
        _ => Ok(PyString::new(py, &a.to_text().map_err(formats_err)?).into_any()),
    }
}

/// Any array-like (list, float32 array, …) as a C-contiguous numpy array of `dtype`
/// (a copy only where numpy needs one).
fn as_numpy<'py, T: numpy::Element>(
    value: &Bound<'py, PyAny>,
    dtype: &str,
    key: &str,
) -> PyResult<PyReadonlyArrayDyn<'py, T>> {
    let np = value.py().import("numpy")?;
    let a = np
        .call_method1("ascontiguousarray", (value, dtype))
        .map_err(|e| invalid(format!("`{key}`: {e}")))?;
    a.extract()
}

/// A dict of arrays (by the file layout's key names) as an in-memory npz, for the
/// crates' readers, which then validate it exactly as a file.
fn npz_of(py: Python<'_>, d: &Bound<'_, PyDict>) -> PyResult<Npz> {
    let mut z = Npz::new();
    for (k, v) in d.iter() {
        let key: String = k.extract()?;
        let a = to_npy(py, &key, &v)?;
        z.insert(key, a);
    }
    Ok(z)
}

/// An npz's members as a dict (numbers as numpy arrays, text as str).
fn dict_of<'py>(py: Python<'py>, z: &Npz) -> PyResult<Bound<'py, PyDict>> {
    let d = PyDict::new(py);
    for name in z.names() {
        d.set_item(name, from_npy(py, z.get(name).expect("a listed member"))?)?;
    }
    Ok(d)
}

fn vec3s_to_numpy<'py>(py: Python<'py>, v: &[DVec3]) -> PyResult<Bound<'py, PyArray2<f64>>> {
    let flat: Vec<f64> = v.iter().flat_map(|p| p.to_array()).collect();
    PyArray1::from_vec(py, flat).reshape([v.len(), 3])
}

/// A (B, D) float array's rows, with the key in errors.
fn rows(a: &PyReadonlyArrayDyn<f64>, key: &str, width: usize) -> PyResult<Vec<Vec<f64>>> {
    let shape = a.shape();
    let b = match shape {
        [w] if *w == width => 1,
        [b, w] if *w == width => *b,
        s => {
            return Err(invalid(format!(
                "`{key}` has shape {s:?}, expected ({width},) or (B, {width})"
            )));
        }
    };
    let s = a.as_slice()?;
    if s.iter().any(|x| !x.is_finite()) {
        return Err(invalid(format!("`{key}` holds NaN or infinite values")));
    }
    Ok((0..b)
        .map(|k| s[k * width..(k + 1) * width].to_vec())
        .collect())
}

fn json_to_py<'py>(py: Python<'py>, v: &serde_json::Value) -> PyResult<Bound<'py, PyAny>> {
    let text = serde_json::to_string(v).map_err(|e| TochError::new_err(e.to_string()))?;
    py.import("json")?.call_method1("loads", (text,))
}

fn side_of(s: Option<&str>) -> PyResult<Option<Side>> {
    match s {
        None => Ok(None),
        Some(s) => Side::parse(s)
            .map(Some)
            .ok_or_else(|| invalid(format!("side must be \"right\" or \"left\", not {s:?}"))),
    }
}

// ------------------------------------------------------------------ HandModel

/// Vertices (B, V, 3) and joints (B, J, 3).
type VerticesJoints<'py> = (Bound<'py, PyArray3<f64>>, Bound<'py, PyArray3<f64>>);

/// A MANO-structured hand model: the built-in open hand, or a MANO `.pkl` / `.npz`.
#[pyclass(module = "toch", frozen)]
#[derive(Clone)]
struct HandModel {
    inner: RsHandModel,
}

#[pymethods]
impl HandModel {
    /// The built-in hand (the MIT-licensed WebXR generic hand in MANO's structure).
    #[staticmethod]
    #[pyo3(signature = (side = "right"))]
    fn builtin(side: &str) -> PyResult<HandModel> {
        let side = side_of(Some(side))?.unwrap_or(Side::Right);
        Ok(HandModel {
            inner: RsHandModel::builtin(side).map_err(mano_err)?,
        })
    }

    /// A MANO `.pkl` (official chumpy layout or a re-pickle) or `.npz`, or `"builtin"`.
    /// `side` mirrors a model of the other side; by default the file's own side.
    #[staticmethod]
    #[pyo3(signature = (path, side = None))]
    fn load(path: PathBuf, side: Option<&str>) -> PyResult<HandModel> {
        let side = side_of(side)?;
        let spec = path.display().to_string();
        Ok(HandModel {
            inner: RsHandModel::from_spec(&spec, side, LoadOptions::default()).map_err(mano_err)?,
        })
    }

    /// Vertices (B, V, 3) and joints (B, J, 3), float64 metres, of a batch of frames.
    /// `hand_pose` is axis-angle (B, 3(J−1)), or PCA coefficients with `pca=True`;
    /// `mean="model"` adds the model's mean pose (smplx's `flat_hand_mean=False`).
    /// Absent arrays are zeros; one row broadcasts over the batch.
    #[pyo3(signature = (global_orient = None, hand_pose = None, betas = None, transl = None, pca = false, mean = "flat"))]
    #[allow(clippy::too_many_arguments)] // the keyword arguments a user names
    fn forward<'py>(
        &self,
        py: Python<'py>,
        global_orient: Option<Bound<'py, PyAny>>,
        hand_pose: Option<Bound<'py, PyAny>>,
        betas: Option<Bound<'py, PyAny>>,
        transl: Option<Bound<'py, PyAny>>,
        pca: bool,
        mean: &str,
    ) -> PyResult<VerticesJoints<'py>> {
        let m = &self.inner;
        let mean = match mean {
            "flat" => PoseMean::Flat,
            "model" => PoseMean::Model,
            s => {
                return Err(invalid(format!(
                    "mean must be \"flat\" or \"model\", not {s:?}"
                )));
            }
        };
        let arr = |a: &Option<Bound<'py, PyAny>>, key: &str| {
            a.as_ref()
                .map(|a| as_numpy::<f64>(a, "float64", key))
                .transpose()
        };
        let (global_orient, hand_pose, betas, transl) = (
            arr(&global_orient, "global_orient")?,
            arr(&hand_pose, "hand_pose")?,
            arr(&betas, "betas")?,
            arr(&transl, "transl")?,
        );
        let pose_width = match (&hand_pose, pca) {
            (Some(p), true) => *p.shape().last().unwrap_or(&0),
            _ => m.articulated_len(),
        };
        let get = |a: &Option<PyReadonlyArrayDyn<f64>>, key: &str, w: usize| match a {
            Some(a) => rows(a, key, w),
            None => Ok(vec![vec![0.0; w]]),
        };
        let go = get(&global_orient, "global_orient", 3)?;
        let hp = get(&hand_pose, "hand_pose", pose_width)?;
        let be = get(&betas, "betas", m.num_betas())?;
        let tr = get(&transl, "transl", 3)?;
        let b = [go.len(), hp.len(), be.len(), tr.len()]
            .into_iter()
            .max()
            .unwrap_or(1);
        for (key, n) in [
            ("global_orient", go.len()),
            ("hand_pose", hp.len()),
            ("betas", be.len()),
            ("transl", tr.len()),
        ] {
            if n != 1 && n != b {
                return Err(invalid(format!("`{key}` has {n} rows, the batch has {b}")));
            }
        }
        let row = |r: &Vec<Vec<f64>>, k: usize| r[if r.len() == 1 { 0 } else { k }].clone();
        let params: Vec<HandParams> = (0..b)
            .map(|k| {
                let g = row(&go, k);
                let t = row(&tr, k);
                HandParams {
                    global_orient: DVec3::new(g[0], g[1], g[2]),
                    articulation: if pca {
                        Articulation::Pca(row(&hp, k))
                    } else {
                        Articulation::AxisAngle(row(&hp, k))
                    },
                    mean,
                    betas: row(&be, k),
                    transl: DVec3::new(t[0], t[1], t[2]),
                }
            })
            .collect();
        let outs = py.detach(|| m.forward_batch(&params)).map_err(mano_err)?;
        let (v, j) = (m.num_vertices(), m.num_joints());
        let verts: Vec<f64> = outs
            .iter()
            .flat_map(|o| o.vertices.iter().flat_map(|p| p.to_array()))
            .collect();
        let joints: Vec<f64> = outs
            .iter()
            .flat_map(|o| o.joints.iter().flat_map(|p| p.to_array()))
            .collect();
        Ok((
            PyArray1::from_vec(py, verts).reshape([b, v, 3])?,
            PyArray1::from_vec(py, joints).reshape([b, j, 3])?,
        ))
    }

    /// Triangles (F, 3), int64 vertex indices.
    #[getter]
    fn faces<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyArray2<i64>>> {
        let f: Vec<i64> = self
            .inner
            .faces()
            .iter()
            .flat_map(|t| t.map(i64::from))
            .collect();
        PyArray1::from_vec(py, f).reshape([self.inner.faces().len(), 3])
    }

    /// The model's name (recorded in fields and checkpoints).
    #[getter]
    fn name(&self) -> String {
        self.inner.name().to_string()
    }

    /// `"right"` or `"left"`.
    #[getter]
    fn side(&self) -> &'static str {
        self.inner.side().as_str()
    }

    /// Number of vertices V.
    #[getter]
    fn num_vertices(&self) -> usize {
        self.inner.num_vertices()
    }

    /// Number of joints J (16 for MANO).
    #[getter]
    fn num_joints(&self) -> usize {
        self.inner.num_joints()
    }

    /// Number of shape coefficients.
    #[getter]
    fn num_betas(&self) -> usize {
        self.inner.num_betas()
    }

    /// Number of pose-PCA components (0 without a basis).
    #[getter]
    fn num_pca_components(&self) -> usize {
        self.inner.num_pca_components()
    }

    /// Fingertip vertex ids: thumb, index, middle, ring, pinky.
    #[getter]
    fn fingertips(&self) -> Vec<u32> {
        self.inner.fingertips().to_vec()
    }

    /// Parent of each joint (−1 for the root).
    #[getter]
    fn parents(&self) -> Vec<i32> {
        self.inner.parents().to_vec()
    }

    fn __repr__(&self) -> String {
        format!(
            "HandModel(name={:?}, side={:?}, vertices={}, joints={})",
            self.inner.name(),
            self.inner.side().as_str(),
            self.inner.num_vertices(),
            self.inner.num_joints()
        )
    }
}

// ------------------------------------------------------------------ Mesh

/// A triangle mesh in metres (objects are cleaned on load, as every CLI command does).
#[pyclass(module = "toch", frozen)]
#[derive(Clone)]
struct Mesh {
    inner: RsMesh,
}

#[pymethods]
impl Mesh {
    /// A mesh from vertices (V, 3) and triangles (F, 3).
    #[new]
    fn new(vertices: &Bound<'_, PyAny>, faces: &Bound<'_, PyAny>) -> PyResult<Mesh> {
        let vertices = as_numpy::<f64>(vertices, "float64", "vertices")?;
        let faces = as_numpy::<i64>(faces, "int64", "faces")?;
        let v = rows(&vertices, "vertices", 3)?;
        let f = faces.as_array();
        if f.ndim() != 2 || f.shape()[1] != 3 {
            return Err(invalid(format!(
                "`faces` has shape {:?}, expected (F, 3)",
                f.shape()
            )));
        }
        let mut tris = Vec::with_capacity(f.shape()[0]);
        for t in f.outer_iter() {
            let mut tri = [0u32; 3];
            for (o, x) in tri.iter_mut().zip(t.iter()) {
                *o = u32::try_from(*x)
                    .map_err(|_| invalid(format!("face index {x} is out of range")))?;
            }
            tris.push(tri);
        }
        let verts = v
            .iter()
            .map(|r| glam::Vec3::new(r[0] as f32, r[1] as f32, r[2] as f32))
            .collect();
        Ok(Mesh {
            inner: RsMesh::new(verts, tris).map_err(geom_err)?,
        })
    }

    /// Reads a PLY, OBJ or STL file and cleans it (welds, drops degenerate faces), as the
    /// CLI does.
    #[staticmethod]
    fn load(path: PathBuf) -> PyResult<Mesh> {
        let raw = toch_geom::read_mesh(&path).map_err(geom_err)?;
        let (inner, _) = toch_geom::clean(&raw).ok_or_else(|| {
            GeometryError::new_err(format!("{}: no face survives cleaning", path.display()))
        })?;
        Ok(Mesh { inner })
    }

    /// Vertices (V, 3), float64 metres.
    #[getter]
    fn vertices<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyArray2<f64>>> {
        let v: Vec<DVec3> = self.inner.vertices().iter().map(|p| p.as_dvec3()).collect();
        vec3s_to_numpy(py, &v)
    }

    /// Triangles (F, 3), int64.
    #[getter]
    fn faces<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyArray2<i64>>> {
        let f: Vec<i64> = self
            .inner
            .faces()
            .iter()
            .flat_map(|t| t.map(i64::from))
            .collect();
        PyArray1::from_vec(py, f).reshape([self.inner.num_faces(), 3])
    }

    /// The topology report of `toch-cli inspect` (closed, manifold, Euler, area, volume…).
    fn report<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
        let r = toch_geom::MeshReport::of(&self.inner);
        json_to_py(
            py,
            &serde_json::to_value(&r).map_err(|e| TochError::new_err(e.to_string()))?,
        )
    }

    fn __repr__(&self) -> String {
        format!(
            "Mesh(vertices={}, faces={})",
            self.inner.num_vertices(),
            self.inner.num_faces()
        )
    }
}

// ------------------------------------------------------------------ Sequence

/// A hand-object interaction sequence (docs/FORMATS.md): world-frame MANO parameters
/// (axis-angle, flat mean), object poses, optional posed vertices and contacts.
#[pyclass(module = "toch", frozen)]
#[derive(Clone)]
struct Sequence {
    inner: RsSequence,
}

#[pymethods]
impl Sequence {
    /// Reads a sequence `.npz`, validated as the CLI validates it.
    #[staticmethod]
    fn load(path: PathBuf) -> PyResult<Sequence> {
        Ok(Sequence {
            inner: RsSequence::read(&path).map_err(field_err)?,
        })
    }

    /// A sequence from arrays with the file's key names (`hand_global_orient`,
    /// `hand_pose`, `hand_transl`, `hand_betas`, `is_left`, `obj_global_orient`,
    /// `obj_transl`, `fps`, and optionally `hand_verts`, `hand_joints`, `contact`,
    /// `object_name`), validated exactly as a file is.
    #[staticmethod]
    #[pyo3(signature = (**arrays))]
    fn from_arrays(py: Python<'_>, arrays: Option<&Bound<'_, PyDict>>) -> PyResult<Sequence> {
        let z = match arrays {
            Some(d) => npz_of(py, d)?,
            None => Npz::new(),
        };
        Ok(Sequence {
            inner: RsSequence::from_npz(&z, "<arrays>").map_err(field_err)?,
        })
    }

    /// The sequence's arrays by their file key names (numbers as numpy arrays, text as str).
    fn to_arrays<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        let z = self.inner.to_npz().map_err(field_err)?;
        dict_of(py, &z)
    }

    /// Writes the sequence `.npz` (atomically).
    fn save(&self, py: Python<'_>, path: PathBuf) -> PyResult<()> {
        py.detach(|| self.inner.write(&path)).map_err(field_err)
    }

    /// `"right"` or `"left"`.
    #[getter]
    fn side(&self) -> &'static str {
        self.inner.side.as_str()
    }

    /// Frames per second.
    #[getter]
    fn fps(&self) -> f64 {
        self.inner.fps
    }

    fn __len__(&self) -> usize {
        self.inner.len()
    }

    fn __repr__(&self) -> String {
        format!(
            "Sequence(frames={}, side={:?}, object={:?})",
            self.inner.len(),
            self.inner.side.as_str(),
            self.inner.object_name.as_deref().unwrap_or("")
        )
    }
}

// ------------------------------------------------------------------ functions

fn model_for(model: Option<&HandModel>, side: Side) -> PyResult<RsHandModel> {
    match model {
        Some(m) if m.inner.side() == side => Ok(m.inner.clone()),
        Some(m) => Ok(m.inner.mirrored()),
        None => RsHandModel::builtin(side).map_err(mano_err),
    }
}

/// The TOCH field of `sequence` on `object`: a dict of `points` (N, 3), `normals` (N, 3),
/// `c` (T, N) bool, `d` (T, N) metres, `y` (T, N, 3) canonical, `cutoff_m`, `mirrored`,
/// `model`. With the built-in hand unless `hand_model` is given.
#[pyfunction]
#[pyo3(signature = (object, sequence, points = 2000, seed = 0, hand_model = None))]
fn field<'py>(
    py: Python<'py>,
    object: &Mesh,
    sequence: &Sequence,
    points: usize,
    seed: u64,
    hand_model: Option<&HandModel>,
) -> PyResult<Bound<'py, PyDict>> {
    let seq = &sequence.inner;
    let model = model_for(hand_model, seq.side)?;
    let f = py
        .detach(
            || -> Result<toch_field::TochField, toch_field::FieldError> {
                let pts = toch_field::ObjectPoints::sample(&object.inner, points, seed)?;
                let fc = toch_field::FieldComputer::new(
                    &object.inner,
                    &pts,
                    &model,
                    toch_field::FieldConfig::default(),
                )?;
                fc.compute(&seq.hand_vertices_object_frame(&model)?)
            },
        )
        .map_err(field_err)?;
    let z = f.to_npz().map_err(field_err)?;
    dict_of(py, &z)
}

/// What a refine or transfer did, as a dict (`refine --json`'s members).
fn refined_info(
    r: &toch::Refined,
    options: &toch::RefineOptions,
    ck: &toch_net::Checkpoint,
    checkpoint: Option<&std::path::Path>,
    transfer: bool,
) -> serde_json::Value {
    let counts = r.target_correspondences;
    // Named only where the network ran, as in `refine --json`.
    let checkpoint = toch::checkpoint_name(checkpoint, options, transfer);
    serde_json::json!({
        "denoiser": if transfer { "transfer" } else { options.denoiser.name() },
        "checkpoint": checkpoint,
        "field_source": options.resolved_field_source(ck).name(),
        "checkpoint_prefit_differs": options.prefit_differs_from_training(ck),
        "template_map_through": r.mapped_through,
        "corrections_only": !transfer && options.network_corrects_only(ck),
        "hold": options.hold.map(|_| &r.hold),
        "correspondences": {
            "input_field": r.input_correspondences.total,
            "fitted_field": counts.total,
            "fitted_field_frames": counts.frames,
            "fitted_field_mean_confidence": r.target_mean_confidence,
        },
        "fit": {
            "correspondences": r.fit.correspondences,
            "corr_rmse_mm": r.fit.corr_rmse_m * 1000.0,
            "contact_frames": r.fit.contact_frames,
        },
        "times_s": r.times,
        "frames": r.sequence.len(),
    })
}

/// What `refine` and `transfer` check and load before the network runs: the sequence's
/// values, the hand model of its side, and the checkpoint (`None`: the command's shipped
/// one, refine's or transfer's).
fn network_inputs(
    seq: &RsSequence,
    hand_model: Option<&HandModel>,
    checkpoint: Option<&std::path::Path>,
    for_transfer: bool,
    device: &Device,
) -> PyResult<(RsHandModel, toch_net::Checkpoint)> {
    seq.check_physical().map_err(field_err)?;
    let model = model_for(hand_model, seq.side)?;
    let ck = if for_transfer {
        toch::load_transfer_checkpoint(checkpoint, device)
    } else {
        toch::load_checkpoint(checkpoint, device)
    }
    .map_err(pipeline_err)?;
    Ok((model, ck))
}

/// Refines a noisy `sequence` on `object` (TOCH: fields → denoiser → fit). Returns the
/// refined `Sequence` and a dict of what happened (`correspondences`, `times_s`,
/// `template_map_through`, …). `checkpoint` is a path (stem, `.json` or
/// `.safetensors`), default refine's shipped one (`residual-cascade-v2`); `denoiser` is `network`, `consensus` or
/// `none`; `corr_weight=0` gives the temporal fit; `hold=False` turns hold averaging
/// off (the hand averaged in the object's frame while the object moves; refine's
/// `--hold`); `penetration_weight` and `contact_weight` set the fit's object terms
/// (refine's `--penetration-weight`, `--contact-weight`; default 100 and 3, 0 turns
/// one off); `confidence=True` weights the network's correspondences by their
/// confidence (refine's `--confidence`); `new_contacts=True` lets a residual network add
/// correspondences where the field it corrects has none (refine's `--new-contacts`;
/// `corrections_only` in the dict says which ran). The GIL is released while it runs.
#[pyfunction]
#[pyo3(signature = (sequence, object, checkpoint = None, hand_model = None, denoiser = "network", points = 2000, corr_weight = None, max_distance_mm = None, hold = true, penetration_weight = None, contact_weight = None, confidence = false, new_contacts = false))]
#[allow(clippy::too_many_arguments)] // the keyword arguments a user names
fn refine<'py>(
    py: Python<'py>,
    sequence: &Sequence,
    object: &Mesh,
    checkpoint: Option<PathBuf>,
    hand_model: Option<&HandModel>,
    denoiser: &str,
    points: usize,
    corr_weight: Option<f64>,
    max_distance_mm: Option<f64>,
    hold: bool,
    penetration_weight: Option<f64>,
    contact_weight: Option<f64>,
    confidence: bool,
    new_contacts: bool,
) -> PyResult<(Sequence, Bound<'py, PyAny>)> {
    let seq = &sequence.inner;
    let device = Device::Cpu;
    let (model, ck) = network_inputs(seq, hand_model, checkpoint.as_deref(), false, &device)?;
    let mut options = toch::RefineOptions {
        num_points: points,
        denoiser: toch::Denoiser::parse(denoiser, toch_field::ConsensusConfig::default())
            .ok_or_else(|| {
                invalid(format!(
                    "denoiser must be \"network\", \"consensus\" or \"none\", not {denoiser:?}"
                ))
            })?,
        hold: hold.then(toch_fit::HoldConfig::default),
        keep_target_field: false,
        ..toch::RefineOptions::default()
    };
    if let Some(w) = corr_weight {
        if w.is_nan() || w < 0.0 {
            return Err(invalid(format!("corr_weight must be ≥ 0, not {w}")));
        }
        options.fit.weights.corr = w;
    }
    for (name, value) in [
        ("penetration", penetration_weight),
        ("contact", contact_weight),
    ] {
        if let Some(w) = value {
            options
                .fit
                .weights
                .set(name, w)
                .map_err(|e| invalid(format!("{name}_weight: {e}")))?;
        }
    }
    options.fit.max_distance_m = max_distance_mm.map(|m| m * 1e-3);
    options.infer.confidence = confidence;
    options.infer.corrections_only = !new_contacts;
    let r = py
        .detach(|| toch::refine(seq, &object.inner, &model, &ck, &options, &device))
        .map_err(pipeline_err)?;
    let info = refined_info(&r, &options, &ck, checkpoint.as_deref(), false);
    Ok((Sequence { inner: r.sequence }, json_to_py(py, &info)?))
}

/// Grasp transfer (paper §4.5): the fields of `sequence` on `source` are decoded on
/// `target`'s points and the hand is fitted there (the target placed where the source
/// was), by default with the shipped `small` checkpoint (refine's cannot decode on another
/// object's points). Returns the new `Sequence` and a dict as `refine`'s. The GIL is
/// released.
#[pyfunction]
#[pyo3(signature = (sequence, source, target, checkpoint = None, hand_model = None, points = 2000))]
fn transfer<'py>(
    py: Python<'py>,
    sequence: &Sequence,
    source: &Mesh,
    target: &Mesh,
    checkpoint: Option<PathBuf>,
    hand_model: Option<&HandModel>,
    points: usize,
) -> PyResult<(Sequence, Bound<'py, PyAny>)> {
    let seq = &sequence.inner;
    let device = Device::Cpu;
    let (model, ck) = network_inputs(seq, hand_model, checkpoint.as_deref(), true, &device)?;
    let options = toch::RefineOptions {
        num_points: points,
        keep_target_field: false,
        ..toch::RefineOptions::default()
    };
    let r = py
        .detach(|| {
            toch::transfer(
                seq,
                &source.inner,
                &target.inner,
                &model,
                &ck,
                &options,
                &device,
            )
        })
        .map_err(pipeline_err)?;
    let info = refined_info(&r, &options, &ck, checkpoint.as_deref(), true);
    Ok((Sequence { inner: r.sequence }, json_to_py(py, &info)?))
}

/// Fits the hand model to a TOCH field (a dict with the keys `field` returns, e.g. a
/// field you trust), starting from `init`'s hand (its object poses are kept), with the
/// CLI `fit`'s defaults: L-BFGS stages of `stages` iterations, stopping at
/// `tolerance_mm`. A field of another hand model is mapped into this model's canonical
/// space first (`info["mapped_from"]`). Returns the fitted `Sequence` and a dict of what
/// the fitter did. The GIL is released.
#[pyfunction]
#[pyo3(signature = (field, init, hand_model = None, stages = (30, 800), tolerance_mm = 0.003))]
fn fit<'py>(
    py: Python<'py>,
    field: &Bound<'py, PyDict>,
    init: &Sequence,
    hand_model: Option<&HandModel>,
    stages: (u64, u64),
    tolerance_mm: f64,
) -> PyResult<(Sequence, Bound<'py, PyAny>)> {
    let z = npz_of(py, field)?;
    let field = toch_field::TochField::from_npz(&z, "<field>").map_err(field_err)?;
    let model = model_for(hand_model, init.inner.side)?;
    let (field, mapped_from) = toch::field_for_model(field, &model).map_err(pipeline_err)?;
    let solver = |max_iters| toch_fit::Solver::Lbfgs {
        max_iters,
        memory: 10,
        tolerance_m: tolerance_mm * 1e-3,
    };
    let config = toch_fit::FitConfig {
        stage1: solver(stages.0),
        stage2: solver(stages.1),
        ..toch_fit::FitConfig::default()
    };
    let (seq, report) = py
        .detach(|| toch_fit::fit_sequence(&model, &field, &init.inner, &config))
        .map_err(fit_err)?;
    let info = serde_json::json!({
        "mapped_from": mapped_from,
        "stage1": report.stage1,
        "stage2": report.stage2,
        "correspondences": report.correspondences,
        "corr_rmse_mm": report.corr_rmse_m * 1000.0,
    });
    Ok((Sequence { inner: seq }, json_to_py(py, &info)?))
}

/// Writes an animated glTF binary (`.glb`, Y-up) of `object` and the hand of
/// `sequence`, plus one hand per sequence in `compare` (each its own colour; overlaid,
/// or `side_by_side`). The hand is one skinned mesh per sequence, or with `hand_meshes`
/// one exact mesh per frame. `names` label the sequences in the scene. This is
/// `toch-cli export`'s writer.
#[pyfunction]
#[pyo3(signature = (object, sequence, path, compare = Vec::new(), names = None, side_by_side = false, hand_meshes = false, hand_model = None))]
#[allow(clippy::too_many_arguments)] // the keyword arguments a user names
fn export_glb<'py>(
    py: Python<'py>,
    object: &Mesh,
    sequence: &Sequence,
    path: PathBuf,
    compare: Vec<Bound<'py, Sequence>>,
    names: Option<Vec<String>>,
    side_by_side: bool,
    hand_meshes: bool,
    hand_model: Option<&HandModel>,
) -> PyResult<()> {
    let model = model_for(hand_model, sequence.inner.side)?;
    let all: Vec<&RsSequence> = std::iter::once(&sequence.inner)
        .chain(compare.iter().map(|s| &s.get().inner))
        .collect();
    let names = names.unwrap_or_else(|| {
        (0..all.len())
            .map(|k| {
                if k == 0 {
                    "sequence".into()
                } else {
                    format!("compare {k}")
                }
            })
            .collect()
    });
    if names.len() != all.len() {
        return Err(invalid(format!(
            "{} names for {} sequences",
            names.len(),
            all.len()
        )));
    }
    let seqs: Vec<(String, &RsSequence)> = names.into_iter().zip(all).collect();
    let options = toch::gltf::GlbOptions {
        side_by_side,
        hand_meshes,
    };
    py.detach(|| toch::gltf::write_glb(&path, &object.inner, &seqs, &model, &options))
        .map_err(pipeline_err)
}

/// Scores `pred` against `gt` on `object`: a dict with `prediction` and `ground_truth`,
/// each with the keys of `toch-cli eval --json` (MPJPE/MPVPE, IV, contact IoU, PD, …).
#[pyfunction]
#[pyo3(signature = (object, pred, gt, hand_model = None))]
fn evaluate<'py>(
    py: Python<'py>,
    object: &Mesh,
    pred: &Sequence,
    gt: &Sequence,
    hand_model: Option<&HandModel>,
) -> PyResult<Bound<'py, PyAny>> {
    let model = model_for(hand_model, gt.inner.side)?;
    let (p, g) = py
        .detach(|| -> Result<_, toch_eval::EvalError> {
            let config = toch_eval::EvalConfig::default();
            let eo = toch_eval::EvalObject::new(&object.inner, &config)?;
            let truth = toch_eval::PreparedTruth::new(&eo, &gt.inner, &model, &config)?;
            Ok((truth.score(&pred.inner)?, truth.score(&gt.inner)?))
        })
        .map_err(eval_err)?;
    let v = serde_json::json!({ "prediction": p, "ground_truth": g });
    json_to_py(py, &v)
}

/// toch: refine hand-object interaction sequences (TOCH, ECCV 2022) from Python.
#[pymodule]
fn _toch(m: &Bound<'_, PyModule>) -> PyResult<()> {
    let py = m.py();
    m.add_class::<HandModel>()?;
    m.add_class::<Mesh>()?;
    m.add_class::<Sequence>()?;
    m.add_function(wrap_pyfunction!(field, m)?)?;
    m.add_function(wrap_pyfunction!(refine, m)?)?;
    m.add_function(wrap_pyfunction!(evaluate, m)?)?;
    m.add_function(wrap_pyfunction!(transfer, m)?)?;
    m.add_function(wrap_pyfunction!(fit, m)?)?;
    m.add_function(wrap_pyfunction!(export_glb, m)?)?;
    m.add("TochError", py.get_type::<TochError>())?;
    m.add("FileFormatError", py.get_type::<FileFormatError>())?;
    m.add("InvalidInputError", py.get_type::<InvalidInputError>())?;
    m.add("HandModelError", py.get_type::<HandModelError>())?;
    m.add("GeometryError", py.get_type::<GeometryError>())?;
    m.add("NetworkError", py.get_type::<NetworkError>())?;
    m.add("FitError", py.get_type::<FitError>())?;
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    Ok(())
}
