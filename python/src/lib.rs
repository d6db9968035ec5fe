//! `pointseek._pointseek`: the Rust core of pointseek's Gymnasium environments — the `sim` crate's
//! simulator (no libtorch, no shared memory) behind two Python classes, one environment
//! (`Simulator`) and a batch of them stepped on Rust threads with the GIL released
//! (`VectorSimulator`, next-step autoreset). The Python package `pointseek` (python/pointseek)
//! wraps them as `gymnasium.Env` and `gymnasium.vector.VectorEnv`.
//!
//! Episodes are those of `actor simulate`: `reset(seed)` starts the stream `seed` (its first
//! episode is `actor simulate --seed seed`'s first, its random and greedy policies are seeded by
//! `seed` as there), a reset without a seed plays the stream's next episode. The reward is eq. (1)
//! with the oracle's (ground-truth) labels: this package has no discriminator (that needs
//! libtorch). An episode ends within `env.episode_steps` `step` calls whatever the actions:
//! blocked moves count (see `Core::step`).

use common::cloud::PaddedCloud;
use common::config::{Config, LabelSource, Preset};
use common::seeds::episode_seed;
use pyo3::exceptions::PyValueError;
use pyo3::prelude::*;
use pyo3::types::PyBytes;
use sim::env::{Action, Env};
use sim::policy::{GreedyPolicy, RandomPolicy};
use sim::scenario::Scenario;

/// One environment and the streams of its baselines.
#[derive(Clone)]
struct Core {
    env: Env,
    random: RandomPolicy,
    greedy: GreedyPolicy,
    /// The stream's seed and the episode of it being played.
    seed: u64,
    episode: u64,
    /// The observation and its labels after the last reset or step.
    obs: PaddedCloud,
    labels: Vec<u8>,
    /// `step` calls of this episode, blocked moves included, and the episode's limit on them
    /// (`env.episode_steps`): see [`Core::step`].
    calls: u32,
    episode_steps: u32,
    /// Whether this episode ended (terminated, truncated by the simulator or by `calls`).
    over: bool,
}

/// What one step gave: (reward, terminated, truncated, collided).
type StepOut = (f64, bool, bool, bool);

impl Core {
    /// An environment of `scenario` (a built-in name or a scenario file) under `preset` with the
    /// `key=value` overrides of `--set`; errors name the argument or the config key.
    fn new(scenario: &str, preset: &str, sets: &[(String, String)]) -> Result<Core, String> {
        let preset: Preset = preset.parse().map_err(|e| format!("preset: {e}"))?;
        for (k, v) in sets {
            if k == "reward.labels" && v != "oracle" {
                return Err(format!(
                    "reward.labels = {v}: the Python package pays with the oracle's labels (the discriminator needs libtorch; use the actor binary)"
                ));
            }
        }
        let sets: Vec<String> = sets.iter().map(|(k, v)| format!("{k}={v}")).collect();
        let mut cfg = Config::resolve(preset, None, &sets).map_err(|e| e.to_string())?;
        cfg.reward.labels = LabelSource::Oracle;
        let sc = Scenario::load(scenario).map_err(|e| format!("scenario {scenario:?}: {e}"))?;
        cfg.scenario.name = scenario.to_string();
        let env = Env::new(sc, &cfg).map_err(|e| e.to_string())?;
        let n = cfg.cloud.max_points;
        let episode_steps = cfg.env.episode_steps;
        let mut core = Core {
            env,
            random: RandomPolicy::new(0),
            greedy: GreedyPolicy::new(0),
            seed: 0,
            episode: 0,
            obs: PaddedCloud::new(n),
            labels: Vec::new(),
            calls: 0,
            episode_steps,
            over: false,
        };
        core.reset(Some(0));
        Ok(core)
    }

    /// Starts the stream `seed` (its first episode), or the current stream's next episode.
    fn reset(&mut self, seed: Option<u64>) {
        match seed {
            Some(s) => {
                self.seed = s;
                self.episode = 0;
                self.random = RandomPolicy::new(s);
                self.greedy = GreedyPolicy::new(s);
            }
            None => self.episode += 1,
        }
        self.env.reset(episode_seed(self.seed, self.episode));
        self.env.observe_labels(&mut self.obs, &mut self.labels);
        (self.calls, self.over) = (0, false);
    }

    /// Takes action `a` (the simulator's order: [`Action::ALL`]).
    ///
    /// Every call counts against the episode's length, a blocked move too: the episode is
    /// truncated at the `env.episode_steps`-th call unless it terminated before. A blocked move
    /// (into a wall, a target or out of the scene) leaves the sensor where it is and pays
    /// `env.collision_reward` (0 by default); under the collision-free rule (the default) it does
    /// not end the episode, under `env.collision_free = false` (the paper's rule for a policy's
    /// own collisions) it terminates it. Without the count a policy that keeps choosing a blocked
    /// move would never end its episode, since the simulator counts legal steps only. An episode
    /// of legal moves is the simulator's own, step for step.
    fn step(&mut self, a: usize) -> Result<StepOut, String> {
        let action = Action::ALL.get(a).copied().ok_or_else(|| format!("action {a}: not in 0..{}", Action::COUNT))?;
        if self.over || self.env.is_over() {
            return Err("step after the episode ended: call reset() first".into());
        }
        let t = self.env.step(action);
        self.env.observe_labels(&mut self.obs, &mut self.labels);
        self.calls += 1;
        let terminated = t.episode_over && !t.truncated;
        let truncated = !terminated && (t.truncated || self.calls >= self.episode_steps);
        self.over = terminated || truncated;
        Ok((t.reward as f64, terminated, truncated, t.collided))
    }
}

/// `v`'s values as little-endian bytes.
fn f32_bytes(v: &[f32]) -> Vec<u8> {
    v.iter().flat_map(|x| x.to_le_bytes()).collect()
}

/// One simulator (see the module docs): `pointseek.PointSeekEnv`'s core.
#[pyclass(module = "pointseek._pointseek")]
struct Simulator {
    core: Core,
}

#[pymethods]
impl Simulator {
    /// `scenario`: a built-in name (`three-rooms`, `one-room`) or a scenario file; `preset`:
    /// `cpu` or `paper`; `overrides`: (key, value) pairs as `--set key=value` takes them.
    #[new]
    #[pyo3(signature = (scenario, preset, overrides))]
    fn new(scenario: &str, preset: &str, overrides: Vec<(String, String)>) -> PyResult<Self> {
        Ok(Simulator { core: Core::new(scenario, preset, &overrides).map_err(PyValueError::new_err)? })
    }

    /// Point slots of an observation (`cloud.max_points`).
    #[getter]
    fn max_points(&self) -> usize {
        self.core.obs.max_points()
    }

    /// `step` calls per episode, blocked moves included (`env.episode_steps`).
    #[getter]
    fn episode_steps(&self) -> u32 {
        self.core.episode_steps
    }

    /// The scene's size in cells (x, y).
    #[getter]
    fn scene_size(&self) -> (u32, u32) {
        let [x, y] = self.core.env.scene().size();
        (x, y)
    }

    /// Starts the stream `seed`, or (None) the stream's next episode.
    #[pyo3(signature = (seed=None))]
    fn reset(&mut self, seed: Option<u64>) {
        self.core.reset(seed);
    }

    /// Takes `action`: (reward, terminated, truncated, collided).
    fn step(&mut self, action: usize) -> PyResult<StepOut> {
        self.core.step(action).map_err(PyValueError::new_err)
    }

    /// The padded agent-frame cloud: `max_points · 3` little-endian f32.
    fn points<'py>(&self, py: Python<'py>) -> Bound<'py, PyBytes> {
        PyBytes::new(py, &f32_bytes(&self.core.obs.points))
    }

    /// Real points of the observation.
    #[getter]
    fn num_points(&self) -> usize {
        self.core.obs.num_points
    }

    /// The ground-truth label of each slot (1 target, 0 background or padding).
    fn labels<'py>(&self, py: Python<'py>) -> Bound<'py, PyBytes> {
        PyBytes::new(py, &self.core.labels)
    }

    /// The episode's whole voxel-filtered cloud in the world frame (cells), uncapped: its points
    /// as `3 · len` little-endian f32 and its ground-truth labels (what `actor simulate
    /// --save-ply` writes at the end of an episode).
    fn cloud<'py>(&self, py: Python<'py>) -> (Bound<'py, PyBytes>, Bound<'py, PyBytes>) {
        let c = self.core.env.cloud();
        let flat: Vec<f32> = c.points().iter().flatten().copied().collect();
        (PyBytes::new(py, &f32_bytes(&flat)), PyBytes::new(py, c.labels()))
    }

    /// The pose: (cell x, cell y, yaw in quarter turns).
    #[getter]
    fn pose(&self) -> (u32, u32, u8) {
        let p = self.core.env.pose();
        (p.cell[0], p.cell[1], p.yaw)
    }

    /// Which actions are collision-free now (the simulator's order).
    fn legal_mask(&self) -> Vec<bool> {
        self.core.env.legal_mask().to_vec()
    }

    /// Target points in the cloud.
    #[getter]
    fn target_points(&self) -> usize {
        self.core.env.target_points()
    }

    /// Coverage of the targets' surface.
    #[getter]
    fn coverage(&self) -> f64 {
        self.core.env.coverage()
    }

    /// Collisions (illegal actions tried) in this episode.
    #[getter]
    fn collisions(&self) -> u32 {
        self.core.env.stats().collisions
    }

    /// A legal action from the random policy's stream (`actor simulate --policy random`'s).
    fn random_action(&mut self) -> usize {
        self.core.random.choose(&self.core.env).index()
    }

    /// The one-step greedy oracle's action (`actor simulate --policy greedy`'s).
    fn oracle_action(&mut self) -> usize {
        self.core.greedy.choose(&self.core.env).index()
    }

    /// The top view as (width, height, RGB bytes row by row from the top).
    fn render<'py>(&self, py: Python<'py>) -> PyResult<(u32, u32, Bound<'py, PyBytes>)> {
        let (w, h, rgb) = sim::simulate::render_rgb(&self.core.env).map_err(PyValueError::new_err)?;
        Ok((w, h, PyBytes::new(py, &rgb)))
    }
}

/// Everything a vector step or reset hands to Python, as little-endian byte buffers (one numpy
/// `frombuffer` each): points (f32, `n · max_points · 3`), num_points (i64), poses (i64, `n · 3`),
/// rewards (f64), terminated, truncated, collided (u8), target points (i64), coverage (f64),
/// collisions (i64), legal masks (u8, `n · 6`), labels (u8, `n · max_points`).
type Batch<'py> = (
    Bound<'py, PyBytes>,
    Bound<'py, PyBytes>,
    Bound<'py, PyBytes>,
    Bound<'py, PyBytes>,
    Bound<'py, PyBytes>,
    Bound<'py, PyBytes>,
    Bound<'py, PyBytes>,
    Bound<'py, PyBytes>,
    Bound<'py, PyBytes>,
    Bound<'py, PyBytes>,
    Bound<'py, PyBytes>,
    Bound<'py, PyBytes>,
);

/// A batch of simulators stepped together on Rust threads with the GIL released, with
/// Gymnasium's next-step autoreset: the step after an episode ends resets that environment
/// (its action ignored; reward 0, neither terminated nor truncated).
#[pyclass(module = "pointseek._pointseek")]
struct VectorSimulator {
    cores: Vec<Core>,
    /// Which environments ended their episode in the last step.
    ended: Vec<bool>,
    threads: usize,
}

#[pymethods]
impl VectorSimulator {
    /// `n` environments as [`Simulator::new`] makes them, stepped on up to `threads` threads
    /// (None: one per core).
    #[new]
    #[pyo3(signature = (n, scenario, preset, overrides, threads=None))]
    fn new(
        n: usize,
        scenario: &str,
        preset: &str,
        overrides: Vec<(String, String)>,
        threads: Option<usize>,
    ) -> PyResult<Self> {
        if n == 0 {
            return Err(PyValueError::new_err("num_envs: at least 1"));
        }
        // One environment resolved and built, then copied (each is reset to its own seed).
        let cores = vec![Core::new(scenario, preset, &overrides).map_err(PyValueError::new_err)?; n];
        let cpus = std::thread::available_parallelism().map_or(1, |c| c.get());
        Ok(VectorSimulator { cores, ended: vec![false; n], threads: threads.unwrap_or(cpus).clamp(1, n) })
    }

    /// Point slots of each observation (`cloud.max_points`).
    #[getter]
    fn max_points(&self) -> usize {
        self.cores[0].obs.max_points()
    }

    /// `step` calls per episode of each environment, blocked moves included (`env.episode_steps`).
    #[getter]
    fn episode_steps(&self) -> u32 {
        self.cores[0].episode_steps
    }

    /// The scene's size in cells (x, y).
    #[getter]
    fn scene_size(&self) -> (u32, u32) {
        let [x, y] = self.cores[0].env.scene().size();
        (x, y)
    }

    /// Resets environment i to `seeds[i]`'s stream (None: its stream's next episode); the batch
    /// after it (rewards 0, nothing ended).
    fn reset<'py>(&mut self, py: Python<'py>, seeds: Vec<Option<u64>>) -> PyResult<Batch<'py>> {
        if seeds.len() != self.cores.len() {
            return Err(PyValueError::new_err(format!("seeds: {} for {} environments", seeds.len(), self.cores.len())));
        }
        let threads = self.threads;
        let cores = &mut self.cores;
        py.detach(|| parallel(cores, threads, |i, c| c.reset(seeds[i])));
        self.ended.iter_mut().for_each(|e| *e = false);
        let none = vec![(0.0, false, false, false); self.cores.len()];
        Ok(self.batch(py, &none))
    }

    /// Steps every environment (autoresetting those that ended) and returns the batch after it.
    fn step<'py>(&mut self, py: Python<'py>, actions: Vec<usize>) -> PyResult<Batch<'py>> {
        if actions.len() != self.cores.len() {
            return Err(PyValueError::new_err(format!(
                "actions: {} for {} environments",
                actions.len(),
                self.cores.len()
            )));
        }
        if let Some(a) = actions.iter().find(|&&a| a >= Action::COUNT) {
            return Err(PyValueError::new_err(format!("action {a}: not in 0..{}", Action::COUNT)));
        }
        let threads = self.threads;
        let (cores, ended) = (&mut self.cores, &self.ended);
        let out: Vec<Result<StepOut, String>> = py.detach(|| {
            parallel(cores, threads, |i, c| {
                if ended[i] {
                    c.reset(None);
                    Ok((0.0, false, false, false))
                } else {
                    c.step(actions[i])
                }
            })
        });
        let out = out.into_iter().collect::<Result<Vec<_>, _>>().map_err(PyValueError::new_err)?;
        for (e, o) in self.ended.iter_mut().zip(&out) {
            *e = o.1 || o.2;
        }
        Ok(self.batch(py, &out))
    }

    /// Random legal actions, one per environment, from each one's random stream.
    fn random_actions(&mut self) -> Vec<usize> {
        self.cores.iter_mut().map(|c| c.random.choose(&c.env).index()).collect()
    }
}

impl VectorSimulator {
    /// The batch of every environment's state after a step that gave `out`.
    fn batch<'py>(&self, py: Python<'py>, out: &[StepOut]) -> Batch<'py> {
        let n = self.cores.len();
        let k = self.cores.first().map_or(0, |c| c.obs.max_points());
        let mut points = Vec::with_capacity(n * k * 12);
        let (mut num, mut poses, mut rewards) = (Vec::new(), Vec::new(), Vec::new());
        let (mut term, mut trunc, mut coll) = (Vec::new(), Vec::new(), Vec::new());
        let (mut targets, mut coverage, mut collisions) = (Vec::new(), Vec::new(), Vec::new());
        let (mut legal, mut labels) = (Vec::with_capacity(n * Action::COUNT), Vec::with_capacity(n * k));
        for (c, o) in self.cores.iter().zip(out) {
            for x in &c.obs.points {
                points.extend_from_slice(&x.to_le_bytes());
            }
            num.extend_from_slice(&(c.obs.num_points as i64).to_le_bytes());
            let p = c.env.pose();
            for v in [p.cell[0] as i64, p.cell[1] as i64, p.yaw as i64] {
                poses.extend_from_slice(&v.to_le_bytes());
            }
            rewards.extend_from_slice(&o.0.to_le_bytes());
            term.push(o.1 as u8);
            trunc.push(o.2 as u8);
            coll.push(o.3 as u8);
            targets.extend_from_slice(&(c.env.target_points() as i64).to_le_bytes());
            coverage.extend_from_slice(&c.env.coverage().to_le_bytes());
            collisions.extend_from_slice(&(c.env.stats().collisions as i64).to_le_bytes());
            legal.extend(c.env.legal_mask().iter().map(|&b| b as u8));
            labels.extend_from_slice(&c.labels);
        }
        let b = |v: &[u8]| PyBytes::new(py, v);
        (
            b(&points),
            b(&num),
            b(&poses),
            b(&rewards),
            b(&term),
            b(&trunc),
            b(&coll),
            b(&targets),
            b(&coverage),
            b(&collisions),
            b(&legal),
            b(&labels),
        )
    }
}

/// `f(i, core)` for every core, on up to `threads` scoped threads (contiguous chunks), results
/// in order.
fn parallel<R: Send>(cores: &mut [Core], threads: usize, f: impl Fn(usize, &mut Core) -> R + Sync) -> Vec<R> {
    if threads <= 1 || cores.len() == 1 {
        return cores.iter_mut().enumerate().map(|(i, c)| f(i, c)).collect();
    }
    let chunk = cores.len().div_ceil(threads);
    let f = &f;
    let run = move |k: usize, part: &mut [Core]| {
        part.iter_mut().enumerate().map(|(j, c)| f(k * chunk + j, c)).collect::<Vec<R>>()
    };
    std::thread::scope(|s| {
        let mut parts = cores.chunks_mut(chunk).enumerate();
        let (_, first) = parts.next().expect("at least one core");
        // The other chunks on new threads, the first on this one.
        let handles: Vec<_> = parts.map(|(k, part)| s.spawn(move || run(k, part))).collect();
        let mut out = run(0, first);
        for h in handles {
            out.extend(h.join().expect("a simulator thread panicked"));
        }
        out
    })
}

/// The extension module.
#[pymodule]
fn _pointseek(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<Simulator>()?;
    m.add_class::<VectorSimulator>()?;
    m.add("ACTIONS", Action::ALL.iter().map(|a| format!("{a:?}")).collect::<Vec<_>>())?;
    // Both presets' episode length: the limit `gymnasium.make` registers.
    m.add("EPISODE_STEPS", common::config::EnvConfig::default().episode_steps)?;
    Ok(())
}
