//! Integration tests: config resolution (preset → file → --set), round trips and every rejection rule.

use std::process::Command;

use common::config::{Config, ConfigError, Origin, Preset};

fn set(args: &[&str]) -> Result<Config, ConfigError> {
    let sets: Vec<String> = args.iter().map(|s| s.to_string()).collect();
    Config::resolve(Preset::Cpu, None, &sets)
}

fn write(dir: &tempfile::TempDir, name: &str, text: &str) -> std::path::PathBuf {
    let p = dir.path().join(name);
    std::fs::write(&p, text).unwrap();
    p
}

#[test]
fn presets_validate_and_round_trip_through_toml() {
    let dir = tempfile::tempdir().unwrap();
    for preset in Preset::ALL {
        let cfg = Config::resolve(preset, None, &[]).expect("preset validates");
        assert_eq!(cfg, Config::preset(preset), "resolve without overrides is the preset");
        let path = write(&dir, &format!("{preset}.toml"), &cfg.to_toml());
        let back = Config::from_toml_file(&path).unwrap();
        assert_eq!(back, cfg, "{preset} round trip");
        // A full config file fed back as an override changes nothing.
        assert_eq!(Config::resolve(preset, Some(&path), &[]).unwrap(), cfg);
    }
}

#[test]
fn paper_preset_has_the_papers_values() {
    let c = Config::preset(Preset::Paper);
    assert_eq!((c.sensor.width, c.sensor.height), (640, 380));
    assert_eq!((c.sensor.range_min, c.sensor.range_max, c.sensor.mount_height), (0.2, 5.0, 1.0));
    assert_eq!(c.cloud.max_points, 1620);
    assert_eq!(c.cloud.voxel, 0.45, "the leaf gives way so that 1620 points stay an upper bound");
    assert_eq!((c.reward.target_weight, c.reward.background_weight), (1.25, 0.25));
    assert_eq!(c.env.episode_steps, 100);
    assert_eq!(c.network.name.to_string(), "encdec-css-rl");
    assert_eq!(c.network.features, 256);
    assert_eq!(c.network.stage_points, vec![1620, 400, 100]);
    assert_eq!(c.network.knn, 32);
    assert_eq!(c.network.transformers_per_stage, 4);
    assert_eq!(c.network.atoms, 51);
    assert_eq!((c.network.v_min, c.network.v_max), (0.0, 530.0));
    let r = &c.rainbow;
    assert_eq!((r.episodes, r.epsilon_decay_episodes, r.learning_starts_episodes), (10_000, 3_000, 200));
    assert_eq!((r.epsilon_start, r.epsilon_end), (1.0, 0.0));
    assert_eq!((r.batch_size, r.lr, r.adam_eps, r.grad_clip), (16, 1e-6, 1e-4, 1.5));
    assert_eq!((r.n_step, r.gamma), (3, 0.99));
    // Cross-entropy, as in the authors' code (the paper's "L2" is their projection and clipping).
    assert_eq!(r.loss, common::config::LossKind::CrossEntropy);
    assert_eq!(c.replay.samples_per_insert, 16.0);
    assert_eq!((c.replay.priority_exponent, c.replay.is_beta_start, c.replay.is_beta_end), (0.5, 0.4, 1.0));
}

#[test]
fn file_overrides_preset_and_set_overrides_file() {
    let dir = tempfile::tempdir().unwrap();
    let path = write(&dir, "o.toml", "[rainbow]\nlr = 0.5\ngamma = 0.9\n[sensor]\nwidth = 99\n");
    let cfg = Config::resolve(Preset::Paper, Some(&path), &["rainbow.lr=0.25".into()]).unwrap();
    assert_eq!(cfg.rainbow.lr, 0.25, "--set wins over the file");
    assert_eq!(cfg.rainbow.gamma, 0.9, "file wins over the preset");
    assert_eq!(cfg.sensor.width, 99);
    assert_eq!(cfg.sensor.height, 380, "untouched fields keep the preset's value");
    assert_eq!(cfg.preset, Preset::Paper);
    // Strings, enums, lists and options through --set.
    let cfg = set(&[
        "network.name=segm-rl",
        "rainbow.loss=l2",
        "network.stage_points=[512, 128, 64]",
        "sensor.fov_v_deg=45",
        "run.name=abc",
    ])
    .unwrap();
    assert_eq!(cfg.network.name.to_string(), "segm-rl");
    assert_eq!(cfg.network.stage_points, vec![512, 128, 64]);
    assert_eq!(cfg.sensor.fov_v_deg, Some(45.0));
    assert_eq!(cfg.run.name, "abc");
}

#[test]
fn a_typo_in_a_file_key_names_the_field_and_the_file() {
    let dir = tempfile::tempdir().unwrap();
    let path = write(&dir, "typo.toml", "[sensor]\nwidht = 64\n");
    let err = Config::resolve(Preset::Cpu, Some(&path), &[]).unwrap_err();
    match &err {
        ConfigError::Field { field, origin, message } => {
            assert_eq!(field, "sensor.widht");
            assert_eq!(origin, &Origin::File(path.clone()));
            assert!(message.contains("width"), "suggests the known fields: {message}");
        }
        other => panic!("expected a field error, got {other}"),
    }
    let text = err.to_string();
    assert!(text.contains("sensor.widht") && text.contains("typo.toml"), "{text}");
    // An unknown section, too.
    let path = write(&dir, "sec.toml", "[sensr]\nwidth = 64\n");
    let err = Config::resolve(Preset::Cpu, Some(&path), &[]).unwrap_err();
    assert!(err.to_string().contains("sensr"), "{err}");
}

#[test]
fn the_action_count_is_not_a_setting() {
    // One action count (common::action::Action::COUNT): a run cannot ask the network for another.
    let err = set(&["network.actions=4"]).unwrap_err();
    assert_eq!(err.fields(), vec!["network.actions".to_string()], "{err}");
    assert!(err.to_string().contains("--set network.actions=4"), "{err}");
    // A run directory's config.toml written before the field was removed still loads if it says 6,
    // and is refused, naming the field and the file, if it says anything else.
    let dir = tempfile::tempdir().unwrap();
    let full = Config::preset(Preset::Cpu).to_toml();
    let legacy = full.replacen("[network]\n", "[network]\nactions = 6\n", 1);
    assert_ne!(legacy, full, "the [network] table is where the old field was");
    let path = write(&dir, "old.toml", &legacy);
    assert_eq!(Config::from_toml_file(&path).unwrap(), Config::preset(Preset::Cpu));
    let path = write(&dir, "bad.toml", &full.replacen("[network]\n", "[network]\nactions = 4\n", 1));
    let err = Config::from_toml_file(&path).unwrap_err();
    assert_eq!(err.fields(), vec!["network.actions".to_string()], "{err}");
    assert!(err.to_string().contains("bad.toml"), "{err}");
}

#[test]
fn wrong_types_are_rejected_with_the_field() {
    for (arg, field) in [
        ("sensor.width=\"wide\"", "sensor.width"),
        ("rainbow.lr=fast", "rainbow.lr"),
        ("rainbow.loss=l3", "rainbow.loss"),
        ("network.name=encdec-xyz-rl", "network.name"),
        ("env.collision_free=3", "env.collision_free"),
    ] {
        let err = set(&[arg]).unwrap_err();
        assert_eq!(err.fields(), vec![field.to_string()], "{arg}: {err}");
        assert!(err.to_string().contains(&format!("--set {arg}")), "names the origin: {err}");
    }
}

#[test]
fn every_range_rule_rejects_and_names_its_field() {
    let cases: &[(&[&str], &str)] = &[
        (&["scenario.name="], "scenario.name"),
        (&["sensor.width=0"], "sensor.width"),
        (&["transport.kind=zenoh"], "transport.listen"),
        (
            &[
                "transport.kind=zenoh",
                "transport.listen=[\"tcp/10.0.0.1:7447\"]",
                "transport.connect=[\"tcp/10.0.0.1:7447\"]",
            ],
            "transport.listen",
        ),
        (&["transport.listen=[\"tcp/10.0.0.1:7447\"]"], "transport.kind"),
        (&["transport.kind=zenoh", "transport.connect=[\"udp/10.0.0.1:7447\"]"], "transport.connect"),
        (&["transport.kind=zenoh", "transport.connect=[\"tcp/nohost\"]"], "transport.connect"),
        (&["transport.host=a/b"], "transport.host"),
        (&["transport.namespace="], "transport.namespace"),
        (&["transport.password=x"], "transport.password"),
        (&["transport.user=u", "transport.host=v"], "transport.user"),
        (&["transport.kind=zenoh", "transport.listen=[\"tcp/10.0.0.1:7447\"]"], "transport.listen"),
        (
            &["transport.kind=zenoh", "transport.connect=[\"tls/10.0.0.1:7447\"]", "transport.tls_ca=\"\""],
            "transport.tls_ca",
        ),
        (
            &["transport.kind=zenoh", "transport.connect=[\"tcp/10.0.0.1:7447\"]", "transport.tls_key=k.pem"],
            "transport.tls_key",
        ),
        (&["transport.window=0"], "transport.window"),
        (&["transport.link_timeout_ms=10"], "transport.link_timeout_ms"),
        (&["transport.max_rate_per_host=0"], "transport.max_rate_per_host"),
        (&["sensor.height=0"], "sensor.height"),
        (&["sensor.fov_h_deg=180"], "sensor.fov_h_deg"),
        (&["sensor.fov_v_deg=0"], "sensor.fov_v_deg"),
        (&["sensor.range_min=-1"], "sensor.range_min"),
        (&["sensor.range_max=0.1"], "sensor.range_max"),
        (&["sensor.mount_height=0"], "sensor.mount_height"),
        (&["cloud.voxel=0"], "cloud.voxel"),
        (&["cloud.voxel=-0.1"], "cloud.voxel"),
        (&["cloud.max_points=0"], "cloud.max_points"),
        (&["reward.target_weight=-1"], "reward.target_weight"),
        (&["reward.background_weight=nan"], "reward.background_weight"),
        (&["env.episode_steps=0"], "env.episode_steps"),
        (&["network.features=3"], "network.features"),
        (&["network.stage_points=[]"], "network.stage_points"),
        (&["network.stage_points=[256, 300, 16]"], "network.stage_points"),
        (&["cloud.max_points=600"], "network.stage_points"),
        (&["network.knn=2"], "network.knn"),
        (&["network.transformers_per_stage=0"], "network.transformers_per_stage"),
        (&["network.atoms=1"], "network.atoms"),
        (&["network.v_min=10", "network.v_max=10"], "network.v_max"),
        (&["network.v_min=530", "network.v_max=0"], "network.v_max"),
        (&["network.dropout=1"], "network.dropout"),
        (&["rainbow.episodes=0"], "rainbow.episodes"),
        (&["rainbow.epsilon_start=1.5"], "rainbow.epsilon_start"),
        (&["rainbow.epsilon_end=-0.1"], "rainbow.epsilon_end"),
        (&["rainbow.batch_size=0"], "rainbow.batch_size"),
        (&["rainbow.lr=-1e-4"], "rainbow.lr"),
        (&["rainbow.lr=0"], "rainbow.lr"),
        (&["rainbow.adam_eps=0"], "rainbow.adam_eps"),
        (&["rainbow.grad_clip=-1"], "rainbow.grad_clip"),
        (&["rainbow.n_step=0"], "rainbow.n_step"),
        (&["rainbow.gamma=0"], "rainbow.gamma"),
        (&["rainbow.gamma=1.01"], "rainbow.gamma"),
        (&["rainbow.target_update_every=0"], "rainbow.target_update_every"),
        (&["replay.capacity=10", "replay.min_size=20"], "replay.min_size"),
        (&["replay.min_size=0"], "replay.min_size"),
        (&["replay.samples_per_insert=-1"], "replay.samples_per_insert"),
        (&["replay.priority_exponent=1.5"], "replay.priority_exponent"),
        (&["replay.is_beta_start=-0.1"], "replay.is_beta_start"),
        (&["replay.deadline_ms=0"], "replay.deadline_ms"),
        (&["replay.service_prefix=a/b"], "replay.service_prefix"),
        (&["actors.count=0"], "actors.count"),
        (&["actors.weight_poll_steps=0"], "actors.weight_poll_steps"),
        (&["learner.publish_every=0"], "learner.publish_every"),
        (&["learner.checkpoint_minutes=0"], "learner.checkpoint_minutes"),
        (&["learner.keep_checkpoints=0"], "learner.keep_checkpoints"),
        (&["run.root="], "run.root"),
        (&["run.name=a b"], "run.name"),
    ];
    for (args, field) in cases {
        match set(args) {
            Err(ConfigError::Invalid(problems)) => {
                let p = problems
                    .iter()
                    .find(|p| p.field == *field)
                    .unwrap_or_else(|| panic!("{args:?}: no problem for {field} in {problems:?}"));
                assert!(matches!(p.origin, Origin::Set(_)), "{args:?}: origin {:?}", p.origin);
            }
            Err(other) => panic!("{args:?}: expected a range error for {field}, got {other}"),
            Ok(_) => panic!("{args:?}: accepted, expected a range error for {field}"),
        }
    }
}

/// Secure by default (issue 29): a learner host listening beyond loopback without authentication
/// is refused unless `transport.insecure` is set on purpose; loopback, a dictionary, or the flag
/// make it acceptable; and no secret is ever written with the config.
#[test]
fn an_open_learner_host_is_refused_unless_insecure_and_no_secret_is_written() {
    let base = ["transport.kind=zenoh".to_string()];
    let with = |extra: &[&str]| {
        let mut v = base.to_vec();
        v.extend(extra.iter().map(|s| s.to_string()));
        Config::resolve(Preset::Cpu, None, &v)
    };
    for open in ["tcp/0.0.0.0:7447", "tcp/10.0.0.1:7447", "tls/learner:7447", "tcp/[2001:db8::1]:7447"] {
        let l = format!("transport.listen=[\"{open}\"]");
        let tls = ["transport.tls_ca=ca.pem", "transport.tls_cert=c.pem", "transport.tls_key=k.pem"];
        let mut args = vec![l.as_str()];
        if open.starts_with("tls/") {
            args.extend(tls);
        }
        let err = with(&args).unwrap_err().to_string();
        assert!(err.contains("transport.listen") && err.contains("transport.insecure"), "{open}: {err}");
        let mut ok = args.clone();
        ok.push("transport.insecure=true");
        with(&ok).unwrap_or_else(|e| panic!("{open} with insecure: {e}"));
        let mut ok = args.clone();
        ok.push("transport.dictionary_file=/etc/pointseek/users.txt");
        with(&ok).unwrap_or_else(|e| panic!("{open} with a dictionary: {e}"));
    }
    for lo in ["tcp/127.0.0.1:7447", "tcp/localhost:7447", "tcp/[::1]:7447"] {
        with(&[&format!("transport.listen=[\"{lo}\"]")]).unwrap_or_else(|e| panic!("{lo}: {e}"));
    }
    // The password is refused as a field (it would be in `ps`, the run's config and checkpoints)…
    let err = with(&["transport.connect=[\"tcp/10.0.0.1:7447\"]", "transport.password=hunter2"]).unwrap_err();
    assert!(err.to_string().contains("transport.password_file"), "{err}");
    // …and a config that carries one from an old file is never written back with it.
    let mut cfg = Config::preset(Preset::Cpu);
    cfg.transport.password = "hunter2".into();
    assert!(!cfg.to_toml().contains("hunter2"));
    // Old configs (models/*/config.toml: `password = ""`) still load.
    let old = Config::preset(Preset::Cpu).to_toml().replace("[transport]\n", "[transport]\npassword = \"\"\n");
    assert!(old.contains("password = \"\""));
    Config::from_toml_str(&old, std::path::Path::new("old.toml")).unwrap();
}

/// An actor host's password comes from a 0600 file (or the environment), never from the config;
/// one connecting beyond loopback without any is refused unless insecure.
#[test]
fn an_actor_host_reads_its_password_from_a_private_file_and_refuses_to_connect_openly_without() {
    use common::config::transport::SecretError;
    use std::os::unix::fs::PermissionsExt;
    let dir = tempfile::tempdir().unwrap();
    let mut t = Config::preset(Preset::Cpu).transport;
    t.kind = common::config::TransportKind::Zenoh;
    t.connect = vec!["tcp/10.0.0.1:7447".into()];
    // (POINTSEEK_ZENOH_PASSWORD is not set in the test environment.)
    if std::env::var_os(common::config::transport::PASSWORD_ENV).is_none() {
        assert!(matches!(t.secrets("node-a"), Err(SecretError::NoPassword(_))));
        t.insecure = true;
        assert_eq!(t.secrets("node-a").unwrap().login, None);
        t.insecure = false;
    }
    let f = dir.path().join("node-a.password");
    std::fs::write(&f, "s3cret\n").unwrap();
    std::fs::set_permissions(&f, std::fs::Permissions::from_mode(0o644)).unwrap();
    t.password_file = dir.path().join("{host}.password").display().to_string();
    let err = t.secrets("node-a").unwrap_err();
    assert!(matches!(err, SecretError::Exposed { .. }) && err.to_string().contains("chmod 600"), "{err}");
    std::fs::set_permissions(&f, std::fs::Permissions::from_mode(0o600)).unwrap();
    assert_eq!(t.secrets("node-a").unwrap().login, Some(("node-a".into(), "s3cret".into())));
    assert!(matches!(t.secrets("node-b"), Err(SecretError::Read { .. })), "{{host}} names each host's own file");
    // A TLS key others may read is refused too (Zenoh reads it; we check its mode).
    let key = dir.path().join("node-a.key");
    std::fs::write(&key, "-----BEGIN PRIVATE KEY-----\n").unwrap();
    std::fs::set_permissions(&key, std::fs::Permissions::from_mode(0o644)).unwrap();
    t.tls_key = dir.path().join("{host}.key").display().to_string();
    assert!(matches!(t.secrets("node-a"), Err(SecretError::Exposed { field: "transport.tls_key", .. })));
    std::fs::set_permissions(&key, std::fs::Permissions::from_mode(0o400)).unwrap();
    assert!(t.secrets("node-a").is_ok());
    t.tls_key.clear();
    // The learner host's dictionary: private, well-formed.
    let mut l = Config::preset(Preset::Cpu).transport;
    l.kind = common::config::TransportKind::Zenoh;
    l.listen = vec!["tcp/10.0.0.1:7447".into()];
    let d = dir.path().join("users.txt");
    common::run::write_atomic_private(&d, b"node-a:s3cret\n# comment\nnode-b:other\n").unwrap();
    l.dictionary_file = d.display().to_string();
    assert_eq!(l.secrets("learner").unwrap().users.len(), 2);
    common::run::write_atomic_private(&d, b"node-a\n").unwrap();
    assert!(matches!(l.secrets("learner"), Err(SecretError::Malformed { .. })));
}

/// A run's config.toml is readable by its owner only, and nothing the repository ships (models'
/// configs included) holds a password.
#[test]
fn the_run_config_is_private_and_no_model_holds_a_secret() {
    use std::os::unix::fs::PermissionsExt;
    let dir = tempfile::tempdir().unwrap();
    let run = common::run::RunDir::create(&dir.path().join("r"), &Config::preset(Preset::Cpu)).unwrap();
    let mode = std::fs::metadata(run.config_path()).unwrap().permissions().mode() & 0o777;
    assert_eq!(mode, 0o600, "config.toml mode {mode:o}");
    let models = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../models");
    let mut stack = vec![models];
    let mut configs = 0;
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d).unwrap().map(Result::unwrap) {
            let p = e.path();
            if p.is_dir() {
                stack.push(p);
            } else if p.file_name().is_some_and(|n| n == "config.toml") {
                configs += 1;
                // Textually: archived models predate fields the config has since refused.
                for line in std::fs::read_to_string(&p).unwrap().lines() {
                    let l = line.replace(' ', "");
                    assert!(!l.starts_with("password=") || l == "password=\"\"", "{} holds a password", p.display());
                }
            }
        }
    }
    assert!(configs > 0, "no model configs found");
}

/// The learned reward needs a discriminator: the paper preset ships none.
#[test]
fn the_learned_reward_without_a_discriminator_is_refused() {
    match Config::resolve(Preset::Paper, None, &["reward.labels=discriminator".into()]) {
        Err(ConfigError::Invalid(p)) => assert!(p.iter().any(|p| p.field == "reward.discriminator"), "{p:?}"),
        other => panic!("expected a range error for reward.discriminator, got {other:?}"),
    }
    let cpu = Config::preset(Preset::Cpu);
    assert_eq!(cpu.reward.labels, common::config::LabelSource::Discriminator, "the cpu preset's reward is learned");
    assert_eq!(cpu.reward.discriminator.as_deref(), Some("models/discriminator-cpu"));
}

/// The label-keyed filter's two leaves are gone (issue 26): a config that still names them is
/// refused naming the field and the one that replaced it.
#[test]
fn the_label_keyed_voxel_fields_are_refused_naming_cloud_voxel() {
    for old in ["cloud.voxel_target=0.4", "cloud.voxel_background=1.5"] {
        let err = set(&[old]).unwrap_err().to_string();
        assert!(err.contains(old.split('=').next().unwrap()) && err.contains("`voxel`"), "{err}");
    }
}

#[test]
fn unreadable_files_and_bad_set_syntax_are_clear_errors() {
    let dir = tempfile::tempdir().unwrap();
    let missing = dir.path().join("nope.toml");
    let err = Config::resolve(Preset::Cpu, Some(&missing), &[]).unwrap_err();
    assert!(matches!(err, ConfigError::Read { .. }) && err.to_string().contains("nope.toml"), "{err}");
    let bad = write(&dir, "bad.toml", "[sensor\nwidth = 3\n");
    let err = Config::resolve(Preset::Cpu, Some(&bad), &[]).unwrap_err();
    assert!(matches!(err, ConfigError::Syntax { .. }) && err.to_string().contains("bad.toml"), "{err}");
    for arg in ["rainbow.lr", "=3", "rainbow..lr=3", "rainbow.lr.x=3"] {
        assert!(set(&[arg]).is_err(), "{arg} accepted");
    }
}

/// The supervisor of a learner host that would listen openly refuses to start, writes no run
/// directory, and says how to secure it; an actor host without a password likewise.
#[test]
fn supervise_refuses_an_open_multi_host_run_before_writing_anything() {
    let dir = tempfile::tempdir().unwrap();
    for (role, field) in [
        ("transport.listen=[\"tcp/0.0.0.0:7447\"]", "transport.dictionary_file"),
        ("transport.connect=[\"tcp/10.0.0.1:7447\"]", "transport.password_file"),
    ] {
        let run = dir.path().join(crate::util::unique("open"));
        let out = Command::new(crate::util::bin("supervise"))
            .args(["--actors", "1", "--no-progress", "--run-dir"])
            .arg(&run)
            .args(["--set", "transport.kind=zenoh", "--set", role])
            .env_remove(common::config::transport::PASSWORD_ENV)
            .env("RUST_BACKTRACE", "0")
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success(), "{role}: started");
        assert!(err.contains(field) && err.contains("transport.insecure"), "{role}: {err}");
        assert!(!run.exists(), "{role}: a run directory was written");
    }
}

#[test]
fn learner_config_cli_prints_the_resolved_config_and_rejects_typos() {
    let out = Command::new(crate::util::bin("learner"))
        .args(["config", "--preset", "paper", "--print", "--set", "rainbow.gamma=0.95"])
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let dir = tempfile::tempdir().unwrap();
    let path = write(&dir, "printed.toml", &String::from_utf8(out.stdout).unwrap());
    let printed = Config::from_toml_file(&path).unwrap();
    let mut expected = Config::preset(Preset::Paper);
    expected.rainbow.gamma = 0.95;
    assert_eq!(printed, expected);

    let typo = write(&dir, "typo.toml", "[rainbow]\nlearning_rate = 1e-3\n");
    let out = Command::new(crate::util::bin("learner"))
        .args(["config", "--config"])
        .arg(&typo)
        .env("RUST_BACKTRACE", "0")
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("rainbow.learning_rate") && err.contains("typo.toml"), "{err}");
}

#[test]
fn learning_rate_schedule_is_linear_then_flat() {
    let mut r = Config::preset(Preset::Cpu).rainbow;
    (r.lr, r.lr_end, r.lr_decay_updates) = (1e-3, 1e-4, 1000);
    assert_eq!(r.lr_at(0), 1e-3);
    assert!((r.lr_at(500) - 5.5e-4).abs() < 1e-12);
    assert!((r.lr_at(1000) - 1e-4).abs() < 1e-12);
    assert!((r.lr_at(10_000) - 1e-4).abs() < 1e-12);
    let p = Config::preset(Preset::Paper).rainbow;
    assert_eq!(p.lr_decay_updates, 0, "the paper's rate is constant");
    assert_eq!(p.lr_at(1_000_000), 1e-6);
    let e = Config::resolve(Preset::Cpu, None, &["rainbow.lr_end=0".into()]).unwrap_err().to_string();
    assert!(e.contains("rainbow.lr_end"), "{e}");
}

#[test]
fn config_compatibility_names_the_first_differing_field_and_the_network_fingerprint_follows_the_network() {
    let a = Config::default();
    assert!(common::config::first_difference(&a.compatibility(), &a.compatibility()).is_none());
    let mut lr = a.clone();
    lr.rainbow.lr *= 2.0;
    lr.actors.count += 3;
    assert!(
        common::config::first_difference(&a.compatibility(), &lr.compatibility()).is_none(),
        "the learner's and the actors' own settings are no host's business"
    );
    assert_eq!(a.network_fingerprint(), lr.network_fingerprint());
    let mut net = a.clone();
    net.network.features += 1;
    assert_eq!(
        common::config::first_difference(&a.compatibility(), &net.compatibility()),
        Some(("network.features".into(), a.network.features.to_string(), net.network.features.to_string()))
    );
    assert_ne!(a.network_fingerprint(), net.network_fingerprint());
    let mut reward = a.clone();
    reward.reward.labels = common::config::LabelSource::Oracle;
    reward.env.episode_steps += 1;
    let d = common::config::first_difference(&a.compatibility(), &reward.compatibility()).unwrap();
    assert!(d.0 == "reward.labels" || d.0 == "env.episode_steps", "{d:?}");
    assert_eq!(
        a.network_fingerprint(),
        reward.network_fingerprint(),
        "only the network is in the weights' fingerprint"
    );
    // A field only one side has (a newer build's) is named too.
    let mut extra = a.compatibility();
    extra.push(("network.new_field".into(), "1".into()));
    assert_eq!(
        common::config::first_difference(&a.compatibility(), &extra),
        Some(("network.new_field".into(), "(absent)".into(), "1".into()))
    );
}

/// Issue 45 item 5: a secret file's mode was checked, not who could have written or swapped it.
/// Now a secret must resolve to a regular file owned by this user or root, behind links and
/// directories of this user or root that no one else may write (sticky directories excepted);
/// the layout Kubernetes projects a Secret in (a sticky root-owned volume, `key -> ..data/key`,
/// `..data -> ..<timestamp>`, files root-owned 0440 with the pod's `fsGroup`) is admitted. The
/// cases with another owner need root to make (the suite runs as root in CI); others run always.
#[test]
fn secret_files_must_be_owned_and_kept_by_this_user_or_root() {
    use common::config::transport::{SecretError, check_secret_file};
    use std::os::unix::fs::{PermissionsExt, symlink};
    let field = "transport.password_file";
    let dir = tempfile::tempdir().unwrap();
    let mode = |p: &std::path::Path, m: u32| std::fs::set_permissions(p, std::fs::Permissions::from_mode(m)).unwrap();
    // SAFETY: geteuid/getegid have no preconditions.
    let (uid, gid) = unsafe { (libc::geteuid(), libc::getegid()) };
    // A private file of ours in a private directory: admitted, by absolute and relative path.
    let own = dir.path().join("own");
    std::fs::create_dir(&own).unwrap();
    mode(&own, 0o700);
    let f = own.join("a.password");
    std::fs::write(&f, "pw\n").unwrap();
    mode(&f, 0o600);
    check_secret_file(field, &f).unwrap();
    // Ours but in a directory anyone may write (not sticky): swappable, refused.
    let open = dir.path().join("open");
    std::fs::create_dir(&open).unwrap();
    mode(&open, 0o777);
    let g = open.join("b.password");
    std::fs::write(&g, "pw\n").unwrap();
    mode(&g, 0o600);
    let e = check_secret_file(field, &g).unwrap_err();
    assert!(matches!(e, SecretError::Untrusted { .. }) && e.to_string().contains("writable by group or others"), "{e}");
    // The same directory made sticky (as /tmp): others cannot replace our entries; admitted.
    mode(&open, 0o1777);
    check_secret_file(field, &g).unwrap();
    // Others may read: refused as before.
    mode(&g, 0o604);
    assert!(matches!(check_secret_file(field, &g), Err(SecretError::Exposed { .. })));
    mode(&g, 0o600);
    // Kubernetes' projected Secret volume, fsGroup = our group.
    let vol = dir.path().join("vol");
    let stamp = vol.join("..2026_12_24_18_00_00.123456789");
    std::fs::create_dir_all(&stamp).unwrap();
    mode(&vol, 0o1777);
    mode(&stamp, 0o755);
    let key = stamp.join("node-a.password");
    std::fs::write(&key, "pw\n").unwrap();
    mode(&key, 0o440);
    symlink(stamp.file_name().unwrap(), vol.join("..data")).unwrap();
    symlink("..data/node-a.password", vol.join("node-a.password")).unwrap();
    if uid == 0 {
        check_secret_file(field, &vol.join("node-a.password")).unwrap();
        // The same file with a group we are not in: its readers are people we do not know.
        std::os::unix::fs::chown(&key, Some(0), Some(54321)).unwrap();
        assert!(matches!(check_secret_file(field, &vol.join("node-a.password")), Err(SecretError::Exposed { .. })));
        std::os::unix::fs::chown(&key, Some(0), Some(gid)).unwrap();
        check_secret_file(field, &vol.join("node-a.password")).unwrap();
        // Another unprivileged user's file (0600, so only they can write it): refused.
        let theirs = own.join("c.password");
        std::fs::write(&theirs, "pw\n").unwrap();
        mode(&theirs, 0o600);
        std::os::unix::fs::chown(&theirs, Some(65534), Some(65534)).unwrap();
        let e = check_secret_file(field, &theirs).unwrap_err();
        assert!(e.to_string().contains("it belongs to uid 65534"), "{e}");
        // Our file in a directory another user owns (they can rename it away and put theirs).
        let their_dir = dir.path().join("theirs");
        std::fs::create_dir(&their_dir).unwrap();
        mode(&their_dir, 0o755);
        let h = their_dir.join("d.password");
        std::fs::write(&h, "pw\n").unwrap();
        mode(&h, 0o600);
        std::os::unix::fs::chown(&their_dir, Some(65534), Some(65534)).unwrap();
        let e = check_secret_file(field, &h).unwrap_err();
        assert!(e.to_string().contains("belongs to uid 65534") && e.to_string().contains("directory"), "{e}");
        // A link another user made, pointing at our good file: refused.
        let l = open.join("e.password");
        symlink(&f, &l).unwrap();
        std::os::unix::fs::lchown(&l, Some(65534), Some(65534)).unwrap();
        let e = check_secret_file(field, &l).unwrap_err();
        assert!(e.to_string().contains("the link") && e.to_string().contains("65534"), "{e}");
    } else {
        // Not root: the projected files are ours here, group-readable: refused (only root-owned
        // files may be group-readable).
        assert!(matches!(check_secret_file(field, &vol.join("node-a.password")), Err(SecretError::Exposed { .. })));
    }
}
