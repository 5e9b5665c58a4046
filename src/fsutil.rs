//! Crash-safe file writing: every file macflow produces is written to a temporary
//! file in the destination folder, fsynced, then renamed over the destination, so a
//! killed process or a full disk leaves either the old file or the new one, never
//! half of one. [`lock_dir`] keeps two processes out of one run's folder.
use anyhow::{Context, Result};
use std::io::Write;
use std::path::Path;

/// Writes `bytes` to `path` atomically (temp file, fsync, rename, fsync of the folder).
pub fn atomic_write(path: &Path, bytes: &[u8]) -> Result<()> {
    let dir = match path.parent() {
        Some(p) if !p.as_os_str().is_empty() => p,
        _ => Path::new("."),
    };
    std::fs::create_dir_all(dir).with_context(|| format!("cannot create folder {}", dir.display()))?;
    let mut tmp = tempfile::Builder::new()
        .prefix(&format!(
            ".{}.",
            path.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default()
        ))
        .suffix(".tmp")
        .tempfile_in(dir)
        .with_context(|| format!("cannot create a temporary file in {}", dir.display()))?;
    tmp.write_all(bytes).with_context(|| format!("cannot write {}", path.display()))?;
    tmp.as_file().sync_all().with_context(|| format!("cannot fsync {}", path.display()))?;
    tmp.persist(path)
        .map_err(|e| e.error)
        .with_context(|| format!("cannot rename into {}", path.display()))?;
    if let Ok(d) = std::fs::File::open(dir) {
        let _ = d.sync_all();
    }
    Ok(())
}

/// An exclusive claim on a folder for as long as it is held: `<dir>/.lock`, locked with
/// `flock` and holding the claimant's pid. The kernel drops the lock with the process, so a
/// killed run leaves nothing to clean up, and the next one may start at once.
#[derive(Debug)]
pub struct DirLock {
    _file: std::fs::File,
}

/// How long [`lock_dir`] waits for a holder to let go: a sweep's cell killed with its sweep
/// dies on its parent-death signal a moment after the sweep, and the rerun must not fail
/// on it.
const LOCK_WAIT: std::time::Duration = std::time::Duration::from_secs(5);

/// Claims `dir` (created if absent) for `what`, a command such as `macflow sweep`; while
/// another process holds it, after `LOCK_WAIT` (5 s), one error naming the folder and the
/// holder's pid. Two processes writing one run's files would each leave the other's half.
pub fn lock_dir(dir: &Path, what: &str) -> Result<DirLock> {
    std::fs::create_dir_all(dir).with_context(|| format!("cannot create folder {}", dir.display()))?;
    let path = dir.join(".lock");
    let mut file = std::fs::OpenOptions::new()
        .read(true)
        .write(true)
        .create(true)
        .truncate(false)
        .open(&path)
        .with_context(|| format!("cannot open {}", path.display()))?;
    let until = std::time::Instant::now() + LOCK_WAIT;
    loop {
        match file.try_lock() {
            Ok(()) => break,
            Err(std::fs::TryLockError::WouldBlock) if std::time::Instant::now() < until => {
                std::thread::sleep(std::time::Duration::from_millis(50))
            }
            Err(std::fs::TryLockError::WouldBlock) => {
                let holder = std::fs::read_to_string(&path).unwrap_or_default();
                anyhow::bail!(
                    "{} is in use by another macflow process (pid {}); {what} cannot run there at the same time",
                    dir.display(),
                    holder.trim()
                );
            }
            Err(std::fs::TryLockError::Error(e)) => {
                return Err(e).with_context(|| format!("cannot lock {}", path.display()));
            }
        }
    }
    file.set_len(0).with_context(|| format!("cannot write {}", path.display()))?;
    writeln!(file, "{}", std::process::id()).with_context(|| format!("cannot write {}", path.display()))?;
    Ok(DirLock { _file: file })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_locked_folder_refuses_a_second_claim_until_released() {
        let dir = tempfile::tempdir().unwrap();
        let run = dir.path().join("run");
        let held = lock_dir(&run, "macflow train").unwrap();
        // flock conflicts between open files, so a second claim in this process is refused
        // as one from another process would be.
        let err = format!("{:#}", lock_dir(&run, "macflow sweep").unwrap_err());
        assert!(err.contains(&run.display().to_string()), "{err}");
        assert!(err.contains(&format!("pid {}", std::process::id())), "{err}");
        assert!(err.contains("macflow sweep cannot run there"), "{err}");
        drop(held);
        let again = lock_dir(&run, "macflow sweep").unwrap();
        assert_eq!(
            std::fs::read_to_string(run.join(".lock")).unwrap().trim(),
            std::process::id().to_string()
        );
        drop(again);
    }

    #[test]
    fn replaces_whole_file_and_leaves_no_temporaries() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("x.bin");
        atomic_write(&p, b"first").unwrap();
        atomic_write(&p, b"second").unwrap();
        assert_eq!(std::fs::read(&p).unwrap(), b"second");
        let names: Vec<_> = std::fs::read_dir(dir.path()).unwrap().map(|e| e.unwrap().file_name()).collect();
        assert_eq!(names.len(), 1, "{names:?}");
    }

    #[test]
    fn failure_leaves_existing_file_untouched() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("x.bin");
        atomic_write(&p, b"keep").unwrap();
        // A folder in the way of the rename makes the write fail after the temp file exists.
        let blocked = dir.path().join("sub");
        std::fs::create_dir(&blocked).unwrap();
        std::fs::create_dir(blocked.join("inner")).unwrap();
        assert!(atomic_write(&blocked, b"new").is_err());
        assert_eq!(std::fs::read(&p).unwrap(), b"keep");
        assert!(blocked.join("inner").exists());
        let n = std::fs::read_dir(dir.path()).unwrap().count();
        assert_eq!(n, 2, "temporary file left behind");
    }
}
