//! NumPy values inside pickles: arrays (`_reconstruct` + `BUILD`, protocol-5
//! `_frombuffer`), scalars and dtypes, in the layouts numpy 1.x and 2.x write from
//! Python 2 and 3.

use crate::error::{FormatError, Result};
use crate::npy::{Array, DType};
use crate::pickle::{AllowList, Value, read_pickle};

/// An ndarray found in a pickle: numeric (or string) data, or Python objects.
#[derive(Debug, Clone, PartialEq)]
pub enum PyArray {
    /// A numeric or string array, normalised to C order little-endian.
    Data(Array),
    /// An object array (`dtype=object`): its shape and items, still as pickle values.
    Objects {
        /// Dimensions.
        shape: Vec<usize>,
        /// Items in C order.
        items: Vec<Value>,
    },
}

fn bad(msg: impl Into<String>) -> FormatError {
    FormatError::unexpected(msg.into())
}

fn is_global(v: &Value, modules: &[&str], name: &str) -> bool {
    v.as_global()
        .is_some_and(|(m, n)| n == name && modules.contains(&m))
}

const MULTIARRAY: [&str; 2] = ["numpy.core.multiarray", "numpy._core.multiarray"];
const NUMERIC: [&str; 2] = ["numpy.core.numeric", "numpy._core.numeric"];

/// Raw bytes from a pickle value: `bytes`, a Python-2 `str`, or Python 3's
/// `_codecs.encode(text, 'latin1')` form of Python-2-compatible bytes.
pub fn bytes_of(v: &Value) -> Result<Vec<u8>> {
    match v {
        Value::Bytes(b) => Ok(b.clone()),
        Value::Str(s) => latin1(s),
        Value::Reduce { func, args } if func.as_global() == Some(("_codecs", "encode")) => {
            let a = args.as_seq().unwrap_or(&[]);
            match (a.first(), a.get(1).and_then(Value::as_text)) {
                (Some(Value::Str(text)), Some(enc)) if enc == "latin1" || enc == "latin-1" => {
                    latin1(text)
                }
                (Some(Value::Str(text)), None) => Ok(text.as_bytes().to_vec()),
                _ => Err(bad("unsupported _codecs.encode call")),
            }
        }
        other => Err(bad(format!("expected bytes, found a {}", other.kind()))),
    }
}

fn latin1(s: &str) -> Result<Vec<u8>> {
    s.chars()
        .map(|c| u8::try_from(c as u32).map_err(|_| bad("non-latin-1 character in byte data")))
        .collect()
}

/// A dtype value: `numpy.dtype(code, align, copy)`, possibly wrapped in a `BUILD` whose
/// state carries the byte order. Returns the type and whether it is big-endian.
pub fn dtype_of(v: &Value) -> Result<(DType, bool)> {
    let (call, order) = match v {
        Value::Build { obj, state } => {
            let order = state
                .as_seq()
                .and_then(|s| s.get(1))
                .and_then(Value::as_text);
            (obj.as_ref(), order)
        }
        other => (other, None),
    };
    let Value::Reduce { func, args } = call else {
        return Err(bad(format!(
            "expected a numpy dtype, found a {}",
            call.kind()
        )));
    };
    if !is_global(func, &["numpy"], "dtype") {
        return Err(bad("expected a numpy dtype"));
    }
    let code = args
        .as_seq()
        .and_then(|a| a.first())
        .and_then(Value::as_text)
        .ok_or_else(|| bad("numpy dtype without a type code"))?;
    let (dt, big_from_code) = DType::parse(&code)?;
    let big = big_from_code || order.as_deref() == Some(">");
    Ok((dt, big))
}

/// Interprets a pickled ndarray.
pub fn ndarray_of(v: &Value) -> Result<PyArray> {
    match v {
        Value::Build { obj, state } => {
            let Value::Reduce { func, .. } = obj.as_ref() else {
                return Err(bad(format!("expected an ndarray, found a {}", obj.kind())));
            };
            if !is_global(func, &MULTIARRAY, "_reconstruct") {
                return Err(bad("expected numpy's _reconstruct"));
            }
            let st = state
                .as_seq()
                .ok_or_else(|| bad("ndarray state is not a tuple"))?;
            // (version, shape, dtype, is_fortran, raw) or, from very old numpy, without version.
            let st = match st.len() {
                5 => &st[1..],
                4 => st,
                n => return Err(bad(format!("ndarray state has {n} items"))),
            };
            let shape = shape_of(&st[0])?;
            let (dtype, big) = dtype_of(&st[1])?;
            let fortran = st[2].as_int().ok_or_else(|| bad("bad fortran flag"))? != 0;
            if dtype == DType::Object {
                let items = st[3]
                    .as_seq()
                    .ok_or_else(|| bad("object array data is not a list"))?
                    .to_vec();
                return objects(shape, items, fortran);
            }
            let raw = bytes_of(&st[3])?;
            build_array(shape, dtype, big, fortran, raw).map(PyArray::Data)
        }
        Value::Reduce { func, args } if is_global(func, &NUMERIC, "_frombuffer") => {
            let a = args.as_seq().unwrap_or(&[]);
            if a.len() != 4 {
                return Err(bad("_frombuffer takes (buffer, dtype, shape, order)"));
            }
            let raw = bytes_of(&a[0])?;
            let (dtype, big) = dtype_of(&a[1])?;
            let shape = shape_of(&a[2])?;
            let fortran = a[3].as_text().as_deref() == Some("F");
            build_array(shape, dtype, big, fortran, raw).map(PyArray::Data)
        }
        Value::Reduce { func, args } if is_global(func, &MULTIARRAY, "scalar") => {
            let a = args.as_seq().unwrap_or(&[]);
            let (dtype, big) = dtype_of(a.first().ok_or_else(|| bad("scalar without dtype"))?)?;
            let raw = bytes_of(a.get(1).ok_or_else(|| bad("scalar without data"))?)?;
            build_array(vec![], dtype, big, false, raw).map(PyArray::Data)
        }
        other => Err(bad(format!(
            "expected an ndarray, found a {}",
            other.kind()
        ))),
    }
}

/// Interprets a pickled ndarray that must hold numbers or strings.
pub fn array_of(v: &Value) -> Result<Array> {
    match ndarray_of(v)? {
        PyArray::Data(a) => Ok(a),
        PyArray::Objects { .. } => Err(bad("expected a numeric array, found an object array")),
    }
}

fn objects(shape: Vec<usize>, items: Vec<Value>, fortran: bool) -> Result<PyArray> {
    let n: usize = shape.iter().product();
    if items.len() != n {
        return Err(bad(format!(
            "object array of shape {shape:?} holds {} items",
            items.len()
        )));
    }
    if fortran && shape.len() > 1 {
        return Err(bad("Fortran-ordered object arrays are not supported"));
    }
    Ok(PyArray::Objects { shape, items })
}

fn shape_of(v: &Value) -> Result<Vec<usize>> {
    let seq = v
        .as_seq()
        .ok_or_else(|| bad("array shape is not a tuple"))?;
    seq.iter()
        .map(|d| {
            d.as_int()
                .and_then(|i| usize::try_from(i).ok())
                .ok_or_else(|| bad("bad array dimension"))
        })
        .collect()
}

fn build_array(
    shape: Vec<usize>,
    dtype: DType,
    big: bool,
    fortran: bool,
    raw: Vec<u8>,
) -> Result<Array> {
    // Re-use the .npy reader so that byte order, Fortran order and size checks are shared.
    let dims = match shape.len() {
        0 => "()".to_string(),
        1 => format!("({},)", shape[0]),
        _ => format!(
            "({})",
            shape
                .iter()
                .map(|d| d.to_string())
                .collect::<Vec<_>>()
                .join(", ")
        ),
    };
    let mut descr = dtype.descr();
    if big {
        descr = descr.replacen('<', ">", 1);
    }
    let header = format!(
        "{{'descr': '{descr}', 'fortran_order': {}, 'shape': {dims}, }}\n",
        if fortran { "True" } else { "False" }
    );
    let mut bytes = b"\x93NUMPY\x02\x00".to_vec();
    bytes.extend_from_slice(&(header.len() as u32).to_le_bytes());
    bytes.extend_from_slice(header.as_bytes());
    let expected = shape
        .iter()
        .try_fold(1usize, |a, d| a.checked_mul(*d))
        .and_then(|n| n.checked_mul(dtype.itemsize()));
    if expected != Some(raw.len()) {
        return Err(bad(format!(
            "array of shape {shape:?} and dtype {} needs {:?} bytes, the pickle holds {}",
            dtype.descr(),
            expected,
            raw.len()
        )));
    }
    bytes.extend_from_slice(&raw);
    crate::npy::read_npy(&bytes)
}

impl Array {
    /// The items of an object array (`.npy` data is then a pickle of the array), read with
    /// the given allow-list. Returns the shape and the items as pickle values.
    pub fn object_items(&self, allow: &AllowList) -> Result<(Vec<usize>, Vec<Value>)> {
        if self.dtype != DType::Object {
            return Err(bad(format!(
                "expected an object array, got dtype {}",
                self.dtype.descr()
            )));
        }
        let v = read_pickle(&self.data, allow)?;
        match ndarray_of(&v)? {
            PyArray::Objects { shape, items } => Ok((shape, items)),
            PyArray::Data(_) => Err(bad("object array pickle holds numeric data")),
        }
    }
}
