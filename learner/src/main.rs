//! `learner`: the pointseek learner process and its tools.

use anyhow::Result;
use clap::{Parser, Subcommand};
use common::config::ConfigArgs;

#[derive(Parser)]
#[command(name = "learner", version = learner::VERSION_LINE, about = "pointseek learner: Rainbow updates, checkpoints, weight broadcast")]
struct Cli {
    #[command(flatten)]
    log: common::logging::LogArgs,
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Subcommand)]
enum Cmd {
    /// Print the tch/libtorch versions, the threads libtorch uses and whether CUDA is usable.
    Info {
        /// Print one JSON object.
        #[arg(long)]
        json: bool,
    },
    /// Resolve a config (preset → file → --set) and validate it.
    Config {
        #[command(flatten)]
        config: ConfigArgs,
        /// Print the resolved config as TOML.
        #[arg(long)]
        print: bool,
    },
    /// Build a network with the resolved config's sizes and print its parameter count and size.
    Params {
        #[command(flatten)]
        config: ConfigArgs,
        /// The network (`Core-Repres+Tail`, e.g. encdec-css-rl, segm-rl); default: the config's.
        #[arg(long)]
        net: Option<common::config::NetworkName>,
        /// Print one JSON object with the fields net, params and mib.
        #[arg(long)]
        json: bool,
    },
    /// Train: sample batches from the run's replay server, update, publish weights, checkpoint.
    /// Stops on SIGTERM/SIGINT with a final checkpoint.
    Train {
        /// The run directory (its config.toml is used).
        #[arg(long)]
        run_dir: std::path::PathBuf,
        /// Continue from the newest good checkpoint in the run directory.
        #[arg(long)]
        resume: bool,
        /// Stop after this many updates in total.
        #[arg(long)]
        max_updates: Option<u64>,
    },
    /// Central inference (`actors.inference = "central"`): answer the run's actors' observations
    /// with batched forwards of the newest weights until SIGTERM/SIGINT (the supervisor starts it).
    Infer {
        /// The run directory (its config.toml is used).
        #[arg(long)]
        run_dir: std::path::PathBuf,
    },
    /// Time one whole Rainbow update (3 forwards, 1 backward, Adam) for the resolved config on
    /// synthetic full clouds, at each thread count; prints a table (or JSON) with speedups over
    /// the first thread count.
    BenchUpdate {
        #[command(flatten)]
        config: ConfigArgs,
        /// libtorch CPU thread counts to time (repeatable; the first is the baseline).
        #[arg(long = "threads", default_values_t = [1, 2])]
        threads: Vec<i32>,
        /// Timed updates per thread count (after two warm-up updates).
        #[arg(long, default_value_t = 20)]
        reps: usize,
        /// Print one JSON object.
        #[arg(long)]
        json: bool,
    },
    /// Time forward and forward+backward of each RL variant (cpu and paper presets, batch 16 and 1)
    /// and FPS vs CSS at the paper's sizes, on this machine's CPU.
    BenchNet {
        /// Repetitions per measurement with the cpu preset (after one warm-up).
        #[arg(long, default_value_t = 10)]
        reps: usize,
        /// Repetitions per measurement with the paper preset.
        #[arg(long, default_value_t = 2)]
        paper_reps: usize,
        /// Skip the paper-preset networks (they need several GB of memory and minutes).
        #[arg(long)]
        no_paper: bool,
        /// Time only these RL networks (repeatable); default: encdec-css-rl, encdec-fps-rl, segm-rl,
        /// classif-css-rl, classif-fps-rl.
        #[arg(long = "net")]
        nets: Vec<common::config::NetworkName>,
        /// libtorch CPU threads (default: libtorch's choice).
        #[arg(long)]
        threads: Option<i32>,
        /// Print one JSON object.
        #[arg(long)]
        json: bool,
    },
    /// Write the procedural dataset (primitive shapes; part labels for segmentation) in the
    /// official ModelNet40 / ShapeNet Parts HDF5 layout: ply_data_{train,test}<k>.h5,
    /// train_files.txt, test_files.txt, shape_names.txt. Deterministic for a seed.
    GenDataset {
        /// classification (8 primitive classes) or segmentation (6 objects, 14 part types).
        #[arg(long, value_enum)]
        task: learner::supervised::data::Task,
        /// Output directory (created; files of the same names are replaced atomically).
        #[arg(long)]
        out: std::path::PathBuf,
        /// Training clouds per class.
        #[arg(long, default_value_t = 100)]
        per_class: usize,
        /// Test clouds per class (default: a quarter of --per-class, at least 1).
        #[arg(long)]
        test_per_class: Option<usize>,
        /// Points per cloud (the official files: 2048).
        #[arg(long, default_value_t = 2048)]
        points: usize,
        /// Seed of every random choice.
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Print one JSON object describing what was written.
        #[arg(long)]
        json: bool,
    },
    /// Train a network with the supervised tail (classification: *-classif; segmentation: *-segm)
    /// on a dataset in the ModelNet40 / ShapeNet Parts HDF5 layout; test metrics per epoch,
    /// TensorBoard scalars, best checkpoint, exact resume (SIGINT/SIGTERM write a checkpoint;
    /// rerun with --resume). The network's sizes come from the config (`network.*`; its point
    /// count is network.stage_points[0] = cloud.max_points).
    TrainSupervised {
        #[command(flatten)]
        config: ConfigArgs,
        /// classification or segmentation.
        #[arg(long, value_enum)]
        task: learner::supervised::data::Task,
        /// The network, e.g. classif-css-classif, classif-fps-classif, encdec-css-classif, encdec-css-segm.
        #[arg(long)]
        net: common::config::NetworkName,
        /// The dataset directory (train_files.txt, test_files.txt and the .h5 files they list).
        #[arg(long)]
        data: std::path::PathBuf,
        /// The run directory (checkpoints, best/, metrics/epochs.csv, tensorboard/, result.json,
        /// table.md); default: runs/supervised-<task>-<net>.
        #[arg(long)]
        out: Option<std::path::PathBuf>,
        /// Epochs in total (a resumed run continues up to this number).
        #[arg(long, default_value_t = 20)]
        epochs: usize,
        /// Clouds per training batch.
        #[arg(long, default_value_t = 16)]
        batch_size: usize,
        /// Clouds per evaluation batch.
        #[arg(long, default_value_t = 32)]
        eval_batch: usize,
        /// Adam's learning rate at the start of the cosine schedule.
        #[arg(long, default_value_t = 1e-3)]
        lr: f64,
        /// The learning rate at the end of the last epoch.
        #[arg(long, default_value_t = 1e-5)]
        lr_end: f64,
        /// Seed of the initialisation, shuffles, augmentations and FPS.
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Train without augmentations (scale, translation, jitter).
        #[arg(long)]
        no_augment: bool,
        #[command(flatten)]
        fit: FitArgs,
        /// Print one JSON object at the end (task, net, epochs, seconds_per_epoch and the test metrics).
        #[arg(long)]
        json: bool,
    },
    /// Train the discriminator (EncDec-CSS+Segm, two classes: target and background; paper §4.5)
    /// on clouds gathered by `actor collect`: class-weighted cross entropy, validation accuracy,
    /// per-class precision/recall/IoU and wrong points per cloud after every epoch (padding
    /// excluded), TensorBoard scalars, the best checkpoint by target IoU, exact resume.
    TrainDiscriminator {
        #[command(flatten)]
        config: ConfigArgs,
        /// The training collection (actor collect --out).
        #[arg(long)]
        data: std::path::PathBuf,
        /// The validation collection (collected with another seed).
        #[arg(long)]
        val: std::path::PathBuf,
        /// The run directory (checkpoints/, best/, metrics/epochs.csv, tensorboard/, result.json);
        /// reward.discriminator names it. Default: runs/discriminator.
        #[arg(long)]
        out: Option<std::path::PathBuf>,
        /// The network (any *-segm network; the paper's discriminator is encdec-css-segm).
        #[arg(long, default_value = "encdec-css-segm")]
        net: common::config::NetworkName,
        /// Epochs in total (a resumed run continues up to this number).
        #[arg(long, default_value_t = 10)]
        epochs: usize,
        /// Clouds per training batch.
        #[arg(long, default_value_t = 32)]
        batch_size: usize,
        /// Clouds per validation batch.
        #[arg(long, default_value_t = 64)]
        eval_batch: usize,
        /// Train on the clouds after every K-th step of each episode (1: every cloud).
        #[arg(long, value_name = "K", default_value_t = 1)]
        stride: u32,
        /// Validate on the clouds after every K-th step of each validation episode.
        #[arg(long, value_name = "K", default_value_t = 1)]
        val_stride: u32,
        /// Adam's learning rate at the start of the cosine schedule.
        #[arg(long, default_value_t = 3e-3)]
        lr: f64,
        /// The learning rate at the end of the last epoch.
        #[arg(long, default_value_t = 1e-5)]
        lr_end: f64,
        /// Class weighting of the cross entropy: none, sqrt ((N / 2N_c)^½, default) or balanced (N / 2N_c).
        #[arg(long, value_enum, default_value = "sqrt")]
        class_weights: learner::discriminator::train::ClassWeights,
        /// Seed of the initialisation and shuffles.
        #[arg(long, default_value_t = 0)]
        seed: u64,
        #[command(flatten)]
        fit: FitArgs,
        /// Print {val_accuracy, target_iou, background_iou, wrong_points_per_cloud, epochs, seconds, …} at the end.
        #[arg(long)]
        json: bool,
    },
    /// Print the paper's supervised table (Markdown) from train-supervised result.json files.
    SupervisedTable {
        /// result.json files (or run directories holding one).
        #[arg(required = true)]
        results: Vec<std::path::PathBuf>,
        /// Also write the table to this file.
        #[arg(long)]
        out: Option<std::path::PathBuf>,
    },
}

fn main() -> Result<()> {
    let cli = Cli::parse();
    cli.log.init();
    match cli.cmd {
        Cmd::Info { json } => {
            let info = learner::TorchInfo::probe();
            if json {
                println!("{}", serde_json::to_string_pretty(&info)?);
            } else {
                println!("{info}");
            }
        }
        Cmd::Config { config, print } => {
            let cfg = config.resolve()?;
            if print {
                print!("{}", cfg.to_toml());
            } else {
                println!("config ok (preset {}, network {})", cfg.preset, cfg.network.name);
            }
        }
        Cmd::Params { config, net, json } => {
            let cfg = config.resolve()?;
            let name = net.unwrap_or(cfg.network.name);
            let (report, count) = nets::bench::params(&cfg.network, name)?;
            if json {
                println!("{}", serde_json::to_string(&report)?);
            } else {
                println!(
                    "{}: {} parameters ({:.1} M), {:.1} MiB with {} buffer elements (preset {})",
                    report.net,
                    report.params,
                    report.params as f64 / 1e6,
                    report.mib,
                    count.elements - count.params,
                    cfg.preset.name()
                );
            }
        }
        Cmd::Train { run_dir, resume, max_updates } => {
            let stop = common::run::stop_flag()?;
            let (dir, cfg) = common::run::RunDir::open(&run_dir)?;
            let _lock = dir.hold_lock()?;
            let mut learner = learner::train::open(&dir, &cfg, resume)?;
            let transport = replay::transport::Ipc::new(&dir.service_prefix(&cfg), &cfg.replay, cfg.cloud.max_points);
            let mut client = replay::client::LearnerClient::new(&transport, &cfg)?;
            let limits = learner::train::RunLimits { max_updates };
            learner::train::run(&mut learner, &mut client, &dir, &stop, &limits)?;
        }
        Cmd::Infer { run_dir } => {
            let stop = common::run::stop_flag()?;
            let (dir, cfg) = common::run::RunDir::open(&run_dir)?;
            let _lock = dir.hold_lock()?;
            let transport = replay::transport::Ipc::new(&dir.service_prefix(&cfg), &cfg.replay, cfg.cloud.max_points);
            let mut service = learner::inference::InferenceService::new(&cfg, &transport)?;
            tracing::info!(
                device = ?service.device(),
                max_batch = cfg.actors.inference_batch(),
                gather_us = cfg.actors.inference_gather_us,
                "inference service ready"
            );
            dir.mark_ready("inference")?;
            let r = service.run(&stop, Some(&dir.metrics().join("inference.json")));
            dir.clear_ready("inference");
            let s = r?;
            tracing::info!(
                answered = s.answered,
                batches = s.batches,
                mean_batch = s.mean_batch(),
                "inference service stopped"
            );
        }
        Cmd::BenchUpdate { config, threads, reps, json } => {
            let cfg = config.resolve()?;
            let r = learner::bench::bench_update(&cfg, &threads, reps)?;
            if json {
                println!("{}", serde_json::to_string_pretty(&r)?);
            } else {
                println!("{} ({} params), batch {}, {} points per cloud", r.net, r.params, r.batch_size, r.max_points);
                let f = &r.flops_per_update;
                println!(
                    "one update: {:.3} GFLOP ({:.3} forward, {:.3} backward; matrix products only)",
                    f.total() as f64 / 1e9,
                    f.forward as f64 / 1e9,
                    f.backward as f64 / 1e9
                );
                println!(
                    "{:>8} {:>10} {:>10} {:>10} {:>8} {:>10} {:>12} {:>9}",
                    "threads",
                    "median ms",
                    "min ms",
                    "updates/s",
                    "speedup",
                    "GFLOP/s",
                    format!("matmul{}", r.matmul_n),
                    "fraction"
                );
                for row in &r.rows {
                    println!(
                        "{:>8} {:>10.1} {:>10.1} {:>10.2} {:>8.2} {:>10.2} {:>12.2} {:>9.3}",
                        row.threads,
                        row.median_ms,
                        row.min_ms,
                        row.updates_per_second,
                        row.speedup,
                        row.achieved_gflops,
                        row.matmul_gflops,
                        row.fraction_of_matmul
                    );
                }
            }
        }
        Cmd::BenchNet { reps, paper_reps, no_paper, nets: only, threads, json } => {
            if let Some(t) = threads {
                tch::set_num_threads(t);
            }
            let report = nets::bench::run(reps, paper_reps, !no_paper, &only, |line| {
                if !json {
                    println!("{line}");
                }
            })?;
            if json {
                println!("{}", serde_json::to_string_pretty(&report)?);
            }
        }
        Cmd::GenDataset { task, out, per_class, test_per_class, points, seed, json } => {
            let cfg = learner::supervised::synthetic::GenConfig {
                task,
                per_class,
                test_per_class: test_per_class.unwrap_or((per_class / 4).max(1)),
                points,
                seed,
            };
            let bar = indicatif::ProgressBar::new(0);
            bar.set_style(
                indicatif::ProgressStyle::with_template("{prefix} [{bar:30}] {pos}/{len} clouds ({elapsed} < {eta})")?
                    .progress_chars("=> "),
            );
            bar.set_prefix(format!("gen-dataset {task}"));
            let summary = learner::supervised::synthetic::generate(&out, &cfg, |done, total| {
                bar.set_length(total as u64);
                bar.set_position(done as u64);
            })?;
            bar.finish_and_clear();
            if json {
                println!("{}", serde_json::to_string(&summary)?);
            } else {
                println!(
                    "{}: {} train + {} test clouds of {} points, {} classes{} in {}",
                    task,
                    summary.train_clouds,
                    summary.test_clouds,
                    summary.points,
                    summary.classes.len(),
                    if summary.part_types > 0 { format!(", {} part types", summary.part_types) } else { String::new() },
                    out.display()
                );
            }
        }
        Cmd::TrainSupervised {
            config,
            task,
            net,
            data,
            out,
            epochs,
            batch_size,
            eval_batch,
            lr,
            lr_end,
            seed,
            no_augment,
            fit,
            json,
        } => {
            let stop = common::run::stop_flag()?;
            let cfg = config.resolve()?;
            fit.set_threads(&cfg);
            let out = out.unwrap_or_else(|| std::path::PathBuf::from("runs").join(format!("supervised-{task}-{net}")));
            let opts = learner::supervised::train::SupervisedOptions {
                task,
                net,
                data,
                out: out.clone(),
                epochs,
                batch_size,
                eval_batch,
                lr,
                lr_end,
                seed,
                augment: (!no_augment).then(learner::supervised::data::Augment::default),
                session: fit.session(),
            };
            let mut print_epoch = |r: &learner::fit::EpochRecord, best: bool| {
                let metrics: Vec<String> = r.metrics.iter().map(|(k, v)| format!("{k} {:.2} %", 100.0 * v)).collect();
                say(&epoch_line(r, epochs, &metrics.join(", "), best), json);
            };
            match learner::supervised::train::run(&cfg, &opts, &stop, &mut print_epoch)? {
                Some(result) => {
                    if json {
                        println!("{}", serde_json::to_string(&result)?);
                    } else {
                        print!("{}", learner::supervised::table::markdown(std::slice::from_ref(&result)));
                        println!("results in {}", out.display());
                    }
                }
                None => eprintln!("stopped with a checkpoint in {}: rerun with --resume to continue", out.display()),
            }
        }
        Cmd::TrainDiscriminator {
            config,
            data,
            val,
            out,
            net,
            epochs,
            batch_size,
            eval_batch,
            stride,
            val_stride,
            lr,
            lr_end,
            class_weights,
            seed,
            fit,
            json,
        } => {
            let stop = common::run::stop_flag()?;
            let cfg = config.resolve()?;
            fit.set_threads(&cfg);
            let out = out.unwrap_or_else(|| std::path::PathBuf::from("runs").join("discriminator"));
            let opts = learner::discriminator::train::DiscriminatorOptions {
                net,
                data,
                val,
                out: out.clone(),
                epochs,
                batch_size,
                eval_batch,
                stride,
                val_stride,
                lr,
                lr_end,
                class_weights,
                seed,
                session: fit.session(),
            };
            let mut print_epoch = |r: &learner::fit::EpochRecord, best: bool| {
                let m = |k: &str| r.metrics.get(k).copied().unwrap_or(f64::NAN);
                let metrics = format!(
                    "accuracy {:.3} %, target IoU {:.3} %, background IoU {:.3} %, target P/R {:.2}/{:.2} %, background P/R {:.2}/{:.2} %, {:.2} wrong points per cloud",
                    100.0 * m("accuracy"),
                    100.0 * m("target_iou"),
                    100.0 * m("background_iou"),
                    100.0 * m("target_precision"),
                    100.0 * m("target_recall"),
                    100.0 * m("background_precision"),
                    100.0 * m("background_recall"),
                    m("wrong_points_per_cloud"),
                );
                say(&epoch_line(r, epochs, &metrics, best), json);
            };
            match learner::discriminator::train::run(&cfg, &opts, &stop, &mut print_epoch)? {
                Some(r) => {
                    if json {
                        println!("{}", serde_json::to_string_pretty(&r)?);
                    } else {
                        println!(
                            "best epoch {}: validation accuracy {:.3} %, target IoU {:.3} %, background IoU {:.3} %, {:.2} wrong points per cloud; {:.0} s; reward.discriminator = {}",
                            r.best_epoch,
                            100.0 * r.val_accuracy,
                            100.0 * r.target_iou,
                            100.0 * r.background_iou,
                            r.wrong_points_per_cloud,
                            r.seconds,
                            out.display()
                        );
                    }
                }
                None => eprintln!("stopped with a checkpoint in {}: rerun with --resume to continue", out.display()),
            }
        }
        Cmd::SupervisedTable { results, out } => {
            let mut rs = Vec::new();
            for p in results {
                let p = if p.is_dir() { p.join("result.json") } else { p };
                rs.push(learner::supervised::train::read_result(&p).map_err(anyhow::Error::msg)?);
            }
            let md = learner::supervised::table::markdown(&rs);
            print!("{md}");
            if let Some(o) = out {
                common::run::write_atomic(&o, md.as_bytes())
                    .map_err(|e| anyhow::anyhow!("writing {}: {e}", o.display()))?;
            }
        }
    }
    Ok(())
}

/// A progress line: on stdout, or as a log event when stdout carries JSON.
/// One epoch's progress line: `epoch e/E: loss L, <metrics>, train T s, eval V s[ (best)]`.
fn epoch_line(r: &learner::fit::EpochRecord, epochs: usize, metrics: &str, best: bool) -> String {
    format!(
        "epoch {}/{}: loss {:.4}, {metrics}, train {:.1} s, eval {:.1} s{}",
        r.epoch,
        epochs,
        r.train_loss,
        r.train_seconds,
        r.eval_seconds,
        if best { " (best)" } else { "" }
    )
}

fn say(line: &str, json: bool) {
    if json {
        tracing::info!("{line}");
    } else {
        println!("{line}");
    }
}

/// What both fit commands (`train-supervised`, `train-discriminator`) take besides their data.
#[derive(clap::Args)]
struct FitArgs {
    /// Continue the run in --out from its newest good checkpoint.
    #[arg(long)]
    resume: bool,
    /// Checkpoints kept (besides the best one).
    #[arg(long, default_value_t = 2)]
    keep: usize,
    /// libtorch intra-op threads (default: the config's learner.torch_threads; 0: libtorch's choice).
    #[arg(long)]
    threads: Option<usize>,
    /// Stop as on SIGTERM after this many training steps (for tests).
    #[arg(long, hide = true)]
    stop_after_steps: Option<u64>,
}

impl FitArgs {
    /// The fit session these flags ask for (progress bars on).
    fn session(&self) -> learner::fit::Session {
        learner::fit::Session {
            resume: self.resume,
            keep: self.keep,
            progress: true,
            stop_after_steps: self.stop_after_steps,
        }
    }

    /// Sets libtorch's intra-op threads from `--threads`, else from `learner.torch_threads`.
    fn set_threads(&self, cfg: &common::config::Config) {
        let threads = self.threads.unwrap_or(cfg.learner.torch_threads);
        if threads > 0 {
            tch::set_num_threads(threads as i32);
        }
    }
}
