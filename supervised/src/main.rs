//! `supervised`: the supervised benchmarks (the paper's classification and part-segmentation
//! table) and the discriminator's training, each subcommand one function.

use anyhow::Result;
use clap::{Args, Parser, Subcommand};
use common::config::ConfigArgs;

#[derive(Parser)]
#[command(name = "supervised", version = nets::VERSION_LINE, about = "pointseek supervised training: the paper's benchmarks and the discriminator")]
struct Cli {
    #[command(flatten)]
    log: common::logging::LogArgs,
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Subcommand)]
enum Cmd {
    /// Write the procedural dataset (primitive shapes; part labels for segmentation) in the
    /// official ModelNet40 / ShapeNet Parts HDF5 layout: ply_data_{train,test}<k>.h5,
    /// train_files.txt, test_files.txt, shape_names.txt. Deterministic for a seed.
    GenDataset(GenDatasetArgs),
    /// Train a network with the supervised tail (classification: *-classif; segmentation: *-segm)
    /// on a dataset in the ModelNet40 / ShapeNet Parts HDF5 layout; test metrics per epoch,
    /// TensorBoard scalars, best checkpoint, exact resume (SIGINT/SIGTERM write a checkpoint;
    /// rerun with --resume). The network's sizes come from the config (`network.*`; its point
    /// count is network.stage_points[0] = cloud.max_points).
    Train(TrainArgs),
    /// Train the discriminator (EncDec-CSS+Segm, two classes: target and background; paper §4.5)
    /// on clouds gathered by `actor collect`: class-weighted cross entropy, validation accuracy,
    /// per-class precision/recall/IoU and wrong points per cloud after every epoch (padding
    /// excluded), TensorBoard scalars, the best checkpoint by target IoU, exact resume.
    TrainDiscriminator(TrainDiscriminatorArgs),
    /// Print the paper's supervised table (Markdown) from `supervised train` result.json files files.
    Table(TableArgs),
}

/// The arguments of `supervised gen-dataset`.
#[derive(Args)]
struct GenDatasetArgs {
    /// classification (8 primitive classes) or segmentation (6 objects, 14 part types).
    #[arg(long, value_enum)]
    task: supervised::benchmark::data::Task,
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
}

/// The arguments of `supervised train`.
#[derive(Args)]
struct TrainArgs {
    #[command(flatten)]
    config: ConfigArgs,
    /// classification or segmentation.
    #[arg(long, value_enum)]
    task: supervised::benchmark::data::Task,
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
}

/// The arguments of `supervised train-discriminator`.
#[derive(Args)]
struct TrainDiscriminatorArgs {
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
    class_weights: supervised::discriminator::train::ClassWeights,
    /// Seed of the initialisation and shuffles.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    #[command(flatten)]
    fit: FitArgs,
    /// Print {val_accuracy, target_iou, background_iou, wrong_points_per_cloud, epochs, seconds, …} at the end.
    #[arg(long)]
    json: bool,
}

/// The arguments of `supervised table`.
#[derive(Args)]
struct TableArgs {
    /// result.json files (or run directories holding one).
    #[arg(required = true)]
    results: Vec<std::path::PathBuf>,
    /// Also write the table to this file.
    #[arg(long)]
    out: Option<std::path::PathBuf>,
}

fn main() -> Result<()> {
    let cli = Cli::parse();
    cli.log.init();
    match cli.cmd {
        Cmd::GenDataset(a) => gen_dataset(a),
        Cmd::Train(a) => train(a),
        Cmd::TrainDiscriminator(a) => train_discriminator(a),
        Cmd::Table(a) => table(a),
    }
}

fn gen_dataset(args: GenDatasetArgs) -> Result<()> {
    let GenDatasetArgs { task, out, per_class, test_per_class, points, seed, json } = args;
    let cfg = supervised::benchmark::synthetic::GenConfig {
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
    let summary = supervised::benchmark::synthetic::generate(&out, &cfg, |done, total| {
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
    Ok(())
}

fn train(args: TrainArgs) -> Result<()> {
    let TrainArgs {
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
    } = args;
    let stop = common::run::stop_flag()?;
    let cfg = config.resolve()?;
    fit.set_threads(&cfg);
    let out = out.unwrap_or_else(|| std::path::PathBuf::from("runs").join(format!("supervised-{task}-{net}")));
    let opts = supervised::benchmark::train::SupervisedOptions {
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
        augment: (!no_augment).then(supervised::benchmark::data::Augment::default),
        session: fit.session(),
    };
    let mut print_epoch = |r: &supervised::fit::EpochRecord, best: bool| {
        let metrics: Vec<String> = r.metrics.iter().map(|(k, v)| format!("{k} {:.2} %", 100.0 * v)).collect();
        say(&epoch_line(r, epochs, &metrics.join(", "), best), json);
    };
    match supervised::benchmark::train::run(&cfg, &opts, &stop, &mut print_epoch)? {
        Some(result) => {
            if json {
                println!("{}", serde_json::to_string(&result)?);
            } else {
                print!("{}", supervised::benchmark::table::markdown(std::slice::from_ref(&result)));
                println!("results in {}", out.display());
            }
        }
        None => eprintln!("stopped with a checkpoint in {}: rerun with --resume to continue", out.display()),
    }
    Ok(())
}

fn train_discriminator(args: TrainDiscriminatorArgs) -> Result<()> {
    let TrainDiscriminatorArgs {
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
    } = args;
    let stop = common::run::stop_flag()?;
    let cfg = config.resolve()?;
    fit.set_threads(&cfg);
    let out = out.unwrap_or_else(|| std::path::PathBuf::from("runs").join("discriminator"));
    let opts = supervised::discriminator::train::DiscriminatorOptions {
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
    let mut print_epoch = |r: &supervised::fit::EpochRecord, best: bool| {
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
    match supervised::discriminator::train::run(&cfg, &opts, &stop, &mut print_epoch)? {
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
    Ok(())
}

fn table(args: TableArgs) -> Result<()> {
    let TableArgs { results, out } = args;
    let mut rs = Vec::new();
    for p in results {
        let p = if p.is_dir() { p.join("result.json") } else { p };
        rs.push(supervised::benchmark::train::read_result(&p).map_err(anyhow::Error::msg)?);
    }
    let md = supervised::benchmark::table::markdown(&rs);
    print!("{md}");
    if let Some(o) = out {
        common::run::write_atomic(&o, md.as_bytes()).map_err(|e| anyhow::anyhow!("writing {}: {e}", o.display()))?;
    }
    Ok(())
}

/// A progress line: on stdout, or as a log event when stdout carries JSON.
/// One epoch's progress line: `epoch e/E: loss L, <metrics>, train T s, eval V s[ (best)]`.
fn epoch_line(r: &supervised::fit::EpochRecord, epochs: usize, metrics: &str, best: bool) -> String {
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

/// What both fit commands (`train`, `train-discriminator`) take besides their data.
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
    fn session(&self) -> supervised::fit::Session {
        supervised::fit::Session {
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
