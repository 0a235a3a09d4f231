//! Writing an output file so that a reader never sees half of it and a crash never loses
//! the old one: the one place every writer of the workspace goes through.
//!
//! A regular file (or a path that does not exist yet) is written to a temporary file
//! beside it, `.NAME.PID.N.tmp`, synced and renamed over it. Anything else is never
//! renamed over: a FIFO or a character device (`/dev/stdout`, `/dev/null`) is written in
//! place, since that is plainly what was meant; a directory, a socket or a block device is
//! refused. A symbolic link is followed, so its target is replaced and the link kept.
//!
//! Temporary files of runs that died (their process no longer exists) are removed when
//! the next write to the same name starts; the listing helpers of the other crates skip
//! names that start with a dot, so such a file is never read as data.

use std::fs;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};

use crate::error::{FormatError, Result};

/// What an existing output path is, as far as writing it goes.
enum Target {
    /// A regular file or nothing yet: written atomically.
    Replace(PathBuf),
    /// A FIFO or a character device: written in place.
    InPlace(PathBuf),
}

fn io_error(path: &Path, error: std::io::Error) -> FormatError {
    FormatError::Io {
        path: path.display().to_string(),
        error,
    }
}

/// Classifies `path`: follows symbolic links, refuses what must not be written.
fn target(path: &Path) -> Result<Target> {
    let resolved = match fs::symlink_metadata(path) {
        Ok(m) if m.file_type().is_symlink() => fs::canonicalize(path).map_err(|e| {
            io_error(
                path,
                std::io::Error::new(
                    e.kind(),
                    format!("a symbolic link that cannot be followed ({e})"),
                ),
            )
        })?,
        _ => path.to_path_buf(),
    };
    let meta = match fs::metadata(&resolved) {
        Ok(m) => m,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(Target::Replace(resolved)),
        Err(e) => return Err(io_error(path, e)),
    };
    let ft = meta.file_type();
    if ft.is_file() {
        return Ok(Target::Replace(resolved));
    }
    if ft.is_dir() {
        return Err(io_error(
            path,
            std::io::Error::other("is a directory; give the output a file name"),
        ));
    }
    #[cfg(unix)]
    {
        use std::os::unix::fs::FileTypeExt;
        if ft.is_fifo() || ft.is_char_device() {
            return Ok(Target::InPlace(resolved));
        }
        let what = if ft.is_socket() {
            "a socket"
        } else if ft.is_block_device() {
            "a block device"
        } else {
            "not a regular file"
        };
        Err(io_error(
            path,
            std::io::Error::other(format!("is {what}; refusing to write over it")),
        ))
    }
    #[cfg(not(unix))]
    Err(io_error(
        path,
        std::io::Error::other("is not a regular file; refusing to write over it"),
    ))
}

/// Distinguishes the temporary files of one process's threads and calls.
static COUNTER: AtomicU64 = AtomicU64::new(0);

/// The temporary file for `path` (a regular file's path): `.NAME.PID.N.tmp` beside it.
fn temp_path(path: &Path) -> PathBuf {
    let name = file_name(path);
    let n = COUNTER.fetch_add(1, Ordering::Relaxed);
    path.with_file_name(format!(".{name}.{}.{n}.tmp", std::process::id()))
}

fn file_name(path: &Path) -> String {
    path.file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_else(|| "out".into())
}

/// Whether process `pid` may still be running (so its temporary files may be in use).
fn alive(pid: u32, modified: Option<std::time::SystemTime>) -> bool {
    if pid == std::process::id() {
        return true;
    }
    if cfg!(target_os = "linux") {
        return Path::new("/proc").join(pid.to_string()).exists();
    }
    // Elsewhere no portable check: a day without change is taken as dead.
    modified
        .and_then(|m| m.elapsed().ok())
        .is_none_or(|age| age.as_secs() < 24 * 3600)
}

/// Removes the temporary files that writes of `path` by dead processes left behind;
/// returns how many. Names of this module's forms (`.NAME.PID.tmp`, `.NAME.PID.N.tmp`,
/// `.NAME.PID.ThreadIdN.tmp`) only; nothing else is touched.
pub fn remove_stale_temporaries(path: &Path) -> usize {
    let name = file_name(path);
    let dir = match path.parent() {
        Some(d) if !d.as_os_str().is_empty() => d.to_path_buf(),
        _ => PathBuf::from("."),
    };
    let Ok(entries) = fs::read_dir(&dir) else {
        return 0;
    };
    let prefix = format!(".{name}.");
    let mut removed = 0;
    for entry in entries.flatten() {
        let file = entry.file_name().to_string_lossy().into_owned();
        let Some(rest) = file
            .strip_prefix(&prefix)
            .and_then(|r| r.strip_suffix(".tmp"))
        else {
            continue;
        };
        let Some(Ok(pid)) = rest.split('.').next().map(str::parse::<u32>) else {
            continue;
        };
        let Ok(meta) = entry.metadata() else {
            continue;
        };
        if meta.is_file()
            && !alive(pid, meta.modified().ok())
            && fs::remove_file(entry.path()).is_ok()
        {
            removed += 1;
        }
    }
    removed
}

/// Replaces `path` by what `write` puts into the file it is given (a temporary file
/// beside `path`, or `path` itself for a FIFO or a character device): see the module
/// documentation. On error the temporary file is removed and `path` is untouched.
pub fn replace_file(path: &Path, write: impl FnOnce(&Path) -> std::io::Result<()>) -> Result<()> {
    match target(path)? {
        Target::InPlace(p) => write(&p).map_err(|e| io_error(path, e)),
        Target::Replace(p) => {
            remove_stale_temporaries(&p);
            let tmp = temp_path(&p);
            let result = (|| {
                write(&tmp)?;
                fs::File::open(&tmp)?.sync_all()?;
                fs::rename(&tmp, &p)
            })();
            if let Err(e) = result {
                let _ = fs::remove_file(&tmp);
                return Err(io_error(path, e));
            }
            Ok(())
        }
    }
}

/// [`replace_file`] with the contents streamed by `write` (buffered).
pub fn write_atomic_with(
    path: &Path,
    write: impl FnOnce(&mut dyn Write) -> std::io::Result<()>,
) -> Result<()> {
    replace_file(path, |p| {
        let mut w = BufWriter::new(fs::File::create(p)?);
        write(&mut w)?;
        w.flush()
    })
}

/// [`replace_file`] with `bytes` as the contents.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    replace_file(path, |p| fs::File::create(p)?.write_all(bytes))
}

/// Checks, before any work, that `path` can be written: it is not a directory, socket or
/// block device, and its folder exists and accepts a new file (probed with a temporary
/// file that is removed at once).
pub fn check_writable(path: &Path) -> Result<()> {
    let Target::Replace(p) = target(path)? else {
        return Ok(());
    };
    let dir = match p.parent() {
        Some(d) if !d.as_os_str().is_empty() => d.to_path_buf(),
        _ => PathBuf::from("."),
    };
    if !dir.is_dir() {
        return Err(io_error(
            path,
            std::io::Error::new(
                std::io::ErrorKind::NotFound,
                format!("the folder {} does not exist", dir.display()),
            ),
        ));
    }
    let probe = temp_path(&p);
    fs::File::create(&probe).map_err(|e| {
        io_error(
            path,
            std::io::Error::new(e.kind(), format!("cannot write in {} ({e})", dir.display())),
        )
    })?;
    let _ = fs::remove_file(&probe);
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn names(dir: &Path) -> Vec<String> {
        let mut v: Vec<String> = fs::read_dir(dir)
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .collect();
        v.sort();
        v
    }

    #[test]
    fn replaces_regular_files_and_leaves_no_temporary() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("a.bin");
        write_atomic(&p, b"one").unwrap();
        write_atomic(&p, b"two").unwrap();
        assert_eq!(fs::read(&p).unwrap(), b"two");
        assert_eq!(names(dir.path()), vec!["a.bin"]);
        // A failing writer leaves the old contents and no temporary file.
        let e = write_atomic_with(&p, |_| Err(std::io::Error::other("boom")));
        assert!(e.unwrap_err().to_string().contains("boom"));
        assert_eq!(fs::read(&p).unwrap(), b"two");
        assert_eq!(names(dir.path()), vec!["a.bin"]);
    }

    #[test]
    fn stale_temporaries_of_dead_processes_are_removed() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("x.npz");
        // A PID above Linux's maximum (4,194,304) cannot be running.
        let dead = [".x.npz.999999999.tmp", ".x.npz.999999999.3.tmp"];
        let keep = [
            format!(".x.npz.{}.7.tmp", std::process::id()),
            ".y.npz.999999999.tmp".to_string(),
            ".x.npz.notapid.tmp".to_string(),
        ];
        for n in dead
            .iter()
            .map(|s| s.to_string())
            .chain(keep.iter().cloned())
        {
            fs::write(dir.path().join(n), b"half").unwrap();
        }
        write_atomic(&p, b"data").unwrap();
        let left = names(dir.path());
        if cfg!(target_os = "linux") {
            for d in dead {
                assert!(!left.contains(&d.to_string()), "{left:?}");
            }
        }
        for k in &keep {
            assert!(left.contains(k), "{left:?}");
        }
    }

    #[cfg(unix)]
    #[test]
    fn devices_fifos_directories_and_links() {
        let dir = tempfile::tempdir().unwrap();
        // A directory is refused, untouched.
        let sub = dir.path().join("sub");
        fs::create_dir(&sub).unwrap();
        let e = write_atomic(&sub, b"x").unwrap_err().to_string();
        assert!(e.contains("is a directory"), "{e}");
        assert!(sub.is_dir());
        assert!(check_writable(&sub).is_err());
        // A character device is written in place and stays a device.
        let null = Path::new("/dev/null");
        if null.exists() {
            write_atomic(null, b"discarded").unwrap();
            check_writable(null).unwrap();
            use std::os::unix::fs::FileTypeExt;
            assert!(fs::metadata(null).unwrap().file_type().is_char_device());
        }
        // A link to a file: the target is replaced, the link kept.
        let real = dir.path().join("real.txt");
        fs::write(&real, b"old").unwrap();
        let link = dir.path().join("link.txt");
        std::os::unix::fs::symlink(&real, &link).unwrap();
        write_atomic(&link, b"new").unwrap();
        assert!(
            fs::symlink_metadata(&link)
                .unwrap()
                .file_type()
                .is_symlink()
        );
        assert_eq!(fs::read(&real).unwrap(), b"new");
        // A socket is refused.
        let sock = dir.path().join("s.sock");
        let _listener = std::os::unix::net::UnixListener::bind(&sock).unwrap();
        let e = write_atomic(&sock, b"x").unwrap_err().to_string();
        assert!(e.contains("socket"), "{e}");
    }

    #[test]
    fn check_writable_finds_missing_folders() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("missing").join("out.npz");
        let e = check_writable(&p).unwrap_err().to_string();
        assert!(e.contains("does not exist"), "{e}");
        check_writable(&dir.path().join("out.npz")).unwrap();
        assert!(names(dir.path()).is_empty(), "the probe was removed");
    }
}
