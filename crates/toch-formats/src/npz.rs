//! `.npz` archives (a zip of `.npy` members, stored or deflated).

use std::collections::BTreeMap;
use std::io::{Cursor, Read, Write};
use std::path::Path;

use crate::error::{FormatError, Result};
use crate::npy::{Array, read_npy, write_npy};

/// Largest member this reader inflates (guards against zip bombs): 4 GiB.
pub const MAX_MEMBER_BYTES: u64 = 4 << 30;

/// An `.npz` archive read fully into memory: member name (without `.npy`) → array.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Npz {
    arrays: BTreeMap<String, Array>,
}

impl Npz {
    /// An empty archive, for writing.
    pub fn new() -> Npz {
        Npz::default()
    }

    /// Reads an archive from a file.
    pub fn read(path: impl AsRef<Path>) -> Result<Npz> {
        let path = path.as_ref();
        let bytes = std::fs::read(path).map_err(|e| FormatError::Io {
            path: path.display().to_string(),
            error: e,
        })?;
        Self::from_bytes(&bytes).map_err(|e| e.context(path.display()))
    }

    /// Reads an archive from memory.
    pub fn from_bytes(bytes: &[u8]) -> Result<Npz> {
        let mut zip = zip::ZipArchive::new(Cursor::new(bytes))
            .map_err(|e| FormatError::malformed(format!("not a valid .npz (zip) archive: {e}")))?;
        let mut arrays = BTreeMap::new();
        for i in 0..zip.len() {
            let mut member = zip
                .by_index(i)
                .map_err(|e| FormatError::malformed(format!("zip member {i}: {e}")))?;
            if member.is_dir() {
                continue;
            }
            let name = member
                .name()
                .map_err(|e| FormatError::malformed(format!("zip member {i}: {e}")))?
                .to_string();
            let size = member.size();
            if size > MAX_MEMBER_BYTES {
                return Err(FormatError::malformed(format!(
                    "member {name} claims {size} bytes (limit {MAX_MEMBER_BYTES})"
                )));
            }
            let mut data =
                Vec::with_capacity((size as usize).min(bytes.len().saturating_mul(8) + 1024));
            (&mut member)
                .take(size + 1)
                .read_to_end(&mut data)
                .map_err(|e| FormatError::malformed(format!("member {name}: {e}")))?;
            if data.len() as u64 != size {
                return Err(FormatError::malformed(format!(
                    "member {name}: size mismatch ({} bytes read, {size} declared)",
                    data.len()
                )));
            }
            let key = name.strip_suffix(".npy").unwrap_or(&name).to_string();
            let array = read_npy(&data).map_err(|e| e.context(format!("member {key}")))?;
            arrays.insert(key, array);
        }
        Ok(Npz { arrays })
    }

    /// Member names (without `.npy`), sorted.
    pub fn names(&self) -> impl Iterator<Item = &str> {
        self.arrays.keys().map(String::as_str)
    }

    /// A member, if present.
    pub fn get(&self, name: &str) -> Option<&Array> {
        self.arrays.get(name)
    }

    /// A member, or an error naming it.
    pub fn require(&self, name: &str) -> Result<&Array> {
        self.get(name)
            .ok_or_else(|| FormatError::unexpected(format!("missing array `{name}`")))
    }

    /// Adds (or replaces) a member.
    pub fn insert(&mut self, name: impl Into<String>, array: Array) {
        self.arrays.insert(name.into(), array);
    }

    /// Serialises the archive (deflate-compressed members).
    pub fn to_bytes(&self) -> Result<Vec<u8>> {
        let mut zip = zip::ZipWriter::new(Cursor::new(Vec::new()));
        let opts = zip::write::SimpleFileOptions::default()
            .compression_method(zip::CompressionMethod::Deflated)
            .large_file(false);
        for (name, array) in &self.arrays {
            zip.start_file(format!("{name}.npy"), opts)
                .map_err(|e| FormatError::malformed(format!("zip: {e}")))?;
            zip.write_all(&write_npy(array))
                .map_err(|e| FormatError::malformed(format!("zip: {e}")))?;
        }
        let cursor = zip
            .finish()
            .map_err(|e| FormatError::malformed(format!("zip: {e}")))?;
        Ok(cursor.into_inner())
    }

    /// Writes the archive atomically ([`crate::atomic`]).
    pub fn write(&self, path: impl AsRef<Path>) -> Result<()> {
        let path = path.as_ref();
        let bytes = self.to_bytes()?;
        crate::atomic::write_atomic(path, &bytes)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trip_through_a_file() {
        let dir = tempfile::tempdir().unwrap();
        let mut z = Npz::new();
        z.insert(
            "a",
            Array::from_f32(&[2, 2], &[1.0, 2.0, 3.0, 4.0]).unwrap(),
        );
        z.insert("name", Array::from_text("builtin"));
        let p = dir.path().join("x.npz");
        z.write(&p).unwrap();
        let back = Npz::read(&p).unwrap();
        assert_eq!(back, z);
        assert_eq!(back.names().collect::<Vec<_>>(), vec!["a", "name"]);
        assert!(back.require("b").unwrap_err().to_string().contains("`b`"));
        let bytes = std::fs::read(&p).unwrap();
        for cut in [0, 10, bytes.len() / 2, bytes.len() - 1] {
            assert!(Npz::from_bytes(&bytes[..cut]).is_err(), "cut {cut}");
        }
    }
}
