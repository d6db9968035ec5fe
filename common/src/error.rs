//! The one I/O error of the workspace: an [`io::Error`] and the file it happened on. Every
//! error enum that touches files holds it as its `Io` variant (`#[error(transparent)] Io(#[from]
//! PathIo)`), and call sites name the file with [`IoAt::at`] (or [`at`] where a closure is
//! wanted), so a message always says which file and why.
//!
//! ```
//! use common::error::IoAt;
//! let e = std::fs::read("/nonexistent/pointseek").at("/nonexistent/pointseek").unwrap_err();
//! assert!(e.to_string().starts_with("/nonexistent/pointseek: "));
//! ```

use std::io;
use std::path::{Path, PathBuf};

/// An I/O error on `path`.
#[derive(Debug, thiserror::Error)]
#[error("{}: {source}", path.display())]
pub struct PathIo {
    /// The file or directory (or, for a socket, the address) the operation was on.
    pub path: PathBuf,
    /// The error.
    #[source]
    pub source: io::Error,
}

impl PathIo {
    /// `source` on `path`.
    pub fn new(path: impl AsRef<Path>, source: io::Error) -> PathIo {
        PathIo { path: path.as_ref().to_path_buf(), source }
    }
}

/// Names the file of an I/O result's error.
pub trait IoAt<T> {
    /// The result with its error as a [`PathIo`] on `path`.
    fn at(self, path: impl AsRef<Path>) -> Result<T, PathIo>;
}

impl<T> IoAt<T> for io::Result<T> {
    fn at(self, path: impl AsRef<Path>) -> Result<T, PathIo> {
        self.map_err(|source| PathIo::new(path, source))
    }
}

/// A closure that makes an [`io::Error`] a [`PathIo`] on `path` (for `map_err` and the error
/// arguments of `common::run::write_atomic_with`), converted into the caller's error type.
pub fn at<E: From<PathIo>>(path: &Path) -> impl FnOnce(io::Error) -> E + use<E> {
    let path = path.to_path_buf();
    move |source| E::from(PathIo { path, source })
}
