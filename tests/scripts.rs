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

/// Writes a minimal, well-formed wheel of `project` (distribution name `dist`) at `version` with
/// the platform `tag` into `dir`, as pip would accept it from a package index; returns its name.
fn fake_wheel(dir: &Path, dist: &str, project: &str, version: &str, tag: &str) -> String {
    let name = format!("{dist}-{version}-{tag}.whl");
    let script = format!(
        "import zipfile\n\
         with zipfile.ZipFile({path:?}, 'w') as z:\n\
         \x20   d = '{dist}-{version}.dist-info'\n\
         \x20   z.writestr(d + '/METADATA', 'Metadata-Version: 2.1\\nName: {project}\\nVersion: {version}\\n')\n\
         \x20   z.writestr(d + '/WHEEL', 'Wheel-Version: 1.0\\nGenerator: pointseek-test\\nRoot-Is-Purelib: false\\nTag: {tag}\\n')\n\
         \x20   z.writestr(d + '/RECORD', '')\n\
         \x20   z.writestr('{dist}/lib/libtorch_cpu.so', 'not a library')\n",
        path = dir.join(&name).to_str().unwrap(),
    );
    let st = std::process::Command::new("python3").arg("-c").arg(&script).status().unwrap();
    assert!(st.success(), "python3 could not write {name}");
    name
}

/// Issue 45 item 10: `deploy/bootstrap.sh` installed the torch wheel with whatever bytes the index
/// served. Now every wheel is checked against `deploy/torch-wheels.sha256` before it is unpacked:
/// a wheel under a pinned name with other bytes, and a wheel whose name is not pinned at all, are
/// both refused, nothing is installed, and the repository's `.libtorch` link is not touched. (The
/// fake wheels come from a flat directory given to pip as its only source; no network.)
#[test]
fn bootstrap_refuses_a_torch_wheel_whose_digest_is_not_pinned() {
    let repo = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let list = std::fs::read_to_string(repo.join("deploy/torch-wheels.sha256")).unwrap();
    let tags = std::process::Command::new("python3")
        .args([
            "-c",
            "import sys, platform; print(f'cp{sys.version_info[0]}{sys.version_info[1]}', platform.machine())",
        ])
        .output()
        .unwrap();
    let tags = String::from_utf8(tags.stdout).unwrap();
    let (py, machine) = tags.trim().split_once(' ').unwrap();
    let link_before = std::fs::read_link(repo.join(".libtorch")).ok();
    for pinned in [true, false] {
        let tmp = tempfile::tempdir().unwrap();
        let wheels = tmp.path().join("wheels");
        std::fs::create_dir(&wheels).unwrap();
        let torch_tag = if pinned { format!("{py}-{py}-manylinux_2_28_{machine}") } else { "py3-none-any".to_string() };
        let torch = fake_wheel(&wheels, "torch", "torch", "2.15.0", &torch_tag);
        assert_eq!(list.contains(&torch), pinned, "{torch} in the digest list");
        fake_wheel(&wheels, "nvidia_cuda_runtime", "nvidia-cuda-runtime", "13.2.86", "py3-none-any");
        fake_wheel(&wheels, "nvidia_cuda_cupti", "nvidia-cuda-cupti", "13.2.86", "py3-none-any");
        let cache = tmp.path().join("cache");
        let out = std::process::Command::new(repo.join("deploy/bootstrap.sh"))
            .arg("--cpu")
            .env("POINTSEEK_CACHE", &cache)
            .env_remove("POINTSEEK_TORCH")
            .env("PIP_NO_INDEX", "1")
            .env("PIP_FIND_LINKS", &wheels)
            .env("PIP_NO_CACHE_DIR", "1")
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success(), "bootstrap accepted a fake wheel:\n{err}");
        let why = if pinned { "its sha256 is" } else { "no digest for it" };
        assert!(err.contains(&format!("refusing {torch}: {why}")), "stderr:\n{err}");
        assert!(!err.contains("Installing collected packages"), "pip installed before the check:\n{err}");
        let left: Vec<_> = std::fs::read_dir(&cache).unwrap().flatten().map(|e| e.file_name()).collect();
        assert!(left.iter().all(|n| n == ".lock"), "the refused install left {left:?} in the cache");
    }
    assert_eq!(std::fs::read_link(repo.join(".libtorch")).ok(), link_before, "the .libtorch link changed");
}

/// A Python that has PyYAML: the venv `deploy/check-manifests.sh` made (test.sh runs it before
/// the tests), else the system one.
fn python_with_yaml() -> PathBuf {
    let cache = std::env::var_os("POINTSEEK_CACHE").map(PathBuf::from).unwrap_or_else(|| {
        std::env::var_os("XDG_CACHE_HOME")
            .map(PathBuf::from)
            .unwrap_or_else(|| PathBuf::from(std::env::var_os("HOME").unwrap()).join(".cache"))
            .join("pointseek")
    });
    let venv = cache.join("venv-kubernetes-validate/bin/python");
    if venv.exists() { venv } else { PathBuf::from("python3") }
}

/// Issue 45 items 5 and 6: the pods ran as root with a writable root file system, a
/// service-account token and no limits, and every actor pod mounted one Secret holding every
/// actor host's password. `deploy/k8s/check-pods.py` checks the Pod Security "restricted"
/// profile and the project's rules; the shipped manifests, the actor hosts `actors.sh` prints
/// and the Secrets `secrets.sh` makes pass it, and the manifests as they were (a privileged
/// variant, and a Secret shared by two hosts) are refused with the rule each breaks.
#[test]
fn kubernetes_pods_are_unprivileged_and_each_holds_only_its_own_secret() {
    let repo = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let k8s = repo.join("deploy/k8s");
    let check = |files: &[PathBuf]| {
        let o =
            std::process::Command::new(python_with_yaml()).arg(k8s.join("check-pods.py")).args(files).output().unwrap();
        (o.status.success(), String::from_utf8_lossy(&o.stdout).into_owned())
    };
    let tmp = tempfile::tempdir().unwrap();
    let hosts = std::process::Command::new(k8s.join("actors.sh")).args(["--actors", "3"]).output().unwrap();
    assert!(hosts.status.success());
    let hosts_text = String::from_utf8(hosts.stdout).unwrap();
    for i in 0..3 {
        assert!(hosts_text.contains(&format!("secretName: pointseek-actor-{i},")), "host {i}:\n{hosts_text}");
    }
    std::fs::write(tmp.path().join("hosts.yaml"), &hosts_text).unwrap();
    let shipped = vec![
        k8s.join("learner.yaml"),
        k8s.join("actors.yaml"),
        k8s.join("networkpolicy.yaml"),
        tmp.path().join("hosts.yaml"),
    ];
    let (ok, out) = check(&shipped);
    assert!(ok, "the shipped manifests break the rules:\n{out}");
    // The manifests as they were before: root, escalation allowed, no limits, a token.
    let old = std::fs::read_to_string(k8s.join("actors.yaml"))
        .unwrap()
        .replace("allowPrivilegeEscalation: false", "allowPrivilegeEscalation: true")
        .replace("capabilities: {drop: [ALL]}", "capabilities: {add: [SYS_ADMIN]}")
        .replace("runAsNonRoot: true", "runAsNonRoot: false")
        .replace("readOnlyRootFilesystem: true", "readOnlyRootFilesystem: false")
        .replace("automountServiceAccountToken: false", "automountServiceAccountToken: true")
        .replace("            limits: {cpu: \"8\", memory: 12Gi}\n", "")
        .replace("- name: tmp                      # iceoryx2's per-user root (/tmp/iceoryx2-10001)\n          emptyDir: {sizeLimit: 256Mi}", "- name: tmp\n          hostPath: {path: /tmp}");
    std::fs::write(tmp.path().join("old.yaml"), old).unwrap();
    let (ok, out) = check(&[tmp.path().join("old.yaml")]);
    assert!(!ok, "a privileged pod passed");
    for rule in [
        "allowPrivilegeEscalation: must be false",
        "capabilities.drop: must drop ALL",
        "capabilities.add: SYS_ADMIN may not be added",
        "runAsNonRoot: must be true",
        "readOnlyRootFilesystem: must be true",
        "automountServiceAccountToken: must be false",
        "resources.limits.cpu: a limit is required",
        "volumes[tmp].hostPath: volume type not allowed",
    ] {
        assert!(out.contains(rule), "{rule} not reported:\n{out}");
    }
    // A Secret that gives one actor host another's password, and one with the CA key.
    std::fs::write(
        tmp.path().join("secrets.yaml"),
        "apiVersion: v1\nkind: Secret\nmetadata: {name: pointseek-actor-0}\ndata:\n  ca.pem: eA==\n  \
         pointseek-actor-0-0.pem: eA==\n  pointseek-actor-0-0.key: eA==\n  pointseek-actor-0-0.password: eA==\n  \
         pointseek-actor-1-0.password: eA==\n---\napiVersion: v1\nkind: Secret\nmetadata: {name: pointseek-learner-secrets}\n\
         data:\n  ca.key: eA==\n",
    )
    .unwrap();
    let (ok, out) = check(&[tmp.path().join("secrets.yaml")]);
    assert!(!ok);
    assert!(out.contains("an actor host's Secret holds its own files only"), "{out}");
    assert!(out.contains("the CA key must stay off the cluster"), "{out}");
}

/// `deploy/check-crate.sh`, test.sh's compiler wrapper, lints with clippy and checks the API docs
/// of a workspace crate: on a two-crate workspace (a library with a binary, and a second library
/// that depends on it, so the docs are built from the build's own dependency metadata), a broken
/// intra-doc link in either crate fails the build naming the crate, a clippy lint fails it, and a
/// clean workspace builds with each crate's docs written.
#[test]
fn check_crate_wrapper_fails_a_build_on_a_broken_doc_link_or_a_lint() {
    let repo = Path::new(env!("CARGO_MANIFEST_DIR")).join("..").canonicalize().unwrap();
    let tmp = tempfile::tempdir().unwrap();
    let ws = tmp.path();
    let write = |rel: &str, text: &str| {
        let p = ws.join(rel);
        std::fs::create_dir_all(p.parent().unwrap()).unwrap();
        std::fs::write(p, text).unwrap();
    };
    write("Cargo.toml", "[workspace]\nmembers = [\"a\", \"b\"]\nresolver = \"3\"\n");
    write("a/Cargo.toml", "[package]\nname = \"a\"\nversion = \"0.1.0\"\nedition = \"2024\"\n");
    write(
        "b/Cargo.toml",
        "[package]\nname = \"b\"\nversion = \"0.1.0\"\nedition = \"2024\"\n[dependencies]\na = { path = \"../a\" }\n",
    );
    let clean_a = "//! Crate a: see [`one`].\n\n/// One.\npub fn one() -> u32 {\n    1\n}\n";
    let clean_b = "//! Crate b: uses [`a::one`].\n\n/// Two.\npub fn two() -> u32 {\n    a::one() + 1\n}\n";
    write("a/src/lib.rs", clean_a);
    // A binary named as its package's library is not documented (`cargo doc` skips it: the two
    // would write the same directory), so its broken link fails nothing; another binary is.
    write("a/src/main.rs", "//! The binary: prints [`a::nothing`].\nfn main() {\n    println!(\"{}\", a::one());\n}\n");
    write("b/src/bin/tool.rs", "//! A tool: prints [`b::two`].\nfn main() {\n    println!(\"{}\", b::two());\n}\n");
    write("b/src/lib.rs", clean_b);
    let build = || {
        let out = std::process::Command::new("cargo")
            .args(["build", "--workspace", "--offline", "--quiet"])
            .current_dir(ws)
            .env("CARGO_TARGET_DIR", ws.join("target"))
            .env("RUSTC_WORKSPACE_WRAPPER", repo.join("deploy/check-crate.sh"))
            .env("CLIPPY_ARGS", "-D__CLIPPY_HACKERY__warnings__CLIPPY_HACKERY__")
            .output()
            .unwrap();
        (out.status.success(), String::from_utf8_lossy(&out.stderr).into_owned())
    };
    let (ok, err) = build();
    assert!(ok, "a clean workspace builds:\n{err}");
    let docs = ws.join("target/debug/crate-docs");
    let mut written: Vec<String> = std::fs::read_dir(&docs)
        .unwrap()
        .flatten()
        .map(|e| e.file_name().to_string_lossy().split('-').next().unwrap().to_string())
        .collect();
    written.sort();
    assert_eq!(written, ["a", "b", "tool"], "the docs of both libraries and the tool in {}", docs.display());
    write("b/src/bin/tool.rs", "//! A tool: prints [`b::three`].\nfn main() {}\n");
    let (ok, err) = build();
    assert!(!ok && err.contains("the API docs of crate tool"), "a binary's docs are checked:\n{err}");
    write("b/src/bin/tool.rs", "//! A tool.\nfn main() {}\n");
    write("b/src/lib.rs", &clean_b.replace("[`a::one`]", "[`a::none`]"));
    let (ok, err) = build();
    assert!(!ok && err.contains("unresolved link") && err.contains("the API docs of crate b"), "{err}");
    write("b/src/lib.rs", clean_b);
    write("a/src/lib.rs", &clean_a.replace("see [`one`]", "see [`One`]"));
    let (ok, err) = build();
    assert!(!ok && err.contains("the API docs of crate a"), "{err}");
    write("a/src/lib.rs", &clean_a.replace("    1\n", "    let x = 1;\n    x\n"));
    let (ok, err) = build();
    assert!(!ok && err.contains("let_and_return"), "clippy's lints, warnings denied:\n{err}");
    write("a/src/lib.rs", clean_a);
    let (ok, err) = build();
    assert!(ok, "clean again:\n{err}");
}
