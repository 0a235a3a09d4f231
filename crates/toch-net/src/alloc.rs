//! Memory reuse for candle's CPU tensors.
//!
//! Every candle operation allocates a fresh output buffer. With glibc's default malloc
//! settings, buffers above its (dynamic) mmap threshold are fresh mappings, returned to
//! the kernel when freed, so each one is zeroed again page by page on first touch: in a
//! `small` training step that was half of the CPU time (`clear_page_erms` in `perf`).
//! glibc's tunables fix it, keeping buffers up to 32 MiB (its maximum threshold) in the
//! heap and never trimming it, but glibc reads them only at process start, so a binary
//! that wants them re-executes itself once with them set.

use std::ffi::OsString;

/// The `GLIBC_TUNABLES` value that keeps tensor buffers up to 32 MiB for reuse.
pub const MALLOC_TUNABLES: &str =
    "glibc.malloc.mmap_threshold=33554432:glibc.malloc.trim_threshold=4294967295";

/// Re-executes the current program with [`MALLOC_TUNABLES`] added to `GLIBC_TUNABLES`,
/// unless the malloc thresholds are already set there (by an earlier call or by the
/// user). Call it first thing in `main`, before any thread starts: on success it does not
/// return (same process id, arguments and environment otherwise); when the program
/// cannot be re-executed, or off Linux/glibc, it returns and the program runs with the
/// default allocator settings, only slower.
pub fn reexec_with_malloc_tunables() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    {
        use std::os::unix::process::CommandExt;
        let current = std::env::var_os("GLIBC_TUNABLES").unwrap_or_default();
        if current
            .to_string_lossy()
            .contains("glibc.malloc.mmap_threshold")
        {
            return;
        }
        let Ok(exe) = std::env::current_exe() else {
            return;
        };
        let mut args = std::env::args_os();
        let arg0 = args.next().unwrap_or_else(|| exe.clone().into_os_string());
        let mut value = OsString::from(MALLOC_TUNABLES);
        if !current.is_empty() {
            value.push(":");
            value.push(&current);
        }
        // `exec` only returns on failure; the program then carries on as it is.
        let _ = std::process::Command::new(exe)
            .arg0(arg0)
            .args(args)
            .env("GLIBC_TUNABLES", value)
            .exec();
    }
}
