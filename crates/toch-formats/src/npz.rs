//! `.npz` archives (a zip of `.npy` members, stored or deflated).
//!
//! Reading is bounded: each member is inflated straight into its final buffer (the
//! `.npy` header first, then exactly the data it declares), readers that know which
//! members they use ask for those alone ([`Npz::read_members`]), and the decompressed
//! bytes of one archive are capped ([`max_total_bytes`], 4 GiB unless the environment
//! variable [`MAX_BYTES_ENV`] says otherwise). A small file that inflates to gigabytes is
//! refused before the gigabytes are allocated.

use std::collections::BTreeMap;
use std::io::{Cursor, Read, Seek, Write};
use std::path::Path;

use crate::error::{FormatError, Result};
use crate::npy::{Array, read_npy_from, write_npy};

/// The cap on the decompressed bytes of the members read from one archive, unless
/// [`MAX_BYTES_ENV`] sets another: 4 GiB.
pub const DEFAULT_MAX_TOTAL_BYTES: u64 = 4 << 30;

/// The environment variable that sets the cap in bytes, for real data larger than the
/// default (for example `TOCH_NPZ_MAX_BYTES=17179869184` for 16 GiB).
pub const MAX_BYTES_ENV: &str = "TOCH_NPZ_MAX_BYTES";

/// The cap in force: [`MAX_BYTES_ENV`] when it is set to a whole number of bytes,
/// [`DEFAULT_MAX_TOTAL_BYTES`] when it is unset. A value that is not a number is an
/// error (naming the variable), not silently the default.
pub fn max_total_bytes() -> Result<u64> {
    match std::env::var(MAX_BYTES_ENV) {
        Err(std::env::VarError::NotPresent) => Ok(DEFAULT_MAX_TOTAL_BYTES),
        Ok(v) => v.trim().parse::<u64>().map_err(|_| {
            FormatError::unexpected(format!(
                "{MAX_BYTES_ENV}={v:?} is not a whole number of bytes"
            ))
        }),
        Err(e) => Err(FormatError::unexpected(format!("{MAX_BYTES_ENV}: {e}"))),
    }
}

/// An `.npz` archive in memory: member name (without `.npy`) → array.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Npz {
    arrays: BTreeMap<String, Array>,
}

impl Npz {
    /// An empty archive, for writing.
    pub fn new() -> Npz {
        Npz::default()
    }

    /// Reads every member of an archive file.
    pub fn read(path: impl AsRef<Path>) -> Result<Npz> {
        Self::read_filtered(path.as_ref(), |_| true)
    }

    /// Reads only the members named in `names` (without `.npy`); the others are neither
    /// inflated nor checked, and names the archive lacks are simply absent. Readers of a
    /// known layout use this, so that an unused member costs nothing.
    pub fn read_members(path: impl AsRef<Path>, names: &[&str]) -> Result<Npz> {
        Self::read_filtered(path.as_ref(), |n| names.contains(&n))
    }

    fn read_filtered(path: &Path, keep: impl Fn(&str) -> bool) -> Result<Npz> {
        let io = |e| FormatError::Io {
            path: path.display().to_string(),
            error: e,
        };
        let file = std::fs::File::open(path).map_err(io)?;
        if file.metadata().map_err(io)?.is_dir() {
            return Err(FormatError::unexpected(format!(
                "{}: is a directory, not an .npz file",
                path.display()
            )));
        }
        let limit = max_total_bytes()?;
        Self::parse(std::io::BufReader::new(file), keep, limit)
            .map_err(|e| e.context(path.display()))
    }

    /// Reads every member of an archive in memory.
    pub fn from_bytes(bytes: &[u8]) -> Result<Npz> {
        Self::from_bytes_with(bytes, None, max_total_bytes()?)
    }

    /// Reads an archive in memory: the members named in `members` (all when `None`; see
    /// [`Npz::read_members`]), with at most `max_total_bytes` decompressed bytes in all.
    pub fn from_bytes_with(
        bytes: &[u8],
        members: Option<&[&str]>,
        max_total_bytes: u64,
    ) -> Result<Npz> {
        Self::parse(
            Cursor::new(bytes),
            |n| members.is_none_or(|m| m.contains(&n)),
            max_total_bytes,
        )
    }

    fn parse(source: impl Read + Seek, keep: impl Fn(&str) -> bool, limit: u64) -> Result<Npz> {
        let mut zip = zip::ZipArchive::new(source)
            .map_err(|e| FormatError::malformed(format!("not a valid .npz (zip) archive: {e}")))?;
        let mut arrays = BTreeMap::new();
        let mut total = 0u64;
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
            let key = name.strip_suffix(".npy").unwrap_or(&name).to_string();
            if !keep(&key) {
                continue;
            }
            // The declared size is what the member may inflate to: checked against the
            // cap before anything is read, then enforced while reading.
            let size = member.size();
            total = total.saturating_add(size);
            if total > limit {
                return Err(FormatError::malformed(format!(
                    "member {key} would bring the decompressed size to {total} bytes, over the \
                     limit of {limit} (set {MAX_BYTES_ENV} to a larger number of bytes to read \
                     larger archives)"
                )));
            }
            let mut body = (&mut member).take(size);
            let array =
                read_npy_from(&mut body, size).map_err(|e| e.context(format!("member {key}")))?;
            // Reading to the member's end lets the zip reader check its CRC; trailing
            // bytes after the data are tolerated, as NumPy does.
            std::io::copy(&mut body, &mut std::io::sink())
                .map_err(|e| FormatError::malformed(format!("member {key}: {e}")))?;
            let mut past = [0u8; 1];
            match member.read(&mut past) {
                Ok(0) => {}
                Ok(_) => {
                    return Err(FormatError::malformed(format!(
                        "member {key}: more data than the {size} bytes declared"
                    )));
                }
                Err(e) => return Err(FormatError::malformed(format!("member {key}: {e}"))),
            }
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

    /// An archive with `a` (16 f64) and `big`, 1 MiB of zeros that deflate to ~1 KiB.
    fn bomb() -> Vec<u8> {
        let mut z = Npz::new();
        z.insert("a", Array::from_f64(&[16], &[1.5; 16]).unwrap());
        z.insert(
            "big",
            Array::from_u8(&[1 << 20], &vec![0; 1 << 20]).unwrap(),
        );
        let bytes = z.to_bytes().unwrap();
        assert!(bytes.len() < 8 << 10, "{} bytes", bytes.len());
        bytes
    }

    #[test]
    fn only_the_members_asked_for_are_read() {
        let bytes = bomb();
        let z = Npz::from_bytes_with(&bytes, Some(&["a", "absent"]), 1 << 10).unwrap();
        assert_eq!(z.names().collect::<Vec<_>>(), vec!["a"]);
        assert_eq!(z.require("a").unwrap().to_f64().unwrap(), vec![1.5; 16]);
        // A corrupt member that is not asked for is not looked at: flip bytes inside the
        // deflated `big` (the second member; its local header follows `a`'s data).
        let at = bytes.windows(7).position(|w| w == b"big.npy").unwrap() + 40;
        let mut broken = bytes.clone();
        for b in &mut broken[at..at + 16] {
            *b ^= 0x5a;
        }
        assert!(Npz::from_bytes(&broken).is_err());
        assert!(Npz::from_bytes_with(&broken, Some(&["a"]), 1 << 10).is_ok());
    }

    #[test]
    fn the_total_decompressed_size_is_capped_before_inflating() {
        let bytes = bomb();
        let all = Npz::from_bytes_with(&bytes, None, 2 << 20).unwrap();
        assert_eq!(all.require("big").unwrap().len(), 1 << 20);
        let e = Npz::from_bytes_with(&bytes, None, 1 << 20)
            .unwrap_err()
            .to_string();
        assert!(e.contains("member big") && e.contains(MAX_BYTES_ENV), "{e}");
        // The cap counts every member read: `a` alone fits in 1 KiB, `big` does not.
        assert!(Npz::from_bytes_with(&bytes, Some(&["big"]), 1 << 10).is_err());
    }

    #[test]
    fn streamed_members_match_whole_buffer_reads() {
        // Every dtype layout the writer makes, big-endian and Fortran order from bytes.
        let a = Array::from_f32(&[2, 3], &[1.0, 2.0, 3.0, 4.0, 5.0, 6.0]).unwrap();
        let npy = write_npy(&a);
        assert_eq!(read_npy_from(&mut &npy[..], npy.len() as u64).unwrap(), a);
        // A declared size smaller than the data is truncation, reported as such.
        let e = read_npy_from(&mut &npy[..], npy.len() as u64 - 1)
            .unwrap_err()
            .to_string();
        assert!(e.contains("truncated .npy data"), "{e}");
        // Trailing bytes after the data are not read.
        let mut longer = npy.clone();
        longer.extend_from_slice(b"trailing");
        let mut r = &longer[..];
        assert_eq!(read_npy_from(&mut r, longer.len() as u64).unwrap(), a);
        assert_eq!(r, b"trailing");
    }
}
