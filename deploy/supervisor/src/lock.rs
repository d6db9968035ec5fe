//! The run-directory lock: an exclusive `flock` of `<run dir>/supervisor.lock`, which holds the
//! pid of the supervisor that took it.
//!
//! The kernel releases a `flock` when the last file descriptor of it closes, so the lock can never
//! go stale the way a pid file can. The descriptor is inherited by the supervisor's children (it is
//! not close-on-exec): the directory stays locked until the supervisor *and* every process it
//! started are gone. A supervisor that was killed therefore keeps its run locked for the few
//! seconds its children need to stop cleanly (their parent-death signal); `--resume` waits for that.

use std::fs::{File, OpenOptions};
use std::io::{Read, Seek, SeekFrom, Write};
use std::os::fd::AsRawFd;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

/// Why the run directory could not be locked.
#[derive(Debug, thiserror::Error)]
pub enum LockError {
    /// An I/O error, with its file.
    #[error(transparent)]
    Io(#[from] common::error::PathIo),
    /// Another supervisor is running on this directory.
    #[error(
        "run directory {dir} is in use by the supervisor with pid {pid} (lock {lock}); stop it first (kill -TERM {pid}) or pick another run directory"
    )]
    InUse {
        /// The run directory.
        dir: PathBuf,
        /// The running supervisor.
        pid: u32,
        /// The lock file.
        lock: PathBuf,
    },
    /// The supervisor that held the lock is gone, but processes it started still hold it.
    #[error(
        "run directory {dir} is still locked (lock {lock}) by processes of the supervisor with pid {pid}, which has exited; they did not stop within {waited:?}"
    )]
    Orphans {
        /// The run directory.
        dir: PathBuf,
        /// The supervisor that took the lock.
        pid: u32,
        /// The lock file.
        lock: PathBuf,
        /// How long we waited.
        waited: Duration,
    },
}

/// A held run-directory lock (released when dropped and every child has exited).
#[derive(Debug)]
pub struct RunLock {
    _file: File,
    path: PathBuf,
}

fn pid_alive(pid: u32) -> bool {
    // SAFETY: signal 0 only checks that the process exists.
    pid != 0
        && (unsafe { libc::kill(pid as libc::pid_t, 0) } == 0
            || std::io::Error::last_os_error().raw_os_error() == Some(libc::EPERM))
}

impl RunLock {
    /// The lock file of the run directory `dir`.
    pub fn path(dir: &Path) -> PathBuf {
        dir.join("supervisor.lock")
    }

    /// Locks `dir` (created if missing). When the supervisor that holds it is alive: refused with
    /// its pid. When it is gone but its children still hold the lock: waits up to `orphans` for
    /// them to stop.
    pub fn acquire(dir: &Path, orphans: Duration) -> Result<RunLock, LockError> {
        let io = |path: &Path| common::error::at::<LockError>(path);
        std::fs::create_dir_all(dir).map_err(io(dir))?;
        let path = Self::path(dir);
        let mut file =
            OpenOptions::new().create(true).truncate(false).read(true).write(true).open(&path).map_err(io(&path))?;
        let start = Instant::now();
        let mut said = false;
        loop {
            match file.try_lock() {
                Ok(()) => break,
                Err(std::fs::TryLockError::WouldBlock) => {}
                Err(std::fs::TryLockError::Error(e)) => {
                    return Err(common::error::PathIo::new(path, e).into());
                }
            }
            let mut text = String::new();
            let _ = file.seek(SeekFrom::Start(0)).and_then(|_| file.read_to_string(&mut text));
            let pid = text.trim().parse::<u32>().unwrap_or(0);
            if pid_alive(pid) && pid != std::process::id() {
                return Err(LockError::InUse { dir: dir.to_path_buf(), pid, lock: path });
            }
            if start.elapsed() >= orphans {
                return Err(LockError::Orphans { dir: dir.to_path_buf(), pid, lock: path, waited: orphans });
            }
            if !said {
                tracing::warn!(
                    "the previous supervisor (pid {pid}) of {} is gone; waiting for its processes to stop",
                    dir.display()
                );
                eprintln!(
                    "supervise: the previous supervisor (pid {pid}) is gone; waiting up to {orphans:?} for its processes to stop"
                );
                said = true;
            }
            std::thread::sleep(Duration::from_millis(200));
        }
        let w = file
            .set_len(0)
            .and_then(|_| file.seek(SeekFrom::Start(0)))
            .and_then(|_| writeln!(file, "{}", std::process::id()));
        w.map_err(io(&path))?;
        // Inherited by the children: the directory stays locked while any of them lives.
        // SAFETY: fcntl on a descriptor this File owns.
        unsafe {
            let fd = file.as_raw_fd();
            let flags = libc::fcntl(fd, libc::F_GETFD);
            if flags >= 0 {
                libc::fcntl(fd, libc::F_SETFD, flags & !libc::FD_CLOEXEC);
            }
        }
        Ok(RunLock { _file: file, path })
    }

    /// The lock file.
    pub fn lock_path(&self) -> &Path {
        &self.path
    }

    /// The descriptor of the lock, which the children inherit (named to them in
    /// [`common::run::RUN_LOCK_FD_ENV`], so that they know they share it).
    pub fn fd(&self) -> std::os::fd::RawFd {
        self._file.as_raw_fd()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_second_lock_is_refused_naming_the_holder() {
        let d = tempfile::tempdir().unwrap();
        let l = RunLock::acquire(d.path(), Duration::ZERO).unwrap();
        let text = std::fs::read_to_string(l.lock_path()).unwrap();
        assert_eq!(text.trim(), std::process::id().to_string());
        // flock is per open file description: a second open in this process conflicts too. Our
        // own pid is alive, but not "another" supervisor: the error says the holder is gone.
        match RunLock::acquire(d.path(), Duration::ZERO) {
            Err(LockError::Orphans { pid, .. }) => assert_eq!(pid, std::process::id()),
            other => panic!("{other:?}"),
        }
        drop(l);
        RunLock::acquire(d.path(), Duration::ZERO).unwrap();
    }
}
