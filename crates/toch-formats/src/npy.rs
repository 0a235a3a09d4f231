//! `.npy` arrays: reading (any numeric dtype, either byte order, C or Fortran order,
//! unicode and bytes strings, object arrays as raw pickles) and writing (little-endian, C).

use std::io::Read;

use crate::error::{FormatError, Result};

/// Element type of an array. Numeric data is held little-endian after reading.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DType {
    /// `?` / `b1`.
    Bool,
    /// Signed integers of 1, 2, 4 or 8 bytes.
    Int(u8),
    /// Unsigned integers of 1, 2, 4 or 8 bytes.
    UInt(u8),
    /// Floats of 4 or 8 bytes.
    Float(u8),
    /// Fixed-width UTF-32 strings of this many characters (`<U7`).
    Unicode(usize),
    /// Fixed-width byte strings of this many bytes (`|S7`).
    Bytes(usize),
    /// Python objects (`|O`); the data is a pickle, kept raw.
    Object,
}

impl DType {
    /// Bytes per element (0 for objects).
    pub fn itemsize(&self) -> usize {
        match *self {
            DType::Bool => 1,
            DType::Int(n) | DType::UInt(n) | DType::Float(n) => n as usize,
            DType::Unicode(n) => 4 * n,
            DType::Bytes(n) => n,
            DType::Object => 0,
        }
    }

    /// Parses a NumPy type string such as `<f8`, `|u1`, `>i4`, `<U5`, `|O`. Returns the
    /// type and whether the data is big-endian.
    pub fn parse(descr: &str) -> Result<(DType, bool)> {
        let bad = || FormatError::malformed(format!("unsupported dtype {descr:?}"));
        // Every valid type string is ASCII; checking first keeps the byte slicing below
        // on character boundaries.
        if !descr.is_ascii() {
            return Err(bad());
        }
        let (order, code) = match descr.chars().next() {
            Some(c @ ('<' | '>' | '|' | '=')) => (c, &descr[1..]),
            _ => ('=', descr),
        };
        let big = order == '>';
        let (kind, size) = code.split_at(code.len().min(1));
        let n: usize = if size.is_empty() {
            0
        } else {
            size.parse().map_err(|_| bad())?
        };
        if code == "?" || code == "b1" {
            return Ok((DType::Bool, big));
        }
        let dt = match (kind, n) {
            ("i", 1 | 2 | 4 | 8) => DType::Int(n as u8),
            ("u", 1 | 2 | 4 | 8) => DType::UInt(n as u8),
            ("f", 4 | 8) => DType::Float(n as u8),
            ("U", _) => DType::Unicode(n),
            ("S", _) | ("a", _) => DType::Bytes(n),
            ("O", 0 | 8) => DType::Object,
            _ => return Err(bad()),
        };
        Ok((dt, big))
    }

    /// The little-endian NumPy type string.
    pub fn descr(&self) -> String {
        match *self {
            DType::Bool => "|b1".into(),
            DType::Int(1) => "|i1".into(),
            DType::UInt(1) => "|u1".into(),
            DType::Int(n) => format!("<i{n}"),
            DType::UInt(n) => format!("<u{n}"),
            DType::Float(n) => format!("<f{n}"),
            DType::Unicode(n) => format!("<U{n}"),
            DType::Bytes(n) => format!("|S{n}"),
            DType::Object => "|O".into(),
        }
    }
}

/// An n-dimensional array: shape, dtype and C-order little-endian bytes. Object arrays
/// hold their pickle stream in `data`.
#[derive(Debug, Clone, PartialEq)]
pub struct Array {
    /// Element type.
    pub dtype: DType,
    /// Dimensions (empty for a 0-d scalar).
    pub shape: Vec<usize>,
    /// Element bytes, C order, little-endian.
    pub data: Vec<u8>,
}

impl Array {
    /// Number of elements.
    pub fn len(&self) -> usize {
        self.shape.iter().product()
    }

    /// True when the array has no elements.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// A float64 array.
    pub fn from_f64(shape: &[usize], values: &[f64]) -> Result<Array> {
        Self::from_le(
            shape,
            DType::Float(8),
            values.iter().flat_map(|v| v.to_le_bytes()),
            values.len(),
        )
    }

    /// A float32 array.
    pub fn from_f32(shape: &[usize], values: &[f32]) -> Result<Array> {
        Self::from_le(
            shape,
            DType::Float(4),
            values.iter().flat_map(|v| v.to_le_bytes()),
            values.len(),
        )
    }

    /// An int64 array.
    pub fn from_i64(shape: &[usize], values: &[i64]) -> Result<Array> {
        Self::from_le(
            shape,
            DType::Int(8),
            values.iter().flat_map(|v| v.to_le_bytes()),
            values.len(),
        )
    }

    /// An int32 array.
    pub fn from_i32(shape: &[usize], values: &[i32]) -> Result<Array> {
        Self::from_le(
            shape,
            DType::Int(4),
            values.iter().flat_map(|v| v.to_le_bytes()),
            values.len(),
        )
    }

    /// A uint8 array.
    pub fn from_u8(shape: &[usize], values: &[u8]) -> Result<Array> {
        Self::from_le(shape, DType::UInt(1), values.iter().copied(), values.len())
    }

    /// A 0-d unicode string array (what `np.savez` stores for a Python `str`).
    pub fn from_text(text: &str) -> Array {
        let chars: Vec<char> = text.chars().collect();
        Array {
            dtype: DType::Unicode(chars.len().max(1)),
            shape: vec![],
            data: if chars.is_empty() {
                vec![0; 4]
            } else {
                chars
                    .iter()
                    .flat_map(|c| (*c as u32).to_le_bytes())
                    .collect()
            },
        }
    }

    fn from_le(
        shape: &[usize],
        dtype: DType,
        bytes: impl Iterator<Item = u8>,
        n: usize,
    ) -> Result<Array> {
        let expected: usize = shape.iter().product();
        if expected != n {
            return Err(FormatError::unexpected(format!(
                "shape {shape:?} holds {expected} elements, {n} given"
            )));
        }
        Ok(Array {
            dtype,
            shape: shape.to_vec(),
            data: bytes.collect(),
        })
    }

    /// The elements as f64 (any numeric or bool dtype; integers above 2⁵³ lose precision).
    pub fn to_f64(&self) -> Result<Vec<f64>> {
        let d = &self.data;
        let chunks = |n: usize| d.chunks_exact(n);
        Ok(match self.dtype {
            DType::Float(8) => chunks(8)
                .map(|c| f64::from_le_bytes(c.try_into().unwrap()))
                .collect(),
            DType::Float(4) => chunks(4)
                .map(|c| f32::from_le_bytes(c.try_into().unwrap()) as f64)
                .collect(),
            DType::Int(_) | DType::UInt(_) | DType::Bool => {
                self.to_i64()?.into_iter().map(|v| v as f64).collect()
            }
            other => {
                return Err(FormatError::unexpected(format!(
                    "expected a numeric array, got dtype {}",
                    other.descr()
                )));
            }
        })
    }

    /// The elements as f32 (through f64 for non-f32 dtypes).
    pub fn to_f32(&self) -> Result<Vec<f32>> {
        if self.dtype == DType::Float(4) {
            return Ok(self
                .data
                .chunks_exact(4)
                .map(|c| f32::from_le_bytes(c.try_into().unwrap()))
                .collect());
        }
        Ok(self.to_f64()?.into_iter().map(|v| v as f32).collect())
    }

    /// The elements as i64 (integer or bool dtypes; floats are refused).
    pub fn to_i64(&self) -> Result<Vec<i64>> {
        let d = &self.data;
        let v: Vec<i64> = match self.dtype {
            DType::Bool | DType::UInt(1) => d.iter().map(|b| *b as i64).collect(),
            DType::Int(1) => d.iter().map(|b| *b as i8 as i64).collect(),
            DType::Int(2) => d
                .chunks_exact(2)
                .map(|c| i16::from_le_bytes([c[0], c[1]]) as i64)
                .collect(),
            DType::UInt(2) => d
                .chunks_exact(2)
                .map(|c| u16::from_le_bytes([c[0], c[1]]) as i64)
                .collect(),
            DType::Int(4) => d
                .chunks_exact(4)
                .map(|c| i32::from_le_bytes(c.try_into().unwrap()) as i64)
                .collect(),
            DType::UInt(4) => d
                .chunks_exact(4)
                .map(|c| u32::from_le_bytes(c.try_into().unwrap()) as i64)
                .collect(),
            DType::Int(8) => d
                .chunks_exact(8)
                .map(|c| i64::from_le_bytes(c.try_into().unwrap()))
                .collect(),
            DType::UInt(8) => d
                .chunks_exact(8)
                .map(|c| {
                    let u = u64::from_le_bytes(c.try_into().unwrap());
                    // The MANO root-parent sentinel is 2^32 − 1 or 2^64 − 1; keep it visible.
                    if u > i64::MAX as u64 { -1 } else { u as i64 }
                })
                .collect(),
            other => {
                return Err(FormatError::unexpected(format!(
                    "expected an integer array, got dtype {}",
                    other.descr()
                )));
            }
        };
        Ok(v)
    }

    /// The text of a 0-d (or one-element) unicode or bytes array.
    pub fn to_text(&self) -> Result<String> {
        if self.len() != 1 {
            return Err(FormatError::unexpected(format!(
                "expected a single string, got shape {:?}",
                self.shape
            )));
        }
        match self.dtype {
            DType::Unicode(_) => {
                let mut s = String::new();
                for c in self.data.chunks_exact(4) {
                    let u = u32::from_le_bytes(c.try_into().unwrap());
                    if u == 0 {
                        break;
                    }
                    s.push(char::from_u32(u).ok_or_else(|| {
                        FormatError::malformed(format!("invalid code point {u:#x} in a string"))
                    })?);
                }
                Ok(s)
            }
            DType::Bytes(_) => {
                let end = self
                    .data
                    .iter()
                    .position(|b| *b == 0)
                    .unwrap_or(self.data.len());
                Ok(self.data[..end].iter().map(|b| *b as char).collect())
            }
            other => Err(FormatError::unexpected(format!(
                "expected a string, got dtype {}",
                other.descr()
            ))),
        }
    }

    /// Checks the shape, for loaders that want a clear message.
    pub fn expect_shape(&self, shape: &[usize]) -> Result<&Self> {
        if self.shape != shape {
            return Err(FormatError::unexpected(format!(
                "expected shape {shape:?}, got {:?}",
                self.shape
            )));
        }
        Ok(self)
    }
}

/// Parses a `.npy` byte stream.
pub fn read_npy(bytes: &[u8]) -> Result<Array> {
    read_npy_from(&mut &bytes[..], bytes.len() as u64)
}

/// Parses a `.npy` stream of at most `max_bytes` bytes from a reader, allocating only
/// the final buffer: the header is read first, so the data goes straight into an array
/// of exactly the declared size (nothing is held twice), and a header declaring more than
/// `max_bytes` is refused before anything is allocated. Bytes after the data are not read.
pub fn read_npy_from(reader: &mut impl Read, max_bytes: u64) -> Result<Array> {
    let truncated = |what: &str| FormatError::malformed(format!("truncated .npy {what}"));
    let mut lead = [0u8; 10];
    if max_bytes < 10 || reader.read_exact(&mut lead).is_err() || &lead[..6] != b"\x93NUMPY" {
        return Err(FormatError::malformed("not an .npy stream (bad magic)"));
    }
    let (header_len, start) = match lead[6] {
        1 => (u16::from_le_bytes([lead[8], lead[9]]) as u64, 10u64),
        2 | 3 => {
            let mut more = [0u8; 2];
            reader
                .read_exact(&mut more)
                .map_err(|_| truncated("header"))?;
            (
                u32::from_le_bytes([lead[8], lead[9], more[0], more[1]]) as u64,
                12,
            )
        }
        v => {
            return Err(FormatError::malformed(format!(
                "unsupported .npy version {v}"
            )));
        }
    };
    if start + header_len > max_bytes {
        return Err(truncated("header"));
    }
    let mut header = vec![0u8; header_len as usize];
    reader
        .read_exact(&mut header)
        .map_err(|_| truncated("header"))?;
    let header = std::str::from_utf8(&header)
        .map_err(|_| FormatError::malformed(".npy header is not text"))?;
    let (descr, fortran, shape) = parse_header(header)?;
    let (dtype, big) = DType::parse(&descr)?;
    let available = max_bytes - start - header_len;
    if dtype == DType::Object {
        let mut data = Vec::new();
        reader
            .take(available)
            .read_to_end(&mut data)
            .map_err(|e| FormatError::malformed(format!(".npy object data: {e}")))?;
        return Ok(Array { dtype, shape, data });
    }
    let n = shape
        .iter()
        .try_fold(1usize, |a, d| a.checked_mul(*d))
        .ok_or_else(|| FormatError::malformed(format!("shape {shape:?} overflows")))?;
    let size = dtype.itemsize();
    // Zero-byte items would let a tiny file declare any number of elements (found by
    // fuzzing); NumPy itself stores empty strings as one-character items.
    if size == 0 && n > 0 {
        return Err(FormatError::malformed(format!(
            "{descr} items have zero bytes but shape {shape:?} declares {n} of them"
        )));
    }
    let need = n
        .checked_mul(size)
        .ok_or_else(|| FormatError::malformed(format!("shape {shape:?} overflows")))?;
    let short = |present: u64| {
        FormatError::malformed(format!(
            "truncated .npy data: shape {shape:?} of {descr} needs {need} bytes, {present} present"
        ))
    };
    if need as u64 > available {
        return Err(short(available));
    }
    let mut data = vec![0u8; need];
    let mut filled = 0;
    while filled < need {
        match reader.read(&mut data[filled..]) {
            Ok(0) => return Err(short(filled as u64)),
            Ok(k) => filled += k,
            Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
            Err(e) => return Err(FormatError::malformed(format!(".npy data: {e}"))),
        }
    }
    let swap_unit = match dtype {
        DType::Unicode(_) => 4,
        DType::Bytes(_) | DType::Bool => 1,
        _ => size,
    };
    if big && swap_unit > 1 {
        for c in data.chunks_exact_mut(swap_unit) {
            c.reverse();
        }
    }
    if fortran && shape.len() > 1 {
        data = fortran_to_c(&data, &shape, size);
    }
    Ok(Array { dtype, shape, data })
}

fn fortran_to_c(data: &[u8], shape: &[usize], size: usize) -> Vec<u8> {
    let n: usize = shape.iter().product();
    let mut out = vec![0u8; data.len()];
    let nd = shape.len();
    let mut idx = vec![0usize; nd];
    for c_flat in 0..n {
        // idx = multi-index of c_flat in C order; f_flat its Fortran position.
        let mut rem = c_flat;
        for d in (0..nd).rev() {
            idx[d] = rem % shape[d];
            rem /= shape[d];
        }
        let mut f_flat = 0;
        for d in (0..nd).rev() {
            f_flat = f_flat * shape[d] + idx[d];
        }
        out[c_flat * size..(c_flat + 1) * size]
            .copy_from_slice(&data[f_flat * size..(f_flat + 1) * size]);
    }
    out
}

/// Parses the header dict literal: `{'descr': '<f8', 'fortran_order': False, 'shape': (3, 4), }`.
fn parse_header(h: &str) -> Result<(String, bool, Vec<usize>)> {
    let bad = |what: &str| FormatError::malformed(format!(".npy header: {what} in {h:?}"));
    let field = |key: &str| -> Result<&str> {
        let k = h
            .find(&format!("'{key}'"))
            .ok_or_else(|| bad(&format!("no '{key}'")))?;
        let rest = &h[k + key.len() + 2..];
        let colon = rest.find(':').ok_or_else(|| bad("no ':'"))?;
        Ok(rest[colon + 1..].trim_start())
    };
    let d = field("descr")?;
    let quote = d
        .chars()
        .next()
        .filter(|c| *c == '\'' || *c == '"')
        .ok_or_else(|| bad("descr is not a string (structured dtypes are not supported)"))?;
    let close = d[1..]
        .find(quote)
        .ok_or_else(|| bad("unterminated descr"))?;
    let descr = d[1..1 + close].to_string();
    let f = field("fortran_order")?;
    let fortran = if f.starts_with("True") {
        true
    } else if f.starts_with("False") {
        false
    } else {
        return Err(bad("bad fortran_order"));
    };
    let s = field("shape")?;
    if !s.starts_with('(') {
        return Err(bad("shape is not a tuple"));
    }
    let close = s.find(')').ok_or_else(|| bad("unterminated shape"))?;
    let shape = s[1..close]
        .split(',')
        .map(str::trim)
        .filter(|t| !t.is_empty())
        .map(|t| {
            t.trim_end_matches('L')
                .parse::<usize>()
                .map_err(|_| bad("bad shape entry"))
        })
        .collect::<Result<Vec<_>>>()?;
    Ok((descr, fortran, shape))
}

/// Serialises an array as `.npy` (format 1.0; 2.0 when the header needs it).
pub fn write_npy(a: &Array) -> Vec<u8> {
    let shape = match a.shape.len() {
        0 => "()".to_string(),
        1 => format!("({},)", a.shape[0]),
        _ => format!(
            "({})",
            a.shape
                .iter()
                .map(|d| d.to_string())
                .collect::<Vec<_>>()
                .join(", ")
        ),
    };
    let mut header = format!(
        "{{'descr': '{}', 'fortran_order': False, 'shape': {shape}, }}",
        a.dtype.descr()
    );
    let v1 = header.len() + 11 < 65536;
    let prefix = if v1 { 10 } else { 12 };
    let total = (prefix + header.len() + 1).div_ceil(64) * 64;
    header.push_str(&" ".repeat(total - prefix - header.len() - 1));
    header.push('\n');
    let mut out = Vec::with_capacity(total + a.data.len());
    out.extend_from_slice(b"\x93NUMPY");
    if v1 {
        out.extend_from_slice(&[1, 0]);
        out.extend_from_slice(&(header.len() as u16).to_le_bytes());
    } else {
        out.extend_from_slice(&[2, 0]);
        out.extend_from_slice(&(header.len() as u32).to_le_bytes());
    }
    out.extend_from_slice(header.as_bytes());
    out.extend_from_slice(&a.data);
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn non_ascii_type_strings_are_errors() {
        // Found by fuzzing: a multi-byte character after the byte-order mark.
        for descr in ["\u{219}4", "<\u{97}", "\u{97}"] {
            assert!(DType::parse(descr).is_err(), "{descr:?}");
        }
        assert_eq!(DType::parse("<f8").unwrap(), (DType::Float(8), false));
    }

    #[test]
    fn zero_byte_items_cannot_declare_elements() {
        // Found by fuzzing: `<U0` with a shape of 2^40 elements in a 130-byte file.
        let header = "{'descr': '<U0', 'fortran_order': False, 'shape': (1, 1099511627776), }";
        let mut b = b"\x93NUMPY\x01\x00".to_vec();
        b.extend_from_slice(&(header.len() as u16).to_le_bytes());
        b.extend_from_slice(header.as_bytes());
        let e = read_npy(&b).unwrap_err().to_string();
        assert!(e.contains("zero bytes"), "{e}");
    }

    #[test]
    fn round_trip_and_conversions() {
        let a = Array::from_f64(&[2, 3], &[1.0, 2.0, 3.0, 4.0, 5.0, 6.5]).unwrap();
        let b = read_npy(&write_npy(&a)).unwrap();
        assert_eq!(a, b);
        assert_eq!(b.to_f32().unwrap()[5], 6.5);
        let s = Array::from_text("male");
        assert_eq!(read_npy(&write_npy(&s)).unwrap().to_text().unwrap(), "male");
        let i = Array::from_i32(&[3], &[-1, 0, 7]).unwrap();
        assert_eq!(
            read_npy(&write_npy(&i)).unwrap().to_i64().unwrap(),
            vec![-1, 0, 7]
        );
        assert!(i.to_text().is_err());
        assert!(Array::from_f64(&[2, 2], &[1.0]).is_err());
    }

    #[test]
    fn fortran_and_big_endian() {
        // np.asfortranarray(np.arange(6, dtype='>i4').reshape(2, 3))
        let mut bytes = b"\x93NUMPY\x01\x00".to_vec();
        let header = "{'descr': '>i4', 'fortran_order': True, 'shape': (2, 3), }";
        let mut h = header.to_string();
        while !(10 + h.len() + 1).is_multiple_of(64) {
            h.push(' ');
        }
        h.push('\n');
        bytes.extend_from_slice(&(h.len() as u16).to_le_bytes());
        bytes.extend_from_slice(h.as_bytes());
        for v in [0i32, 3, 1, 4, 2, 5] {
            bytes.extend_from_slice(&v.to_be_bytes());
        }
        let a = read_npy(&bytes).unwrap();
        assert_eq!(a.shape, vec![2, 3]);
        assert_eq!(a.to_i64().unwrap(), vec![0, 1, 2, 3, 4, 5]);
    }

    #[test]
    fn broken_streams_are_errors() {
        let good = write_npy(&Array::from_f64(&[4], &[1.0, 2.0, 3.0, 4.0]).unwrap());
        for cut in [0, 5, 9, 20, good.len() - 1] {
            assert!(read_npy(&good[..cut]).is_err(), "cut {cut}");
        }
        let huge = String::from_utf8_lossy(&good).replace("(4,)", "(99999999999,)");
        assert!(read_npy(huge.as_bytes()).is_err());
        let overflow =
            String::from_utf8_lossy(&good).replace("(4,)        ", "(18446744073709551615, 4)");
        assert!(read_npy(overflow.as_bytes()).is_err());
        assert!(DType::parse("<c16").is_err());
    }
}
