//! One graph per transport prefix: the supervisor holds an exclusive `flock` on a file
//! named after its user and prefix while the graph runs. A second graph with the same
//! prefix gets one clear error at start, naming the process that holds it, instead of
//! stages that fail to open their services and are restarted until their policy gives up.
//! The kernel drops the lock when the holder exits, kill -9 included.

use std::fs::{File, OpenOptions};
use std::io::{Read as _, Seek as _, Write as _};
use std::os::fd::AsRawFd as _;
use std::os::unix::fs::OpenOptionsExt as _;
use std::path::PathBuf;

use crate::SuperviseError;

/// The held lock; dropping it releases the prefix.
#[derive(Debug)]
pub struct PrefixLock {
    _file: File,
    path: PathBuf,
}

/// Where the lock of `prefix` lives: `$XDG_RUNTIME_DIR` (private to the user) when set,
/// else the temporary directory, the file named with the user's id and the prefix.
pub fn lock_path(prefix: &str) -> PathBuf {
    // SAFETY: getuid has no preconditions and cannot fail.
    let uid = unsafe { libc::getuid() };
    let dir = std::env::var_os("XDG_RUNTIME_DIR")
        .map(PathBuf::from)
        .filter(|d| d.is_dir())
        .unwrap_or_else(std::env::temp_dir);
    let safe: String = prefix
        .chars()
        .map(|c| {
            if c.is_ascii_alphanumeric() || c == '_' || c == '-' {
                c
            } else {
                '_'
            }
        })
        .collect();
    dir.join(format!("occ-{uid}-{safe}.lock"))
}

impl PrefixLock {
    /// Takes the lock of `prefix`, or says who holds it.
    pub fn acquire(prefix: &str) -> Result<PrefixLock, SuperviseError> {
        let path = lock_path(prefix);
        let fail = |reason: String| SuperviseError::PrefixInUse {
            prefix: prefix.to_string(),
            path: path.clone(),
            reason,
        };
        let mut file = OpenOptions::new()
            .read(true)
            .write(true)
            .create(true)
            .truncate(false)
            .mode(0o600)
            .open(&path)
            .map_err(|e| {
                fail(format!(
                    "cannot open the lock file: {e} (is it another user's?)"
                ))
            })?;
        // SAFETY: the descriptor is open for the duration of the call.
        let rc = unsafe { libc::flock(file.as_raw_fd(), libc::LOCK_EX | libc::LOCK_NB) };
        if rc != 0 {
            let err = std::io::Error::last_os_error();
            if err.raw_os_error() == Some(libc::EWOULDBLOCK) {
                let mut holder = String::new();
                let _ = file.read_to_string(&mut holder);
                let holder = holder.trim();
                return Err(fail(format!(
                    "another graph with this prefix is running (supervisor pid {}); stop it or give this graph another [graph] prefix",
                    if holder.is_empty() { "unknown" } else { holder }
                )));
            }
            return Err(fail(format!("cannot lock: {err}")));
        }
        let mut write_pid = || -> std::io::Result<()> {
            file.set_len(0)?;
            file.rewind()?;
            write!(file, "{}", std::process::id())?;
            file.flush()
        };
        write_pid().map_err(|e| fail(format!("cannot write the lock file: {e}")))?;
        Ok(PrefixLock { _file: file, path })
    }

    /// The lock file.
    pub fn path(&self) -> &std::path::Path {
        &self.path
    }
}

/// Where the run of `prefix` keeps its stages' state in lock-step ([`RunStateDir`]):
/// beside its lock.
pub fn run_state_path(prefix: &str) -> PathBuf {
    lock_path(prefix).with_extension("state")
}

/// The stages' state directories of one run in lock-step (`--state-dir`, one folder a
/// node): beside the prefix's lock, named after the user and the prefix, made fresh (0700)
/// when the graph starts and removed when it stops. The prefix's lock is held meanwhile,
/// so no other graph of this user uses it.
#[derive(Debug)]
pub struct RunStateDir {
    path: PathBuf,
}

impl RunStateDir {
    /// Makes the directory of `prefix`, removing what an earlier run left there. A
    /// symlink or another user's directory in its place is refused.
    pub fn create(prefix: &str) -> Result<RunStateDir, SuperviseError> {
        use std::os::unix::fs::DirBuilderExt as _;
        let path = run_state_path(prefix);
        let fail = |reason: String| SuperviseError::StateDir {
            path: path.clone(),
            reason,
        };
        match std::fs::symlink_metadata(&path) {
            Ok(meta) => {
                if let Some(reason) = not_own_dir(&meta) {
                    return Err(fail(reason));
                }
                std::fs::remove_dir_all(&path)
                    .map_err(|e| fail(format!("cannot remove an earlier run's: {e}")))?;
            }
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
            Err(e) => return Err(fail(format!("cannot inspect it: {e}"))),
        }
        std::fs::DirBuilder::new()
            .mode(0o700)
            .create(&path)
            .map_err(|e| fail(format!("cannot make it: {e}")))?;
        Ok(RunStateDir { path })
    }

    /// The folder of `node`.
    pub fn node_dir(&self, node: &str) -> PathBuf {
        self.path.join(node)
    }

    /// The directory.
    pub fn path(&self) -> &std::path::Path {
        &self.path
    }
}

impl Drop for RunStateDir {
    fn drop(&mut self) {
        if let Err(e) = std::fs::remove_dir_all(&self.path) {
            tracing::warn!(path = %self.path.display(), error = %e, "the run's state directory was not removed");
        }
    }
}

/// Why `meta` (of a path not followed through a symlink) is not a directory of this user's,
/// or `None` when it is.
fn not_own_dir(meta: &std::fs::Metadata) -> Option<String> {
    use std::os::unix::fs::MetadataExt as _;
    if !meta.file_type().is_dir() {
        return Some("it is not a directory (a symlink is not accepted)".into());
    }
    // SAFETY: getuid has no preconditions and cannot fail.
    let uid = unsafe { libc::getuid() };
    (meta.uid() != uid).then(|| {
        format!(
            "it is owned by uid {}, not by this user (uid {uid})",
            meta.uid()
        )
    })
}

/// A graph's own transport root (`[transport] root`) must be private to its user: when it
/// exists it must be a directory owned by this user that neither the group nor others can
/// write (else another user could plant or replace iceoryx2's files there). iceoryx2 creates
/// one that does not exist.
pub fn check_private_root(root: &std::path::Path) -> Result<(), SuperviseError> {
    use std::os::unix::fs::MetadataExt as _;
    let unsafe_root = |reason: String| SuperviseError::UnsafeRoot {
        path: root.to_path_buf(),
        reason,
    };
    let meta = match std::fs::symlink_metadata(root) {
        Ok(m) => m,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(()),
        Err(e) => return Err(unsafe_root(format!("cannot inspect it: {e}"))),
    };
    if let Some(reason) = not_own_dir(&meta) {
        return Err(unsafe_root(reason));
    }
    let mode = meta.mode() & 0o777;
    if mode & 0o022 != 0 {
        return Err(unsafe_root(format!(
            "its mode {mode:o} lets the group or others write it (chmod go-w, or use another root)"
        )));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_runs_state_directory_is_private_fresh_and_removed() {
        use std::os::unix::fs::PermissionsExt as _;
        let prefix = format!("occ_statedir_test_{}_", std::process::id());
        let first = RunStateDir::create(&prefix).unwrap();
        let node = first.node_dir("critic");
        std::fs::create_dir(&node).unwrap();
        std::fs::write(node.join("state.json"), "{}").unwrap();
        let mode = std::fs::metadata(first.path())
            .unwrap()
            .permissions()
            .mode()
            & 0o777;
        assert_eq!(mode, 0o700);
        let path = first.path().to_path_buf();
        // a run that died without its drop: the next one starts empty
        std::mem::forget(first);
        let second = RunStateDir::create(&prefix).unwrap();
        assert!(!node.exists(), "an earlier run's state is gone");
        drop(second);
        assert!(!path.exists(), "removed at the end");
        // a symlink in its place is refused
        std::os::unix::fs::symlink(std::env::temp_dir(), &path).unwrap();
        let refused = RunStateDir::create(&prefix);
        std::fs::remove_file(&path).unwrap();
        assert!(
            matches!(refused, Err(SuperviseError::StateDir { .. })),
            "{refused:?}"
        );
    }

    #[test]
    fn a_transport_root_others_can_write_is_refused() {
        use std::os::unix::fs::PermissionsExt as _;
        let dir = tempfile::tempdir().unwrap();
        let root = dir.path().join("root");
        assert!(
            check_private_root(&root).is_ok(),
            "a root that does not exist yet"
        );
        std::fs::create_dir(&root).unwrap();
        std::fs::set_permissions(&root, std::fs::Permissions::from_mode(0o700)).unwrap();
        assert!(check_private_root(&root).is_ok());
        std::fs::set_permissions(&root, std::fs::Permissions::from_mode(0o777)).unwrap();
        let e = check_private_root(&root).unwrap_err().to_string();
        assert!(e.contains("mode 777"), "{e}");
        let file = dir.path().join("file");
        std::fs::write(&file, b"").unwrap();
        assert!(check_private_root(&file).is_err());
        let link = dir.path().join("link");
        std::os::unix::fs::symlink(dir.path(), &link).unwrap();
        assert!(check_private_root(&link).is_err());
    }

    #[test]
    fn a_second_lock_of_a_prefix_names_the_holder_and_a_released_one_is_free() {
        let prefix = format!("occ_lock_test_{}_", std::process::id());
        let first = PrefixLock::acquire(&prefix).unwrap();
        let e = PrefixLock::acquire(&prefix).unwrap_err().to_string();
        assert!(e.contains(&prefix), "{e}");
        assert!(e.contains(&format!("pid {}", std::process::id())), "{e}");
        // another prefix is independent
        let other = PrefixLock::acquire(&format!("{prefix}b")).unwrap();
        let path = first.path().to_path_buf();
        drop(first);
        let again = PrefixLock::acquire(&prefix).unwrap();
        use std::os::unix::fs::PermissionsExt as _;
        let mode = std::fs::metadata(&path).unwrap().permissions().mode() & 0o777;
        assert_eq!(mode, 0o600);
        for lock in [again, other] {
            let p = lock.path().to_path_buf();
            drop(lock);
            let _ = std::fs::remove_file(p);
        }
    }
}
