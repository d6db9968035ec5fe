//! The run directory: where every process of one training run keeps its files.
//!
//! ```text
//! runs/<name>/
//!   config.toml        the resolved config (written once by the launcher; every process reads it)
//!   checkpoints/       learner checkpoints (see nets::checkpoint)
//!   replay/            replay snapshots
//!   metrics/           episodes.csv, learner.csv, TensorBoard event files
//!   logs/              one log file per process
//!   figures/           plots
//!   ready/             `<process>` marker files, written when a process is ready to serve
//!   actors/            `actor-<id>.json`: each actor's progress, kept across restarts
//! ```

use crate::error::IoAt;
use std::fs;
use std::io::{self, Write};
use std::path::{Path, PathBuf};

use crate::config::{Config, ConfigError};

/// Errors opening or creating a run directory.
#[derive(Debug, thiserror::Error)]
pub enum RunDirError {
    /// An I/O error, with its file.
    #[error(transparent)]
    Io(#[from] crate::error::PathIo),
    /// The run directory's config.toml is unreadable or invalid.
    #[error(transparent)]
    Config(#[from] ConfigError),
    /// `create` was asked for a directory that already holds a run.
    #[error("{0} already holds a run (config.toml exists): resume it with --resume, or pick another --run-dir")]
    Exists(PathBuf),
}

/// What the learner's completion marker says.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Completion {
    /// Why training ended: `max-updates` or `episodes`.
    pub reason: String,
    /// Learner updates at the end.
    pub updates: u64,
    /// Episodes at the end.
    pub episodes: u64,
    /// The final checkpoint's directory name.
    pub checkpoint: String,
}

/// Paths of one run directory.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RunDir {
    root: PathBuf,
}

impl RunDir {
    /// Creates a new run directory at `root` and writes `cfg` into it (atomically).
    pub fn create(root: &Path, cfg: &Config) -> Result<RunDir, RunDirError> {
        let dir = RunDir { root: root.to_path_buf() };
        if dir.config_path().exists() {
            return Err(RunDirError::Exists(root.to_path_buf()));
        }
        for sub in ["checkpoints", "replay", "metrics", "logs", "figures", "ready", "actors"] {
            let p = root.join(sub);
            fs::create_dir_all(&p).at(p)?;
        }
        private_dir(&dir.logs()).at(dir.logs())?;
        // 0600: a run's config names where its secrets are (never the secrets themselves).
        write_atomic_private(&dir.config_path(), cfg.to_toml().as_bytes()).at(dir.config_path())?;
        Ok(dir)
    }

    /// Opens an existing run directory (its config must be readable and valid).
    pub fn open(root: &Path) -> Result<(RunDir, Config), RunDirError> {
        let dir = RunDir { root: root.to_path_buf() };
        let cfg = Config::from_toml_file(&dir.config_path())?;
        for sub in ["checkpoints", "replay", "metrics", "logs", "figures", "ready", "actors"] {
            let p = root.join(sub);
            fs::create_dir_all(&p).at(p)?;
        }
        // Best effort: a run opened by another user (to read it) cannot change the mode.
        if let Err(e) = private_dir(&dir.logs()) {
            tracing::warn!("{}: cannot make it private (0700): {e}", dir.logs().display());
        }
        Ok((dir, cfg))
    }

    /// The directory itself.
    pub fn root(&self) -> &Path {
        &self.root
    }
    /// `config.toml`.
    pub fn config_path(&self) -> PathBuf {
        self.root.join("config.toml")
    }
    /// `checkpoints/`.
    pub fn checkpoints(&self) -> PathBuf {
        self.root.join("checkpoints")
    }
    /// `replay/` (snapshots).
    pub fn replay(&self) -> PathBuf {
        self.root.join("replay")
    }
    /// `metrics/`.
    pub fn metrics(&self) -> PathBuf {
        self.root.join("metrics")
    }
    /// `logs/`.
    pub fn logs(&self) -> PathBuf {
        self.root.join("logs")
    }
    /// `figures/`.
    pub fn figures(&self) -> PathBuf {
        self.root.join("figures")
    }
    /// The ready marker of process `name`.
    pub fn ready_path(&self, name: &str) -> PathBuf {
        self.root.join("ready").join(name)
    }
    /// Marks process `name` ready (atomically; contents: its pid).
    pub fn mark_ready(&self, name: &str) -> io::Result<()> {
        write_atomic(&self.ready_path(name), format!("{}\n", std::process::id()).as_bytes())
    }
    /// Removes the ready marker of `name` (at shutdown).
    pub fn clear_ready(&self, name: &str) {
        let _ = fs::remove_file(self.ready_path(name));
    }
    /// `complete.json`: written by the learner after its final checkpoint when it reached its
    /// budget (`--max-updates`) or `rainbow.episodes`; the supervisor ends the run (exit 0) only
    /// on it. A learner that exits without it crashed, whatever its exit status.
    pub fn complete_path(&self) -> PathBuf {
        self.root.join("complete.json")
    }
    /// Writes the completion marker (atomically).
    pub fn mark_complete(&self, c: &Completion) -> io::Result<()> {
        write_atomic(&self.complete_path(), serde_json::to_string_pretty(c).expect("serializes").as_bytes())
    }
    /// The completion marker, if the run is complete.
    pub fn completion(&self) -> Option<Completion> {
        serde_json::from_slice(&fs::read(self.complete_path()).ok()?).ok()
    }
    /// Removes the completion marker (a learner that goes on training is no longer complete).
    pub fn clear_complete(&self) {
        let _ = fs::remove_file(self.complete_path());
    }
    /// `provenance.json`: how the run was started (commit, preset, overrides, budget) and the
    /// machine's load over it (see [`crate::provenance`]).
    pub fn provenance_path(&self) -> PathBuf {
        self.root.join("provenance.json")
    }
    /// `actors/actor-<id>.json`: the progress an actor keeps across restarts.
    pub fn actor_state_path(&self, id: u32) -> PathBuf {
        self.root.join("actors").join(format!("actor-{id}.json"))
    }
    /// Sums the progress of every actor (`actors/*.json`: episodes, env steps, transitions).
    pub fn actor_totals(&self) -> ActorTotals {
        let mut t = ActorTotals::default();
        for e in fs::read_dir(self.root.join("actors")).into_iter().flatten().flatten() {
            // Only `actor-<id>.json`: an actor's temporary file (`.actor-<id>.json.tmp-<pid>`,
            // complete before its rename) would count that actor twice.
            let name = e.file_name();
            let name = name.to_string_lossy();
            let is_state = name
                .strip_prefix("actor-")
                .and_then(|r| r.strip_suffix(".json"))
                .is_some_and(|id| !id.is_empty() && id.bytes().all(|b| b.is_ascii_digit()));
            if !is_state {
                continue;
            }
            let Ok(text) = fs::read_to_string(e.path()) else { continue };
            let Ok(v) = serde_json::from_str::<serde_json::Value>(&text) else { continue };
            t.episodes += v["episodes"].as_u64().unwrap_or(0);
            t.env_steps += v["env_steps"].as_u64().unwrap_or(0);
            t.transitions += v["transitions"].as_u64().unwrap_or(0);
        }
        t
    }
    /// The iceoryx2 service prefix of this run: the configured prefix, the run directory's name
    /// (sanitized, at most 32 characters, to stay readable) and a hash of its canonical path, e.g.
    /// `pointseek-run-3f9a0c1d2e4b`. Two runs whose directories share a name (`…/a/run` and
    /// `…/b/run`) never share a service; every process of one run, however it names the
    /// directory (relative, through a link), computes the same prefix.
    pub fn service_prefix(&self, cfg: &Config) -> String {
        let name: String = self
            .root
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_default()
            .chars()
            .map(|c| if c.is_ascii_alphanumeric() || c == '-' || c == '_' { c } else { '_' })
            .take(32)
            .collect();
        let canonical = fs::canonicalize(&self.root)
            .or_else(|_| std::path::absolute(&self.root))
            .unwrap_or_else(|_| self.root.clone());
        // 48 bits of the path's hash shown.
        let hash = fnv1a64(canonical.as_os_str().as_encoded_bytes());
        format!("{}-{}-{:012x}", cfg.replay.service_prefix, name, hash >> 16)
    }

    /// `supervisor.lock`: the run's lock (the supervisor holds it exclusively, see
    /// [`RunDir::hold_lock`]).
    pub fn lock_path(&self) -> PathBuf {
        self.root.join("supervisor.lock")
    }

    /// Takes this process's part of the run lock, for as long as the returned guard lives; every
    /// process of a run (replay server, learner, inference service, actors) calls it before it
    /// touches the run's services or files.
    ///
    /// A process started by the supervisor shares the supervisor's exclusive lock through the
    /// inherited descriptor the supervisor names in [`RUN_LOCK_FD_ENV`] (checked to be this run's
    /// lock file). A process started on its own takes a shared lock: any number of them may
    /// serve one run together (as the tests start them), but not while a supervisor holds the
    /// run, nor may a supervisor take a run they hold. Refused: [`RunLockError::InUse`] naming
    /// the lock file and the pid it holds.
    pub fn hold_lock(&self) -> Result<RunLockGuard, RunLockError> {
        let path = self.lock_path();
        if inherited_lock_is(&path) {
            return Ok(RunLockGuard { _file: None });
        }
        let mut file =
            fs::OpenOptions::new().create(true).truncate(false).read(true).write(true).open(&path).at(&path)?;
        match file.try_lock_shared() {
            Ok(()) => Ok(RunLockGuard { _file: Some(file) }),
            Err(fs::TryLockError::WouldBlock) => {
                let mut text = String::new();
                let _ = io::Read::read_to_string(&mut file, &mut text);
                Err(RunLockError::InUse { lock: path, holder: text.trim().to_string() })
            }
            Err(fs::TryLockError::Error(e)) => Err(crate::error::PathIo::new(path, e).into()),
        }
    }
}

/// The environment variable by which the supervisor tells its children the number of the
/// descriptor of its (inherited) run lock.
pub const RUN_LOCK_FD_ENV: &str = "POINTSEEK_RUN_LOCK_FD";

/// Whether this process inherited a descriptor, named by [`RUN_LOCK_FD_ENV`], of the file at `path`.
fn inherited_lock_is(path: &Path) -> bool {
    use std::os::fd::{FromRawFd, RawFd};
    use std::os::unix::fs::MetadataExt;
    let Some(fd) = std::env::var(RUN_LOCK_FD_ENV).ok().and_then(|v| v.parse::<RawFd>().ok()) else { return false };
    let Ok(want) = fs::metadata(path) else { return false };
    if fd < 0 || std::fs::read_link(format!("/proc/self/fd/{fd}")).is_err() {
        return false; // not open
    }
    // SAFETY: the descriptor is open (checked above); ManuallyDrop never closes it.
    let file = std::mem::ManuallyDrop::new(unsafe { fs::File::from_raw_fd(fd) });
    file.metadata().is_ok_and(|m| m.dev() == want.dev() && m.ino() == want.ino())
}

/// This process's hold on the run lock ([`RunDir::hold_lock`]); released when dropped.
#[derive(Debug)]
pub struct RunLockGuard {
    _file: Option<fs::File>,
}

/// Why [`RunDir::hold_lock`] refused.
#[derive(Debug, thiserror::Error)]
pub enum RunLockError {
    /// An I/O error, with its file.
    #[error(transparent)]
    Io(#[from] crate::error::PathIo),
    /// A supervisor holds the run, and this process is not one of its children.
    #[error(
        "the run is in use by a supervisor (lock {lock}, pid {holder}): start its processes through that supervisor, or stop it first"
    )]
    InUse {
        /// The lock file.
        lock: PathBuf,
        /// What the lock file says (the supervisor's pid).
        holder: String,
    },
}

/// This host's name in a multi-host run: `transport.host`, else `transport.user`, else the system
/// host name (else `localhost`).
pub fn host_name(cfg: &crate::config::TransportConfig) -> String {
    if !cfg.host.is_empty() {
        return cfg.host.clone();
    }
    if !cfg.user.is_empty() {
        return cfg.user.clone(); // the host's identity is its user name
    }
    let sys = std::fs::read_to_string("/proc/sys/kernel/hostname").unwrap_or_default();
    let name: String = sys
        .trim()
        .chars()
        .map(|c| if c.is_ascii_alphanumeric() || c == '-' || c == '_' || c == '.' { c } else { '_' })
        .collect();
    if name.is_empty() { "localhost".into() } else { name }
}

/// Where the learner host's bridge writes its per-host counters (read by the replay server's stats).
pub fn bridge_hosts_path(root: &Path) -> PathBuf {
    root.join("bridge").join("hosts.json")
}

/// A flag set by SIGINT or SIGTERM: every process of a run polls it and stops cleanly (final
/// checkpoint, snapshot, flushed transitions) instead of dying mid-write.
pub fn stop_flag() -> io::Result<std::sync::Arc<std::sync::atomic::AtomicBool>> {
    let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    for sig in [signal_hook::consts::SIGINT, signal_hook::consts::SIGTERM] {
        signal_hook::flag::register(sig, std::sync::Arc::clone(&stop))?;
    }
    Ok(stop)
}

/// Progress of all actors of a run, summed.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct ActorTotals {
    /// Episodes finished.
    pub episodes: u64,
    /// Legal environment steps.
    pub env_steps: u64,
    /// Transitions delivered to replay.
    pub transitions: u64,
}

/// The directories `<prefix><number>` in `dir` (e.g. `ckpt-000000001200`), newest (largest number)
/// first; anything else, including temporary directories of a write in progress, is ignored.
pub fn numbered_dirs(dir: &Path, prefix: &str) -> Vec<PathBuf> {
    try_numbered_dirs(dir, prefix).unwrap_or_default()
}

/// [`numbered_dirs`], but a directory that exists and cannot be listed (or an entry that cannot
/// be read) is an error rather than "none": a resume must not take an unreadable store for an
/// empty one. A missing directory holds none.
pub fn try_numbered_dirs(dir: &Path, prefix: &str) -> io::Result<Vec<PathBuf>> {
    let entries = match fs::read_dir(dir) {
        Ok(e) => e,
        Err(e) if e.kind() == io::ErrorKind::NotFound => return Ok(Vec::new()),
        Err(e) => return Err(e),
    };
    let entries = entries.collect::<io::Result<Vec<_>>>()?;
    let mut v: Vec<(u64, PathBuf)> = entries
        .into_iter()
        .filter_map(|e| {
            let name = e.file_name().into_string().ok()?;
            let n = name.strip_prefix(prefix)?.parse::<u64>().ok()?;
            e.path().is_dir().then(|| (n, e.path()))
        })
        .collect();
    v.sort_by_key(|e| std::cmp::Reverse(e.0));
    Ok(v.into_iter().map(|(_, p)| p).collect())
}

/// Removes the temporary directories `<prefix>…-<pid>` in `dir` that another process left (a
/// writer killed mid-write: only one process of a run writes a given store, so any other pid's are
/// dead); returns how many. The caller's own temporaries (this pid) are kept.
pub fn remove_stale_temporaries(dir: &Path, prefix: &str) -> usize {
    let me = std::process::id().to_string();
    let mut n = 0;
    for e in fs::read_dir(dir).into_iter().flatten().flatten() {
        let Ok(name) = e.file_name().into_string() else { continue };
        if name.starts_with(prefix) && name.rsplit('-').next() != Some(me.as_str()) && e.path().is_dir() {
            match fs::remove_dir_all(e.path()) {
                Ok(()) => {
                    tracing::info!("removed {} (left by a writer that died mid-write)", e.path().display());
                    n += 1;
                }
                Err(err) => tracing::warn!("could not remove {}: {err}", e.path().display()),
            }
        }
    }
    n
}

/// Whether `name` (from a manifest: a file a checkpoint or snapshot lists) names a file in the
/// manifest's own directory: one plain component, not `.` or `..`, no separator. A manifest
/// comes from a file that may be corrupt or crafted; it must never lead a reader elsewhere.
pub fn is_plain_file_name(name: &str) -> bool {
    !name.is_empty() && name != "." && name != ".." && !name.contains(['/', '\\', '\0'])
}

/// Writes `bytes` to `path` through a temporary file in the same directory, flushed to disk, and a
/// rename, so readers see the old or the new contents, never a mix, and a crash leaves the old one.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> io::Result<()> {
    write_atomic_mode(path, bytes, 0o666)
}

/// A new random token (128 bits from the OS-seeded CSPRNG, as 32 hexadecimal digits): the
/// snapshot token, and the actor hosts' passwords of `bridge make-secrets`.
pub fn new_token() -> String {
    use rand::RngCore;
    let mut b = [0u8; 16];
    rand::rng().fill_bytes(&mut b);
    b.iter().map(|x| format!("{x:02x}")).collect()
}

/// Makes `dir` its owner's alone (0700): the run's `logs/`, whose files may hold what a process
/// printed of its secrets' surroundings.
fn private_dir(dir: &Path) -> io::Result<()> {
    use std::os::unix::fs::PermissionsExt;
    if fs::metadata(dir)?.permissions().mode() & 0o777 == 0o700 {
        return Ok(());
    }
    fs::set_permissions(dir, fs::Permissions::from_mode(0o700))
}

/// [`write_atomic`] for a file only its owner may read (mode 0600 from the moment it is created,
/// so no other user ever sees a partial or complete copy): secrets, and a run's `config.toml`.
pub fn write_atomic_private(path: &Path, bytes: &[u8]) -> io::Result<()> {
    write_atomic_mode(path, bytes, 0o600)
}

/// [`write_atomic`] with the temporary file created with `mode` (less the umask).
fn write_atomic_mode(path: &Path, bytes: &[u8], mode: u32) -> io::Result<()> {
    use std::os::unix::fs::OpenOptionsExt;
    let dir = path.parent().filter(|d| !d.as_os_str().is_empty()).unwrap_or(Path::new("."));
    fs::create_dir_all(dir)?;
    write_atomic_with(
        path,
        |tmp| {
            // A stale temporary file would keep its old mode: start from none.
            let _ = fs::remove_file(tmp);
            let mut f = fs::OpenOptions::new().write(true).create_new(true).mode(mode).open(tmp)?;
            f.write_all(bytes)?;
            f.sync_all()
        },
        |e| e,
    )
}

/// The temporary file [`write_atomic_with`] writes `path` under: `.tmp-<pid>-<name>` in the same
/// directory (the extension stays last, for writers that choose the format by it).
pub fn temp_path(path: &Path) -> PathBuf {
    let name = path.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
    path.with_file_name(format!(".tmp-{}-{name}", std::process::id()))
}

/// The one atomic write of the workspace: `write` fills the temporary file [`temp_path`]`(path)`
/// (it decides whether to flush it to disk), which is then renamed over `path`. When `write` or
/// the rename fails the temporary file is removed and `path` is untouched; the rename's error goes
/// through `io`.
pub fn write_atomic_with<E>(
    path: &Path,
    write: impl FnOnce(&Path) -> Result<(), E>,
    io: impl FnOnce(io::Error) -> E,
) -> Result<(), E> {
    let tmp = temp_path(path);
    let done = write(&tmp).and_then(|()| fs::rename(&tmp, path).map_err(io));
    if done.is_err() {
        let _ = fs::remove_file(&tmp);
    }
    done
}

/// FNV-1a (64 bits) of `bytes`: a stable hash for names and fingerprints (not for secrets).
pub fn fnv1a64(bytes: &[u8]) -> u64 {
    fnv1a64_words(bytes.iter().map(|&b| b as u32))
}

/// [`fnv1a64`]'s step over 32-bit words instead of bytes (a quarter of the steps over the same
/// data; a different hash than [`fnv1a64`] of their bytes): fingerprints of large float arrays.
pub fn fnv1a64_words(words: impl IntoIterator<Item = u32>) -> u64 {
    words.into_iter().fold(0xcbf2_9ce4_8422_2325u64, |h, w| (h ^ w as u64).wrapping_mul(0x0100_0000_01b3))
}

/// The exit status of a process that refuses the run's configuration in a way a restart cannot
/// mend (sysexits' `EX_CONFIG`): an actor host whose config the learner host refused. The
/// supervisor stops the run at once, naming the process and its log, instead of restarting it.
pub const EXIT_INCOMPATIBLE: i32 = 78;

/// The environment variable of the fault-injection tests (`tests/faults.rs`): set to `checkpoint`,
/// `snapshot` or both (`checkpoint,snapshot`), it makes that writer pause in the middle of a write ([`fault_pause`]) so the
/// test can kill it there, at a known point rather than at a lucky moment. Unset in real runs.
pub const FAULT_PAUSE_ENV: &str = "POINTSEEK_FAULT_PAUSE_IN";

/// The fault-injection point of the `kind` writer (`checkpoint`, `snapshot`) writing into `dir`,
/// whose complete writes are the directories named `<prefix><number>`: when [`FAULT_PAUSE_ENV`]
/// names `kind`, `dir` holds a complete write already and no `fault-paused-<kind>` marker, writes
/// the marker (this process's pid) and sleeps for up to 10 minutes, waiting to be killed; it
/// pauses once per directory. A no-op otherwise.
pub fn fault_pause(kind: &str, dir: &Path, prefix: &str) {
    if !std::env::var(FAULT_PAUSE_ENV).is_ok_and(|v| v.split(',').any(|k| k == kind)) {
        return;
    }
    if numbered_dirs(dir, prefix).is_empty() {
        return;
    }
    let marker = dir.join(format!("fault-paused-{kind}"));
    if marker.exists() || write_atomic(&marker, std::process::id().to_string().as_bytes()).is_err() {
        return;
    }
    tracing::warn!("{FAULT_PAUSE_ENV}={kind}: pausing in the middle of a {kind} write ({})", marker.display());
    std::thread::sleep(std::time::Duration::from_secs(600));
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn actor_totals_count_state_files_only() {
        let t = tempfile::tempdir().unwrap();
        let dir = RunDir::create(&t.path().join("r"), &Config::default()).unwrap();
        let actors = t.path().join("r").join("actors");
        fs::create_dir_all(&actors).unwrap();
        let state = r#"{"episodes": 10, "env_steps": 1000, "transitions": 1200, "starts": 1}"#;
        fs::write(actors.join("actor-0.json"), state).unwrap();
        fs::write(actors.join("actor-1.json"), state).unwrap();
        // A complete temporary file of an atomic write in progress, and strays.
        fs::write(actors.join(".actor-1.json.tmp-4242"), state).unwrap();
        fs::write(actors.join("actor-x.json"), state).unwrap();
        fs::write(actors.join("notes.json"), state).unwrap();
        let totals = dir.actor_totals();
        assert_eq!((totals.episodes, totals.env_steps, totals.transitions), (20, 2000, 2400));
    }

    /// Issue 30: two runs whose directories share a name (`…/a/run`, `…/b/run`) shared every
    /// iceoryx2 service; one run named two ways keeps one prefix.
    #[test]
    fn runs_with_the_same_directory_name_get_different_service_prefixes() {
        let t = tempfile::tempdir().unwrap();
        let cfg = Config::default();
        let a = RunDir::create(&t.path().join("a").join("run"), &cfg).unwrap();
        let b = RunDir::create(&t.path().join("b").join("run"), &cfg).unwrap();
        let (pa, pb) = (a.service_prefix(&cfg), b.service_prefix(&cfg));
        assert_ne!(pa, pb);
        assert!(pa.starts_with("pointseek-run-") && pb.starts_with("pointseek-run-"), "{pa} {pb}");
        let same = RunDir::open(&t.path().join("a").join("..").join("a").join("run")).unwrap().0;
        assert_eq!(same.service_prefix(&cfg), pa);
    }

    #[test]
    fn a_process_of_a_run_refuses_a_run_a_supervisor_holds() {
        let t = tempfile::tempdir().unwrap();
        let dir = RunDir::create(&t.path().join("r"), &Config::default()).unwrap();
        // Processes started on their own share the run.
        let g1 = dir.hold_lock().unwrap();
        let g2 = dir.hold_lock().unwrap();
        drop((g1, g2));
        // A supervisor's exclusive lock (another open file description, as another process has).
        let sup = fs::OpenOptions::new().read(true).write(true).open(dir.lock_path()).unwrap();
        sup.try_lock().unwrap();
        fs::write(dir.lock_path(), "4242\n").unwrap();
        match dir.hold_lock() {
            Err(RunLockError::InUse { holder, .. }) => assert_eq!(holder, "4242"),
            other => panic!("{other:?}"),
        }
    }

    #[test]
    fn create_open_and_refuse_to_overwrite() {
        let t = tempfile::tempdir().unwrap();
        let root = t.path().join("r1");
        let cfg = Config::default();
        let dir = RunDir::create(&root, &cfg).unwrap();
        assert!(dir.checkpoints().is_dir() && dir.metrics().is_dir());
        assert!(matches!(RunDir::create(&root, &cfg), Err(RunDirError::Exists(_))));
        let (dir2, cfg2) = RunDir::open(&root).unwrap();
        assert_eq!((dir2, cfg2), (dir.clone(), cfg.clone()));
        dir.mark_ready("replay").unwrap();
        assert!(dir.ready_path("replay").exists());
        assert!(dir.service_prefix(&cfg).starts_with("pointseek-r1-"), "{}", dir.service_prefix(&cfg));
        fs::write(dir.config_path(), "[rainbow]\nlr = -1\n").unwrap();
        assert!(RunDir::open(&root).is_err());
    }
}
