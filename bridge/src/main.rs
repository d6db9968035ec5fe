//! The `bridge` binary: `bridge run --run-dir DIR` is the bridge of one host of a multi-host run
//! (its side, learner host or actor host, comes from the run's `transport` config); the
//! supervisor starts it when `transport.kind = "zenoh"`.

use std::path::PathBuf;
use std::time::Duration;

use anyhow::{Context, Result, bail};
use clap::{Parser, Subcommand};
use common::run::RunDir;

#[derive(Parser)]
#[command(name = "bridge", about = "pointseek's multi-host bridge (Zenoh between hosts, iceoryx2 on each host)")]
struct Cli {
    #[command(flatten)]
    log: common::logging::LogArgs,
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Subcommand)]
enum Cmd {
    /// Run this host's bridge for the run in DIR until SIGINT/SIGTERM.
    Run {
        /// The run directory (its config.toml says which side this host is).
        #[arg(long)]
        run_dir: PathBuf,
        /// Seconds an actor host keeps sending its buffer after a stop was asked for.
        #[arg(long, default_value_t = 5.0)]
        flush_s: f64,
    },
    /// Make a test cluster's secrets in DIR: a CA, a certificate and key per host (mutual TLS), a
    /// password per actor host and the learner host's users file; prints the config that uses them.
    MakeSecrets {
        /// Directory to write them to (created; refused if it already holds a CA).
        #[arg(long)]
        dir: PathBuf,
        /// The learner host's name (transport.host on the learner host).
        #[arg(long, default_value = "learner")]
        learner: String,
        /// An address actor hosts connect to the learner host by (DNS name or IP address; repeat),
        /// written into its certificate: the host part of their `tls/…` locator.
        #[arg(long = "learner-name")]
        learner_names: Vec<String>,
        /// An actor host's name (repeat): its user name, certificate and password file.
        #[arg(long = "actor", required = true)]
        actors: Vec<String>,
    },
    /// Bandwidth and CPU figures of the multi-host wire over loopback (table, or --json).
    Bench {
        /// Seconds of transitions to send (about 40 000 per second of it).
        #[arg(long, default_value_t = 3.0)]
        seconds: f64,
        /// Real points per observation (cpu preset 256; paper preset 1620).
        #[arg(long, default_value_t = 256)]
        points: usize,
        /// Parameters of the weights broadcast (cpu preset Classif-CSS+RL: 45 189; `learner params`).
        #[arg(long, default_value_t = 45_189)]
        weights_params: usize,
        /// Print one JSON object.
        #[arg(long)]
        json: bool,
    },
    /// The sender process of `bench` (started by it).
    #[command(hide = true)]
    BenchSend {
        #[arg(long)]
        connect: String,
        #[arg(long)]
        namespace: String,
        #[arg(long)]
        count: u64,
        #[arg(long)]
        points: usize,
    },
}

fn main() -> Result<()> {
    let cli = Cli::parse();
    cli.log.init();
    match cli.cmd {
        Cmd::Bench { seconds, points, weights_params, json } => bench(seconds, points, weights_params, json),
        Cmd::MakeSecrets { dir, learner, learner_names, actors } => make_secrets(dir, learner, learner_names, actors),
        Cmd::BenchSend { connect, namespace, count, points } => bench_send(connect, namespace, count, points),
        Cmd::Run { run_dir, flush_s } => run(run_dir, flush_s),
    }
}

/// `bridge bench`: the table (or JSON) of one loopback measurement.
fn bench(seconds: f64, points: usize, weights_params: usize, json: bool) -> Result<()> {
    let exe = std::env::current_exe().context("this binary's path")?;
    let r = bridge::bench::run(&exe, seconds, points, weights_params).context("bridge bench")?;
    if json {
        println!("{}", serde_json::to_string_pretty(&r)?);
    } else {
        println!("multi-host wire over loopback TCP (one actor-host sender process -> this learner-host side)");
        println!("{:<44} {:>14}", "quantity", "value");
        let rows: [(&str, String); 11] = [
            ("points per observation", r.points.to_string()),
            ("transition message bytes", r.transition_bytes.to_string()),
            ("wire bytes per transition (with envelope)", r.wire_bytes_per_transition.to_string()),
            ("transitions sent / admitted", format!("{} / {}", r.transitions, r.admitted)),
            ("transitions/s from one actor host", format!("{:.0}", r.transitions_per_second)),
            ("payload MB/s", format!("{:.1}", r.megabytes_per_second)),
            ("learner-host CPU us per transition", format!("{:.2}", r.learner_host_cpu_us_per_transition)),
            ("  of which the signature check (us)", format!("{:.2}", r.verify_us_per_transition)),
            ("actor-host signing us per transition", format!("{:.2}", r.sign_us_per_transition)),
            ("weights broadcast wire bytes", format!("{} ({} params)", r.weights_wire_bytes, r.weights_params)),
            ("weights broadcast ms (median of 15)", format!("{:.2}", r.weights_ms)),
        ];
        for (k, v) in rows {
            println!("{k:<44} {v:>14}");
        }
    }
    Ok(())
}

/// `bridge make-secrets`: a test cluster's CA, certificates and passwords, and the config lines.
fn make_secrets(dir: PathBuf, learner: String, learner_names: Vec<String>, actors: Vec<String>) -> Result<()> {
    let files = bridge::secrets::make(&dir, &learner, &learner_names, &actors)
        .with_context(|| format!("making secrets in {}", dir.display()))?;
    let d = dir.display();
    println!("wrote {} files to {d}; ca.key signs new hosts: keep it off the cluster", files.len());
    println!();
    println!("# every host");
    println!("transport.tls_ca = \"{d}/ca.pem\"");
    println!("transport.tls_cert = \"{d}/{{host}}.pem\"");
    println!("transport.tls_key = \"{d}/{{host}}.key\"");
    println!("# the learner host (transport.host = \"{learner}\"), listening on tls/<address>:7447");
    println!("transport.dictionary_file = \"{d}/users.txt\"");
    println!("# each actor host (transport.host = its name), connecting to tls/<learner-name>:7447");
    println!("transport.password_file = \"{d}/{{host}}.password\"");
    Ok(())
}

/// `bridge bench-send`: the benchmark's sender process.
fn bench_send(connect: String, namespace: String, count: u64, points: usize) -> Result<()> {
    bridge::bench::send(&connect, &namespace, count, points).context("bench sender")?;
    Ok(())
}

/// `bridge run`: this host's bridge, as its run directory's config says (actor host or learner host).
fn run(run_dir: PathBuf, flush_s: f64) -> Result<()> {
    let stop = common::run::stop_flag()?;
    let (dir, cfg) = RunDir::open(&run_dir)?;
    // Like every process of a run: refused while a supervisor it is not a child of holds it.
    let _lock = dir.hold_lock()?;
    let t = &cfg.transport;
    let ipc = transport::Ipc::of_run(&dir, &cfg);
    let ready = || {
        if let Err(e) = dir.mark_ready("bridge") {
            tracing::error!("writing the ready marker: {e}");
        }
    };
    if t.is_actor_host() {
        let host = common::run::host_name(t);
        let b = bridge::actor_host::ActorHost::new(&cfg, ipc, host)
            .with_incarnation_file(dir.root().join("bridge").join("incarnation"));
        let s = match b.run(&stop, Duration::from_secs_f64(flush_s.max(0.0)), ready) {
            Err(e @ bridge::BridgeError::Incompatible(_)) => {
                tracing::error!("{e}");
                eprintln!("bridge: {e}");
                dir.clear_ready("bridge");
                std::process::exit(common::run::EXIT_INCOMPATIBLE);
            }
            r => r.context("actor-host bridge")?,
        };
        tracing::info!(
            sent = s.sent,
            dropped = s.dropped,
            written_off = s.written_off,
            buffered = s.buffered,
            unverified = s.unverified,
            "actor-host bridge stopped"
        );
    } else if t.is_learner_host() {
        let b = bridge::learner_host::LearnerHost::new(&cfg, ipc, common::run::bridge_hosts_path(dir.root()));
        b.run(&stop, ready).context("learner-host bridge")?;
        tracing::info!("learner-host bridge stopped");
    } else {
        bail!(
            "{}: transport.kind is not \"zenoh\" with transport.listen or transport.connect set: \
             this run has no other hosts to bridge",
            dir.root().join("config.toml").display()
        );
    }
    dir.clear_ready("bridge");
    Ok(())
}
