//! `supervised train-discriminator`: the discriminator, EncDec-CSS+Segm with two part types (paper
//! §4.5, §5), trained on the labelled clouds `actor collect` gathered along random trajectories,
//! through the shared supervised loop of [`crate::fit`].
//!
//! * **Network**: the resolved config's `network` sizes with the name `encdec-css-segm` (or
//!   `--net`, any `*-segm` network) and `part_types = 2`; its input is `cloud.max_points` points,
//!   the collection's.
//! * **Data**: `--data` (training) and `--val` (validation) collections; both must have been
//!   collected with this config's `scenario`, `sensor` and `cloud` fields (refused naming the
//!   first field that differs), and every shard is verified before use.
//! * **Class imbalance**: targets are a minority of the points. The per-point cross entropy
//!   weighs each class by `(N / (2·N_c))^p` over the training set's real points (`N_c` of class
//!   `c`, `N` in all): `p = 1` is inverse frequency (`--class-weights balanced`), `p = ½` its
//!   square root (`sqrt`, the default: the rarer class is emphasised without trading much
//!   accuracy on the common one for it), `p = 0` plain cross entropy (`none`). The weights are
//!   printed and stored in `result.json`.
//! * **Padding**: padded points get the label −100, which the loss ignores; the metrics
//!   ([`super::metrics`]) count the first `len` points of each cloud only.
//! * **Metrics** (validation, after every epoch): accuracy, target and background IoU, per-class
//!   precision and recall, wrong points per cloud; the best checkpoint is kept by target IoU.
//! * **Output** (`--out`): as `supervised train` (`checkpoints/`, `best/checkpoints/`,
//!   `metrics/epochs.csv`, `tensorboard/`), every checkpoint carrying the `config.toml` it was
//!   trained with, plus `result.json`. `reward.discriminator` names this run directory (its best
//!   checkpoint is used) or one checkpoint directory.

use common::error::IoAt;
use std::collections::BTreeMap;
use std::path::PathBuf;
use std::sync::atomic::AtomicBool;
use std::time::Instant;

use common::config::{Config, Core, NetworkName, Repres, Tail};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use tch::{Device, Reduction, Tensor, nn};

use super::metrics::{Confusion, METRIC_NAMES};
use crate::fit::{self, EpochRecord, FitConfig, FitError, Trainable};
use nets::checkpoint::CONFIG_FILE;
use nets::discriminator::shards::{Clouds, Collection, ShardError, data_fingerprint, fingerprint_difference};
use nets::discriminator::{fingerprint, predictions};
use nets::optim::AdamConfig;

/// The discriminator's network name in the paper.
pub const DISCRIMINATOR_NET: NetworkName =
    NetworkName { core: Core::EncDec, repres: Some(Repres::Css), tail: Tail::Segm };

/// How the loss weighs the two classes (see the module docs).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum ClassWeights {
    /// Plain cross entropy.
    None,
    /// `(N / (2·N_c))^½`.
    Sqrt,
    /// `N / (2·N_c)` (inverse frequency).
    Balanced,
}

impl ClassWeights {
    /// The weights `[background, target]` for `background` and `target` points.
    pub fn weights(self, background: u64, target: u64) -> [f64; 2] {
        let n = (background + target) as f64;
        let p = match self {
            ClassWeights::None => 0.0,
            ClassWeights::Sqrt => 0.5,
            ClassWeights::Balanced => 1.0,
        };
        [background, target].map(|c| (n / (2.0 * c.max(1) as f64)).powf(p))
    }
}

/// Everything `train-discriminator` is asked.
#[derive(Debug, Clone)]
pub struct DiscriminatorOptions {
    /// The network (a `*-segm` one; the paper's is encdec-css-segm).
    pub net: NetworkName,
    /// The training collection.
    pub data: PathBuf,
    /// The validation collection.
    pub val: PathBuf,
    /// The run directory.
    pub out: PathBuf,
    /// Epochs in total.
    pub epochs: usize,
    /// Clouds per training batch.
    pub batch_size: usize,
    /// Clouds per validation batch.
    pub eval_batch: usize,
    /// Train on the clouds after every `stride`-th step of each episode (1: all). Consecutive
    /// clouds of an episode differ by one scan, so a stride trades little information for time.
    pub stride: u32,
    /// Validate on the clouds after every `val_stride`-th step of each validation episode.
    pub val_stride: u32,
    /// Adam's starting learning rate.
    pub lr: f64,
    /// The cosine schedule's final learning rate.
    pub lr_end: f64,
    /// The class weighting of the loss.
    pub class_weights: ClassWeights,
    /// Seed of the initialisation and the loop.
    pub seed: u64,
    /// Resume, checkpoints kept, progress, step budget.
    pub session: fit::Session,
}

/// The result of a finished run (`result.json`; `--json` prints it).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DiscriminatorResult {
    /// Validation accuracy of the best epoch (the kept checkpoint).
    pub val_accuracy: f64,
    /// Its target IoU.
    pub target_iou: f64,
    /// Its background IoU.
    pub background_iou: f64,
    /// Its mean wrongly labelled points per validation cloud.
    pub wrong_points_per_cloud: f64,
    /// Epochs trained.
    pub epochs: usize,
    /// Wall seconds of training and validation over all epochs (all sessions of a resumed run).
    pub seconds: f64,
    /// The best epoch (1-based).
    pub best_epoch: usize,
    /// Every metric of the best epoch.
    pub best: BTreeMap<String, f64>,
    /// Every metric of the last epoch.
    pub last: BTreeMap<String, f64>,
    /// The loss's class weights `[background, target]`.
    pub class_weights: [f64; 2],
    /// The best checkpoint's directory (what `reward.discriminator` uses).
    pub checkpoint: PathBuf,
    /// The network's name.
    pub net: String,
    /// Trainable parameters.
    pub params: u64,
    /// Training clouds (after the stride).
    pub train_clouds: usize,
    /// Validation clouds (after the validation stride).
    pub val_clouds: usize,
    /// The training and validation strides.
    pub strides: [u32; 2],
    /// Fraction of the training set's real points that are target points.
    pub train_target_fraction: f64,
    /// libtorch intra-op threads.
    pub threads: i32,
}

/// Why a discriminator run failed.
#[derive(Debug, thiserror::Error)]
pub enum DiscriminatorError {
    /// A collection could not be read.
    #[error(transparent)]
    Data(#[from] ShardError),
    /// The config or the options do not fit.
    #[error("{0}")]
    Config(String),
    /// The training loop failed.
    #[error(transparent)]
    Fit(#[from] FitError),
    /// An I/O error, with its file.
    #[error(transparent)]
    Io(#[from] common::error::PathIo),
}

struct Task<'a> {
    net: nets::Network,
    train: &'a Clouds,
    val: &'a Clouds,
    weights: Tensor,
    device: Device,
    eval_batch: usize,
}

/// A batch of clouds `idx` of `c`: the network input and the per-point labels (−100 on padding).
pub fn batch(c: &Clouds, idx: &[usize], device: Device) -> Result<(nets::Input, Vec<i64>), nets::NetError> {
    let n = c.n;
    let mut pts = Vec::with_capacity(idx.len() * n * 3);
    let mut labels = Vec::with_capacity(idx.len() * n);
    let mut counts = Vec::with_capacity(idx.len());
    for &i in idx {
        pts.extend_from_slice(&c.points[i * n * 3..(i + 1) * n * 3]);
        let l = c.len[i] as usize;
        labels
            .extend(c.labels[i * n..(i + 1) * n].iter().enumerate().map(|(k, &x)| if k < l { x as i64 } else { -100 }));
        counts.push(l as u32);
    }
    Ok((nets::Input::from_flat(&pts, &counts, n, device)?, labels))
}

impl Trainable for Task<'_> {
    fn train_len(&self) -> usize {
        self.train.count()
    }

    fn train_loss(&mut self, idx: &[usize], _rng: &mut ChaCha8Rng) -> Result<Tensor, FitError> {
        let (input, labels) = batch(self.train, idx, self.device)?;
        let logits = self.net.forward_supervised(&input, true)?;
        let target = Tensor::f_from_slice(&labels)?.f_to_device(self.device)?;
        Ok(logits.f_reshape([-1, 2])?.f_cross_entropy_loss(&target, Some(&self.weights), Reduction::Mean, -100, 0.0)?)
    }

    fn evaluate(&mut self) -> Result<Vec<f64>, FitError> {
        let _g = tch::no_grad_guard();
        let mut conf = Confusion::default();
        let all: Vec<usize> = (0..self.val.count()).collect();
        let n = self.val.n;
        for chunk in all.chunks(self.eval_batch) {
            let (input, _) = batch(self.val, chunk, self.device)?;
            let pred = predictions(&self.net.forward_supervised(&input, false)?)?;
            let (a, b) = (chunk[0] * n, (chunk[chunk.len() - 1] + 1) * n);
            conf.add(&pred, &self.val.labels[a..b], &self.val.len[chunk[0]..=chunk[chunk.len() - 1]], n);
        }
        Ok(conf.metrics())
    }

    fn metric_names(&self) -> Vec<String> {
        METRIC_NAMES.iter().map(|s| s.to_string()).collect()
    }

    fn best_metric(&self) -> String {
        "target_iou".into()
    }

    fn reseed(&mut self, seed: u64) {
        self.net.reseed(seed);
    }
}

/// The discriminator config of a training run: `cfg` with the network named `net` and two part
/// types.
pub fn discriminator_config(cfg: &Config, net: NetworkName) -> Config {
    let mut c = cfg.clone();
    c.network.name = net;
    c.network.part_types = 2;
    c
}

/// Runs (or resumes) a discriminator training: the result when every epoch ran, None when it
/// was stopped (a checkpoint to resume from is in `opts.out`).
pub fn run(
    cfg: &Config,
    opts: &DiscriminatorOptions,
    stop: &AtomicBool,
    on_epoch: &mut dyn FnMut(&EpochRecord, bool),
) -> Result<Option<DiscriminatorResult>, DiscriminatorError> {
    if opts.net.tail != Tail::Segm {
        return Err(DiscriminatorError::Config(format!(
            "--net {}: the discriminator needs a network with the segm tail (the paper's: encdec-css-segm)",
            opts.net
        )));
    }
    if opts.eval_batch == 0 {
        return Err(DiscriminatorError::Config("--eval-batch must be at least 1".into()));
    }
    let cfg = discriminator_config(cfg, opts.net);
    let want = data_fingerprint(&cfg);
    let (train, val) = load_data(opts, &want)?;
    if train.clouds.count() == 0 || val.clouds.count() == 0 {
        return Err(DiscriminatorError::Config("--data and --val must each hold at least one cloud".into()));
    }
    let (tp, p) = (train.clouds.target_points(), train.clouds.real_points());
    let weights = opts.class_weights.weights(p - tp, tp);
    tracing::info!(
        "class weights (background, target) = ({:.3}, {:.3}) for {:.2} % target points ({:?})",
        weights[0],
        weights[1],
        100.0 * tp as f64 / p.max(1) as f64,
        opts.class_weights
    );
    let device = nets::optim::device(&cfg).map_err(|e| DiscriminatorError::Config(e.to_string()))?;
    let vs = nn::VarStore::new(device);
    tch::manual_seed(opts.seed as i64);
    let net = nets::Network::new(&(vs.root() / "net"), &cfg.network, opts.seed)
        .map_err(|e| DiscriminatorError::Config(format!("network {}: {e}", opts.net)))?;
    let params = nets::param_count(&vs).params;
    std::fs::create_dir_all(&opts.out).at(&opts.out)?;
    let cfg_path = opts.out.join(CONFIG_FILE);
    common::run::write_atomic(&cfg_path, cfg.to_toml().as_bytes()).at(cfg_path)?;
    let mut task = Task {
        net,
        train: &train.clouds,
        val: &val.clouds,
        weights: Tensor::from_slice(&weights.map(|w| w as f32)).to_device(device),
        device,
        eval_batch: opts.eval_batch,
    };
    let fcfg = FitConfig {
        epochs: opts.epochs,
        batch_size: opts.batch_size,
        adam: AdamConfig { lr: opts.lr, beta1: 0.9, beta2: 0.999, eps: 1e-8, clip_norm: None },
        lr_end: opts.lr_end,
        seed: opts.seed,
        keep: opts.session.keep,
        progress: opts.session.progress,
        stop_after_steps: opts.session.stop_after_steps,
        attachments: vec![(CONFIG_FILE.to_string(), cfg.to_toml().into_bytes())],
    };
    let fp = run_fingerprint(&cfg, opts, &train, &val);
    let started = Instant::now();
    let outcome = fit::fit(&mut task, &vs, &fcfg, &opts.out, &fp, opts.session.resume, stop, on_epoch)?;
    if !outcome.completed {
        return Ok(None);
    }
    tracing::debug!(wall = started.elapsed().as_secs_f64(), "this session");
    let result = summarise(&outcome.state, opts, (&train, &val), weights, params);
    let path = opts.out.join("result.json");
    let json = serde_json::to_string_pretty(&result).expect("result serializes");
    common::run::write_atomic(&path, json.as_bytes()).at(path)?;
    Ok(Some(result))
}

/// The training and validation collections of `opts`, each checked against the config's data
/// fingerprint `want`, thinned to every `stride`-th step.
fn load_data(
    opts: &DiscriminatorOptions,
    want: &BTreeMap<String, String>,
) -> Result<(Collection, Collection), DiscriminatorError> {
    let load = |dir: &std::path::Path, flag: &str| -> Result<Collection, DiscriminatorError> {
        let bar = if opts.session.progress { indicatif::ProgressBar::new(0) } else { indicatif::ProgressBar::hidden() };
        bar.set_style(
            indicatif::ProgressStyle::with_template("reading {prefix} [{bar:30}] {pos}/{len} shards ({elapsed})")
                .expect("valid template")
                .progress_chars("=> "),
        );
        bar.set_prefix(flag.to_string());
        let c = Collection::open(dir, |done, total| {
            bar.set_length(total as u64);
            bar.set_position(done as u64);
        })?;
        bar.finish_and_clear();
        if let Some((field, diff)) = fingerprint_difference(&c.manifest.fingerprint, want) {
            return Err(DiscriminatorError::Config(format!(
                "{flag} {}: collected with {field} different from this config ({diff}, collection != config): pass the --preset/--config/--set the collection used",
                dir.display()
            )));
        }
        tracing::info!("{flag} {}: {}", dir.display(), c.describe());
        Ok(c)
    };
    let mut train = load(&opts.data, "--data")?;
    let mut val = load(&opts.val, "--val")?;
    if opts.stride > 1 || opts.val_stride > 1 {
        train.clouds = train.clouds.every_kth_step(opts.stride);
        val.clouds = val.clouds.every_kth_step(opts.val_stride);
        tracing::info!(
            train = train.clouds.count(),
            val = val.clouds.count(),
            "clouds after every {}-th (training) and {}-th (validation) step",
            opts.stride.max(1),
            opts.val_stride.max(1)
        );
    }
    Ok((train, val))
}

/// The fingerprint of a discriminator training: the network's, the data's and the training's.
fn run_fingerprint(
    cfg: &Config,
    opts: &DiscriminatorOptions,
    train: &Collection,
    val: &Collection,
) -> BTreeMap<String, String> {
    let mut fp = fingerprint(cfg);
    fp.insert("data".into(), train.describe());
    fp.insert("val".into(), val.describe());
    fp.insert(
        "training".into(),
        format!(
            "batch {} lr {} lr_end {} seed {} class weights {:?} strides {}/{}",
            opts.batch_size,
            opts.lr,
            opts.lr_end,
            opts.seed,
            opts.class_weights,
            opts.stride.max(1),
            opts.val_stride.max(1)
        ),
    );
    fp
}

/// The result of a finished training on `data` (training, validation) from its state: the best
/// epoch's metrics and checkpoint, the last epoch's, the time spent.
fn summarise(
    state: &fit::FitState,
    opts: &DiscriminatorOptions,
    (train, val): (&Collection, &Collection),
    class_weights: [f64; 2],
    params: u64,
) -> DiscriminatorResult {
    let (tp, p) = (train.clouds.target_points(), train.clouds.real_points());
    let h = &state.history;
    let best_epoch = state.best.map(|b| b.0).unwrap_or(0);
    let best = h.iter().find(|r| r.epoch == best_epoch).map(|r| r.metrics.clone()).unwrap_or_default();
    let get = |k: &str| best.get(k).copied().unwrap_or(f64::NAN);
    DiscriminatorResult {
        val_accuracy: get("accuracy"),
        target_iou: get("target_iou"),
        background_iou: get("background_iou"),
        wrong_points_per_cloud: get("wrong_points_per_cloud"),
        epochs: h.len(),
        seconds: h.iter().map(|r| r.train_seconds + r.eval_seconds).sum(),
        best_epoch,
        best: best.clone(),
        last: h.last().map(|r| r.metrics.clone()).unwrap_or_default(),
        class_weights,
        checkpoint: nets::checkpoint::CheckpointStore::new(&opts.out.join("best"), 1)
            .list()
            .into_iter()
            .next()
            .unwrap_or_default(),
        net: opts.net.to_string(),
        params,
        train_clouds: train.clouds.count(),
        val_clouds: val.clouds.count(),
        strides: [opts.stride.max(1), opts.val_stride.max(1)],
        train_target_fraction: tp as f64 / p.max(1) as f64,
        threads: tch::get_num_threads(),
    }
}
