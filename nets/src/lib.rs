//! `nets`: the paper's point-cloud network family (§4) in tch, for CPU and CUDA alike:
//! point-cloud ops ([`ops`]: K-NN, FPS, CSS with padding masks), the building blocks ([`layers`]),
//! the `Core-Repres+Tail` networks ([`net`]: EncDec/Classif/Segm cores, RL and supervised tails),
//! variable save/load and the weights blob for broadcasting ([`weights`]), the FLOP count of a forward
//! from its matrix products ([`flops`]), and the parameter count and
//! micro-benchmarks behind `learner params` and `learner bench-net` ([`bench`](mod@bench)); the optimizer
//! and the choice of device ([`optim`]); the discrete choices of a computation recorded and replayed
//! ([`choices`]: the instrument that checks an f32 update against its f64 reference); and the files both
//! sides read: checkpoints ([`checkpoint`]: the learner writes and resumes them, `actor evaluate`
//! loads a network from them) and the discriminator's labelled shards and inference model
//! ([`discriminator`]: `actor collect` writes shards, the learner trains on them, the actors'
//! learned reward labels clouds with the model).
//!
//! This crate must not know about replay, actors, training loops or processes: it builds networks on
//! a caller's `nn::Path`, runs forward passes and reads and writes their files. It must stay out of `common`, which the replay server
//! links without libtorch. Errors are typed ([`NetError`]).
//!
//! ```no_run
//! use common::config::{Config, Preset};
//! use tch::{Device, Kind, Tensor, nn};
//!
//! let cfg = Config::preset(Preset::Cpu);
//! let vs = nn::VarStore::new(Device::Cpu);
//! let net = nets::Network::new(&(vs.root() / "online"), &cfg.network, 7)?;
//! let n = net.points();
//! let input = nets::Input::from_num_points(Tensor::randn([2, n, 3], (Kind::Float, Device::Cpu)), &[n, n / 2])?;
//! let out = tch::no_grad(|| net.forward_rl(&input, false))?;
//! assert_eq!(out.q.size(), vec![2, common::action::Action::COUNT as i64]);
//! let blob = nets::weights::export_blob(&vs)?;
//! nets::weights::import_blob(&vs, &blob)?;
//! # Ok::<(), nets::NetError>(())
//! ```

pub mod bench;
pub mod checkpoint;
pub mod choices;
pub mod discriminator;
pub mod flops;
pub mod kernels;
pub mod layers;
pub mod net;
pub mod ops;
pub mod optim;
pub mod weights;

pub use net::{Input, Network, Output, Prepared, RlOutput, Sampling};
pub use weights::{ParamCount, export_blob, import_blob, load_safetensors, param_count, save_safetensors};

/// Version line of every pointseek binary that links libtorch: crate, tch and libtorch versions.
pub const VERSION_LINE: &str = concat!(env!("CARGO_PKG_VERSION"), " (tch 0.27, libtorch 2.15.0)");

/// Serialises the unit tests that seed or draw from libtorch's one global CPU generator: run on
/// parallel threads, a test's draws would otherwise depend on the interleaving (a flaky
/// bit-identity assertion).
#[cfg(test)]
pub(crate) fn torch_test_lock() -> std::sync::MutexGuard<'static, ()> {
    static LOCK: std::sync::Mutex<()> = std::sync::Mutex::new(());
    LOCK.lock().unwrap_or_else(|e| e.into_inner())
}

/// Errors of the network crate.
#[derive(Debug, thiserror::Error)]
pub enum NetError {
    /// A tensor has the wrong shape.
    #[error("shape error: {0}")]
    Shape(String),
    /// The network config cannot build this network.
    #[error("network config: {0}")]
    Config(String),
    /// A forward of one tail kind was asked of a network with another.
    #[error("{net} has no {wanted} tail")]
    WrongTail {
        /// The network's name.
        net: String,
        /// The tail asked for.
        wanted: &'static str,
    },
    /// A weights blob is malformed or does not fit the network.
    #[error("weights blob: {0}")]
    Blob(String),
    /// A file could not be used.
    #[error("io: {0}")]
    Io(String),
    /// The FPS random generator's lock was poisoned by a panic.
    #[error("FPS generator lock poisoned")]
    Poisoned,
    /// An error from libtorch.
    #[error(transparent)]
    Torch(#[from] tch::TchError),
}
