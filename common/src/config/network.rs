//! Config of the networks (paper §4; ARCHITECTURE.md, crates: `nets`). The naming scheme is the paper's
//! `Core-Repres+Tail`, written in config and on the command line as `encdec-css-rl`, `segm-rl`, …

use std::fmt;

use serde::{Deserialize, Serialize};

use super::Checker;

/// The network core.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Core {
    /// PCT-like segmentation core: E0 and the alternate E1, no point sampling.
    Segm,
    /// PCT-like classification core: hierarchical encoder (concatenate-and-halve) + last decoder stage.
    Classif,
    /// The paper's full hierarchical encoder and hierarchical decoder.
    EncDec,
}

/// Representative point sampling in encoder stages b ≥ 1.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Repres {
    /// Farthest point sampling.
    Fps,
    /// Cosine similarity sampling.
    Css,
}

/// The network tail.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Tail {
    /// Dueling + distributional Q-values.
    Rl,
    /// Per-point part types.
    Segm,
    /// Class probabilities.
    Classif,
}

/// A parsed `Core-Repres+Tail` name. The segmentation core samples no points, so it has no `Repres`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct NetworkName {
    /// The core.
    pub core: Core,
    /// The sampling method (None for the segmentation core).
    pub repres: Option<Repres>,
    /// The tail.
    pub tail: Tail,
}

impl NetworkName {
    /// Every constructible name.
    pub fn all() -> Vec<NetworkName> {
        let mut v = Vec::new();
        for tail in [Tail::Rl, Tail::Segm, Tail::Classif] {
            v.push(NetworkName { core: Core::Segm, repres: None, tail });
            for core in [Core::EncDec, Core::Classif] {
                for repres in [Repres::Css, Repres::Fps] {
                    v.push(NetworkName { core, repres: Some(repres), tail });
                }
            }
        }
        v
    }
}

impl fmt::Display for NetworkName {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let core = match self.core {
            Core::Segm => "segm",
            Core::Classif => "classif",
            Core::EncDec => "encdec",
        };
        let tail = match self.tail {
            Tail::Rl => "rl",
            Tail::Segm => "segm",
            Tail::Classif => "classif",
        };
        match self.repres {
            None => write!(f, "{core}-{tail}"),
            Some(Repres::Css) => write!(f, "{core}-css-{tail}"),
            Some(Repres::Fps) => write!(f, "{core}-fps-{tail}"),
        }
    }
}

impl std::str::FromStr for NetworkName {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        let norm = s.trim().to_ascii_lowercase().replace('+', "-");
        let parts: Vec<&str> = norm.split('-').collect();
        let core = |p: &str| match p {
            "segm" => Some(Core::Segm),
            "classif" => Some(Core::Classif),
            "encdec" => Some(Core::EncDec),
            _ => None,
        };
        let repres = |p: &str| match p {
            "css" => Some(Repres::Css),
            "fps" => Some(Repres::Fps),
            _ => None,
        };
        let tail = |p: &str| match p {
            "rl" => Some(Tail::Rl),
            "segm" => Some(Tail::Segm),
            "classif" => Some(Tail::Classif),
            _ => None,
        };
        let bad = || {
            format!(
                "unknown network '{s}': expected Core-Repres+Tail such as encdec-css-rl, encdec-fps-rl, segm-rl, classif-css-rl, encdec-css-segm"
            )
        };
        let name = match parts.as_slice() {
            [c, t] => NetworkName { core: core(c).ok_or_else(bad)?, repres: None, tail: tail(t).ok_or_else(bad)? },
            [c, r, t] => NetworkName {
                core: core(c).ok_or_else(bad)?,
                repres: Some(repres(r).ok_or_else(bad)?),
                tail: tail(t).ok_or_else(bad)?,
            },
            _ => return Err(bad()),
        };
        match (name.core, name.repres) {
            (Core::Segm, Some(_)) => {
                Err(format!("network '{s}': the segmentation core samples no points, write segm-{}", &parts[2]))
            }
            (Core::EncDec | Core::Classif, None) => {
                Err(format!("network '{s}': this core needs a sampling method (css or fps)"))
            }
            _ => Ok(name),
        }
    }
}

impl Serialize for NetworkName {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        s.collect_str(self)
    }
}

impl<'de> Deserialize<'de> for NetworkName {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        let s = String::deserialize(d)?;
        s.parse().map_err(serde::de::Error::custom)
    }
}

/// What the RL tail's first layers read from the core's per-point output.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum TailInput {
    /// The per-point features flattened, points × features (paper §4; this is where Table 1's
    /// parameters sit). Each input slot has its own weights, so what a slot means must stay put
    /// from one observation to the next (`cloud.order = "nearest-first"`).
    Flatten,
    /// A per-point linear layer and ReLU (`features` wide), then its masked max and mean over
    /// the real points, concatenated (`2 · features`): invariant to the points' order and the
    /// cloud's size, with far fewer parameters to fit (PointNet's global feature).
    Pool,
}

/// The attention of the decoder's transformers (`network.attention`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Attention {
    /// PCT's offset attention (Guo et al. 2021, §3.3), which the paper's transformers follow:
    /// shared query/key weights, unscaled energy, softmax over one axis and L1 normalisation over
    /// the other. In the decoder's cross attention (query F_b, key/value Y_{b+1}) the softmax runs
    /// over the query points and the L1 normalisation over the key points, so that each query's
    /// weights sum to one (see `nets::layers::Transformer`).
    Offset,
    /// Scaled dot-product attention (Vaswani et al. 2017): separate query and key weights,
    /// softmax over the keys of q·k/√a; the offset and Linear–BN–ReLU as in PCT.
    ScaledDot,
}

/// Sizes of the network family.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct NetworkConfig {
    /// Which network the agent uses (paper: `encdec-css-rl`).
    pub name: NetworkName,
    /// Feature length of F0 after the two input linear layers (paper: 256).
    pub features: usize,
    /// Points kept at each encoder stage: v0 (all points, = `cloud.max_points`), v1, … (paper: 1620, 400, 100).
    pub stage_points: Vec<usize>,
    /// Nearest neighbours per representative point (paper: 32). K·v_{b+1} ≥ v_b must hold.
    pub knn: usize,
    /// Transformers per decoder stage (paper: 4).
    pub transformers_per_stage: usize,
    /// Hidden width of the first fully connected layer of the RL tail's value and advantage streams,
    /// for the EncDec and Classif cores. These layers read the flattened per-point output of the core
    /// (points × features), so they hold almost all parameters; the paper preset's value is calibrated
    /// so that EncDec-CSS+RL has Table 1's 161.4 M parameters (see `nets` crate docs).
    pub tail_hidden: usize,
    /// The same width for the Segm core (calibrated to Table 1's 144.2 M parameters of Segm+RL).
    pub tail_hidden_segm: usize,
    /// What the RL tail reads from the core (paper: flatten).
    pub tail_input: TailInput,
    /// Whether the RL tail also reads each core output point's agent-frame position (paper: no).
    /// The EncDec encoder works on centred neighbour features (`F_j − F_i`), so its per-point
    /// output describes local shape but not where the point lies; a blocked move or a promising
    /// direction is about where. Measured with `probe` (cpu preset): see the README.
    pub tail_positions: bool,
    /// The transformers' attention (both presets: `offset`, PCT's, which the paper builds on;
    /// `scaled-dot` is the plain scaled dot-product attention). Part of the checkpoint
    /// fingerprint: the two have different variables.
    pub attention: Attention,
    /// Widths of the supervised tail's first two linear layers (PCT: 512, 256).
    pub supervised_hidden: [usize; 2],
    /// Atoms of the return distribution (paper: 51).
    pub atoms: usize,
    /// Lower end of the return support (paper: 0).
    pub v_min: f32,
    /// Upper end of the return support (paper: 530).
    pub v_max: f32,
    /// Dropout probability in the decoder and the supervised tail (PCT: 0.5).
    pub dropout: f64,
    /// Classes of the classification tail (ModelNet40: 40).
    pub classes: usize,
    /// Part types of the segmentation tail (discriminator: 2, target/background).
    pub part_types: usize,
}

impl NetworkConfig {
    pub(super) fn new(paper: bool) -> Self {
        let name = NetworkName { core: Core::EncDec, repres: Some(Repres::Css), tail: Tail::Rl };
        if paper {
            NetworkConfig {
                name,
                features: 256,
                stage_points: vec![1620, 400, 100],
                knn: 32,
                transformers_per_stage: 4,
                tail_hidden: 191,
                tail_hidden_segm: 172,
                tail_input: TailInput::Flatten,
                tail_positions: false,
                attention: Attention::Offset,
                supervised_hidden: [512, 256],
                atoms: 51,
                v_min: 0.0,
                v_max: 530.0,
                dropout: 0.5,
                classes: 40,
                part_types: 2,
            }
        } else {
            NetworkConfig {
                // cpu preset (2-core CPU). Classif-CSS+RL (one of the paper's five RL variants,
                // Table 1) rather than EncDec-CSS+RL: a whole Rainbow update costs ~25 ms
                // against ~100 ms (`learner bench-update`), and on this budget updates are what
                // learning is bought with. The tail pools over points and reads their positions
                // (`tail_input = "pool"`, `tail_positions = true`): with the paper's flattened
                // tail the Q-values of blocked and free moves stayed equal after 8 900 updates
                // and the greedy policy turned in place (README, "What to expect"). 512 points (the
                // label-blind cloud's cap, `cloud.voxel`), 32 features, K = 4 (K·v_1 = 512 = v_0),
                // one transformer per decoder stage, the paper's ratio 0.25 between stages
                // (512 → 128 → 32).
                name: NetworkName { core: Core::Classif, repres: Some(Repres::Css), tail: Tail::Rl },
                features: 32,
                stage_points: vec![512, 128, 32],
                knn: 4,
                transformers_per_stage: 1,
                tail_hidden: 64,
                tail_hidden_segm: 64,
                tail_input: TailInput::Pool,
                tail_positions: true,
                attention: Attention::Offset,
                supervised_hidden: [64, 32],
                atoms: 51,
                v_min: 0.0,
                v_max: 100.0,
                dropout: 0.0,
                classes: 40,
                part_types: 2,
            }
        }
    }
    pub(super) fn check(&self, c: &mut Checker) {
        c.at_least("network.features", self.features as u64, 2);
        c.check(
            self.features.is_multiple_of(2),
            "network.features",
            format!("must be even (features are halved after concatenation), got {}", self.features),
        );
        c.check(!self.stage_points.is_empty(), "network.stage_points", "must list at least v0");
        c.at_least("network.knn", self.knn as u64, 1);
        for (b, w) in self.stage_points.windows(2).enumerate() {
            let (vb, vn) = (w[0], w[1]);
            c.check(
                vn >= 1 && vn <= vb,
                "network.stage_points",
                format!("stage {} keeps {vn} points, must be in [1, {vb}]", b + 1),
            );
            c.check(
                self.knn * vn >= vb,
                "network.knn",
                format!(
                    "K·v_{} = {}·{vn} = {} must be >= v_{b} = {vb} so every point is some neighbour",
                    b + 1,
                    self.knn,
                    self.knn * vn
                ),
            );
        }
        c.at_least("network.transformers_per_stage", self.transformers_per_stage as u64, 1);
        c.at_least("network.tail_hidden", self.tail_hidden as u64, 1);
        c.at_least("network.tail_hidden_segm", self.tail_hidden_segm as u64, 1);
        c.at_least("network.supervised_hidden", self.supervised_hidden.iter().copied().min().unwrap_or(0) as u64, 1);
        c.at_least("network.atoms", self.atoms as u64, 2);
        c.check(
            self.v_min.is_finite() && self.v_max.is_finite() && self.v_min < self.v_max,
            "network.v_max",
            format!("Vmin must be < Vmax, got Vmin = {} and Vmax = {}", self.v_min, self.v_max),
        );
        c.within("network.dropout", self.dropout, 0.0, 0.999);
        c.at_least("network.classes", self.classes as u64, 2);
        c.at_least("network.part_types", self.part_types as u64, 2);
    }
}

impl Default for NetworkConfig {
    fn default() -> Self {
        Self::new(false)
    }
}
