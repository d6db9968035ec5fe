//! `supervised train`: a network of the family with the supervised tail trained on a
//! dataset of [`super::data`], through the shared loop of [`crate::fit`].
//!
//! * **Classification** (`*-classif` networks): cross entropy on the cloud's class; test metrics
//!   `oa` and `macc` (best checkpoint by `oa`).
//! * **Segmentation** (`*-segm` networks): cross entropy on every point's part; at evaluation the
//!   prediction of each point is the best-scoring part *of the cloud's category* (the object
//!   category is known, as in PointNet's and PCT's ShapeNet evaluation); test metrics
//!   `instance_miou` and `class_miou` (best checkpoint by `instance_miou`). The network is not
//!   given the category as input.
//!
//! The network's sizes come from the resolved config (`network.*`; `--net` picks the name), its
//! point count is `network.stage_points[0]`, its `classes`/`part_types` are set from the dataset.
//! Metrics are computed on the `stage_points[0]` points the test clouds are subsampled to (a fixed
//! subset per cloud).

use common::error::IoAt;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::atomic::AtomicBool;

use common::config::{Config, NetworkName, Tail};
use rand_chacha::ChaCha8Rng;
use serde::Serialize;
use tch::{Device, Reduction, Tensor, nn};

use super::data::{Augment, Dataset, SupervisedBatch, Task, make_batch};
use super::metrics::{ClassifAccumulator, SegmAccumulator};
use crate::fit::{self, EpochRecord, FitConfig, FitError, Trainable};
use nets::optim::AdamConfig;

/// Everything `supervised train` is asked.
#[derive(Debug, Clone)]
pub struct SupervisedOptions {
    /// Classification or segmentation.
    pub task: Task,
    /// The network (its tail must match the task).
    pub net: NetworkName,
    /// The dataset directory.
    pub data: PathBuf,
    /// The run directory.
    pub out: PathBuf,
    /// Epochs in total.
    pub epochs: usize,
    /// Training batch size.
    pub batch_size: usize,
    /// Evaluation batch size.
    pub eval_batch: usize,
    /// Adam's starting learning rate.
    pub lr: f64,
    /// The cosine schedule's final learning rate.
    pub lr_end: f64,
    /// Seed of the network's initialisation and of the training loop.
    pub seed: u64,
    /// Training augmentations (None: off).
    pub augment: Option<Augment>,
    /// Resume, checkpoints kept, progress, step budget.
    pub session: fit::Session,
}

/// The result of a finished run (`result.json`, and `--json` on stdout).
#[derive(Debug, Clone, Serialize, serde::Deserialize, PartialEq)]
pub struct SupervisedResult {
    /// The task.
    pub task: Task,
    /// The network's name.
    pub net: String,
    /// Epochs trained.
    pub epochs: usize,
    /// Mean wall seconds of an epoch's training batches.
    pub seconds_per_epoch: f64,
    /// Classification: overall accuracy after the last epoch.
    #[serde(skip_serializing_if = "Option::is_none", default)]
    pub test_oa: Option<f64>,
    /// Classification: mean class accuracy after the last epoch.
    #[serde(skip_serializing_if = "Option::is_none", default)]
    pub test_macc: Option<f64>,
    /// Segmentation: instance mIoU after the last epoch.
    #[serde(skip_serializing_if = "Option::is_none", default)]
    pub test_instance_miou: Option<f64>,
    /// Segmentation: class mIoU after the last epoch.
    #[serde(skip_serializing_if = "Option::is_none", default)]
    pub test_class_miou: Option<f64>,
    /// The best epoch (by OA or instance mIoU) and its metrics.
    pub best_epoch: usize,
    /// The best epoch's metrics.
    pub best: BTreeMap<String, f64>,
    /// Mean wall seconds of an evaluation.
    pub eval_seconds_per_epoch: f64,
    /// Trainable parameters.
    pub params: u64,
    /// Points per cloud the network reads.
    pub points: usize,
    /// Training clouds.
    pub train_clouds: usize,
    /// Test clouds.
    pub test_clouds: usize,
    /// libtorch intra-op threads.
    pub threads: i32,
    /// The device trained on.
    pub device: String,
}

/// Why a supervised run failed.
#[derive(Debug, thiserror::Error)]
pub enum SupervisedError {
    /// The dataset could not be read.
    #[error(transparent)]
    Data(#[from] super::data::DataError),
    /// The network does not fit the task or config.
    #[error("{0}")]
    Config(String),
    /// The training loop failed.
    #[error(transparent)]
    Fit(#[from] FitError),
    /// An I/O error, with its file.
    #[error(transparent)]
    Io(#[from] common::error::PathIo),
}

struct SupTask<'a> {
    net: nets::Network,
    data: &'a Dataset,
    task: Task,
    points: usize,
    augment: Option<Augment>,
    device: Device,
    eval_batch: usize,
    eval_seed: u64,
    /// Segmentation: `[categories, part_types]`, 0 for the category's parts and −1e9 elsewhere.
    part_mask: Option<Tensor>,
}

impl SupTask<'_> {
    fn input(&self, b: &SupervisedBatch) -> Result<nets::Input, FitError> {
        Ok(nets::Input::from_flat(&b.data, &vec![b.points as u32; b.size], b.points, self.device)?)
    }

    fn labels(&self, v: &[i64]) -> Result<Tensor, FitError> {
        Ok(Tensor::f_from_slice(v)?.f_to_device(self.device)?)
    }
}

impl Trainable for SupTask<'_> {
    fn train_len(&self) -> usize {
        self.data.train.clouds
    }

    fn train_loss(&mut self, idx: &[usize], rng: &mut ChaCha8Rng) -> Result<Tensor, FitError> {
        let b = make_batch(&self.data.train, idx, self.points, self.augment.as_ref(), rng, None);
        let logits = self.net.forward_supervised(&self.input(&b)?, true)?;
        Ok(match self.task {
            Task::Classification => {
                logits.f_cross_entropy_loss(&self.labels(&b.labels)?, None::<Tensor>, Reduction::Mean, -100, 0.0)?
            }
            Task::Segmentation => {
                let p = *logits.size().last().expect("logits have a last dim");
                let parts = self.labels(b.parts.as_ref().expect("segmentation batches have parts"))?;
                logits.f_reshape([-1, p])?.f_cross_entropy_loss(
                    &parts.f_reshape([-1])?,
                    None::<Tensor>,
                    Reduction::Mean,
                    -100,
                    0.0,
                )?
            }
        })
    }

    fn evaluate(&mut self) -> Result<Vec<f64>, FitError> {
        let test = &self.data.test;
        let mut classif = ClassifAccumulator::new(self.data.classes);
        let mut segm = SegmAccumulator::new(self.data.category_parts.clone());
        let mut unused = <ChaCha8Rng as rand::SeedableRng>::seed_from_u64(0);
        let _g = tch::no_grad_guard();
        let all: Vec<usize> = (0..test.clouds).collect();
        for chunk in all.chunks(self.eval_batch) {
            let b = make_batch(test, chunk, self.points, None, &mut unused, Some(self.eval_seed));
            let logits = self.net.forward_supervised(&self.input(&b)?, false)?;
            match self.task {
                Task::Classification => {
                    let pred = Vec::<i64>::try_from(logits.f_argmax(-1, false)?.f_to_device(Device::Cpu)?)?;
                    classif.add(&pred, &b.labels);
                }
                Task::Segmentation => {
                    let mask = self.part_mask.as_ref().expect("segmentation has a part mask");
                    let allowed = mask.f_index_select(0, &self.labels(&b.labels)?)?.f_unsqueeze(1)?;
                    let pred = (logits + allowed).f_argmax(-1, false)?.f_to_device(Device::Cpu)?.f_reshape([-1])?;
                    let pred = Vec::<i64>::try_from(pred)?;
                    let truth = b.parts.as_ref().expect("segmentation batches have parts");
                    for k in 0..b.size {
                        let r = k * b.points..(k + 1) * b.points;
                        segm.add(b.labels[k], &pred[r.clone()], &truth[r]);
                    }
                }
            }
        }
        Ok(match self.task {
            Task::Classification => vec![classif.oa(), classif.macc()],
            Task::Segmentation => vec![segm.instance_miou(), segm.class_miou()],
        })
    }

    fn metric_names(&self) -> Vec<String> {
        match self.task {
            Task::Classification => vec!["oa".into(), "macc".into()],
            Task::Segmentation => vec!["instance_miou".into(), "class_miou".into()],
        }
    }

    fn best_metric(&self) -> String {
        self.metric_names().remove(0)
    }

    fn reseed(&mut self, seed: u64) {
        self.net.reseed(seed);
    }
}

/// What must match between a checkpoint and the run resuming it: one entry per network field,
/// the task and data, and the training hyper-parameters.
fn fingerprint(cfg: &Config, opts: &SupervisedOptions, data: &Dataset) -> BTreeMap<String, String> {
    let mut f = nets::checkpoint::network_fields(cfg);
    f.insert("task".into(), opts.task.to_string());
    f.insert("data".into(), data.describe());
    f.insert(
        "training".into(),
        format!(
            "batch {} lr {} lr_end {} seed {} augment {:?} adam betas 0.9/0.999 eps 1e-8",
            opts.batch_size, opts.lr, opts.lr_end, opts.seed, opts.augment
        ),
    );
    f
}

/// Runs (or resumes) a supervised training: returns the result when every epoch ran, None when it
/// was stopped (a checkpoint to resume from is in `opts.out`). `on_epoch` sees each finished epoch.
pub fn run(
    cfg: &Config,
    opts: &SupervisedOptions,
    stop: &AtomicBool,
    on_epoch: &mut dyn FnMut(&EpochRecord, bool),
) -> Result<Option<SupervisedResult>, SupervisedError> {
    let wanted = match opts.task {
        Task::Classification => Tail::Classif,
        Task::Segmentation => Tail::Segm,
    };
    if opts.net.tail != wanted {
        let suffix = if wanted == Tail::Classif { "classif" } else { "segm" };
        return Err(SupervisedError::Config(format!(
            "--net {}: {} needs a network with the {suffix} tail (e.g. classif-css-{suffix}, encdec-css-{suffix})",
            opts.net, opts.task
        )));
    }
    if opts.eval_batch == 0 {
        return Err(SupervisedError::Config("--eval-batch must be at least 1".into()));
    }
    let data = Dataset::load(&opts.data, opts.task)?;
    tracing::info!("dataset {}: {}", opts.data.display(), data.describe());
    let mut cfg = cfg.clone();
    cfg.network.name = opts.net;
    match opts.task {
        Task::Classification => cfg.network.classes = data.classes,
        Task::Segmentation => cfg.network.part_types = data.part_types,
    }
    let device = nets::optim::device(&cfg).map_err(|e| SupervisedError::Config(e.to_string()))?;
    let points = cfg.network.stage_points.first().copied().unwrap_or(0);
    let vs = nn::VarStore::new(device);
    tch::manual_seed(opts.seed as i64);
    let net = nets::Network::new(&(vs.root() / "net"), &cfg.network, opts.seed)
        .map_err(|e| SupervisedError::Config(format!("network {}: {e}", opts.net)))?;
    let params = nets::param_count(&vs).params;
    let part_mask = (opts.task == Task::Segmentation).then(|| {
        let mut m = vec![-1e9f32; data.classes * data.part_types];
        for (c, parts) in data.category_parts.iter().enumerate() {
            for &p in parts {
                m[c * data.part_types + p as usize] = 0.0;
            }
        }
        Tensor::from_slice(&m).reshape([data.classes as i64, data.part_types as i64]).to_device(device)
    });
    std::fs::create_dir_all(&opts.out).at(&opts.out)?;
    let cfg_path = opts.out.join("config.toml");
    common::run::write_atomic(&cfg_path, cfg.to_toml().as_bytes()).at(cfg_path)?;
    let mut task = SupTask {
        net,
        data: &data,
        task: opts.task,
        points,
        augment: opts.augment,
        device,
        eval_batch: opts.eval_batch,
        eval_seed: fit::derive_seed(opts.seed, u64::MAX, 0),
        part_mask,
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
        attachments: Vec::new(),
    };
    let fp = fingerprint(&cfg, opts, &data);
    let outcome = fit::fit(&mut task, &vs, &fcfg, &opts.out, &fp, opts.session.resume, stop, on_epoch)?;
    if !outcome.completed {
        return Ok(None);
    }
    let h = &outcome.state.history;
    let last = h.last().map(|r| r.metrics.clone()).unwrap_or_default();
    let mean = |f: &dyn Fn(&EpochRecord) -> f64| {
        if h.is_empty() { 0.0 } else { h.iter().map(f).sum::<f64>() / h.len() as f64 }
    };
    let best_epoch = outcome.state.best.map(|b| b.0).unwrap_or(0);
    let best = h.iter().find(|r| r.epoch == best_epoch).map(|r| r.metrics.clone()).unwrap_or_default();
    let classif = opts.task == Task::Classification;
    let result = SupervisedResult {
        task: opts.task,
        net: opts.net.to_string(),
        epochs: h.len(),
        seconds_per_epoch: mean(&|r| r.train_seconds),
        test_oa: classif.then(|| last.get("oa").copied()).flatten(),
        test_macc: classif.then(|| last.get("macc").copied()).flatten(),
        test_instance_miou: (!classif).then(|| last.get("instance_miou").copied()).flatten(),
        test_class_miou: (!classif).then(|| last.get("class_miou").copied()).flatten(),
        best_epoch,
        best,
        eval_seconds_per_epoch: mean(&|r| r.eval_seconds),
        params,
        points,
        train_clouds: data.train.clouds,
        test_clouds: data.test.clouds,
        threads: tch::get_num_threads(),
        device: format!("{device:?}"),
    };
    let path = opts.out.join("result.json");
    let json = serde_json::to_string_pretty(&result).expect("result serializes");
    common::run::write_atomic(&path, json.as_bytes()).at(&path)?;
    let md = super::table::markdown(std::slice::from_ref(&result));
    let path = opts.out.join("table.md");
    common::run::write_atomic(&path, md.as_bytes()).at(path)?;
    Ok(Some(result))
}

/// Reads a `result.json` written by [`run`].
pub fn read_result(path: &Path) -> Result<SupervisedResult, String> {
    let s = std::fs::read_to_string(path).map_err(|e| format!("{}: {e}", path.display()))?;
    serde_json::from_str(&s).map_err(|e| format!("{}: not a `supervised train` result.json: {e}", path.display()))
}
