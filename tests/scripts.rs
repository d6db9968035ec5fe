//! Checks of the shell scripts under `deploy/`.

use std::path::{Path, PathBuf};

fn scripts(dir: &Path, out: &mut Vec<PathBuf>) {
    for e in std::fs::read_dir(dir).unwrap().flatten() {
        let p = e.path();
        if p.is_dir() {
            scripts(&p, out);
        } else if p.extension().is_some_and(|x| x == "sh" || x == "sbatch") {
            out.push(p);
        }
    }
}

/// Issue 30: `deploy/slurm/selftest.sh` cleaned up with `pkill -f` on a path pattern, which can
/// hit any process on the machine whose command line matches. Scripts stop only the processes
/// they started, by pid.
#[test]
fn scripts_stop_only_their_own_processes_by_pid() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("..").join("deploy");
    let mut all = Vec::new();
    scripts(&root, &mut all);
    assert!(all.iter().any(|p| p.ends_with("slurm/selftest.sh")), "{all:?}");
    let mut bad = Vec::new();
    for p in &all {
        let text = std::fs::read_to_string(p).unwrap();
        for (i, line) in text.lines().enumerate() {
            let code = line.split('#').next().unwrap_or_default();
            if ["pkill", "killall"].iter().any(|w| code.split(|c: char| !c.is_ascii_alphanumeric()).any(|t| t == *w)) {
                bad.push(format!("{}:{}: {}", p.display(), i + 1, line.trim()));
            }
        }
    }
    assert!(bad.is_empty(), "processes stopped by name or pattern:\n{}", bad.join("\n"));
}
