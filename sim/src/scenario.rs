//! Scenarios as data: walls and targets (with randomisation ranges) read from TOML and validated.
//!
//! A scenario file describes a rectangular area of `size` cells, axis-aligned wall boxes, an
//! optional floor, and groups of targets (square pyramids or upright cylinders) that are either at
//! fixed cells or drawn at random free cells each episode; a group with `target = false` is a
//! distractor (same geometry and collisions, labelled background). The agent stands at cell
//! centres: a cell is free when no wall box contains its centre and no target footprint covers it;
//! a move between neighbouring cells is blocked when a wall box crosses the segment between their
//! centres (so a thin wall on a cell boundary blocks movement without taking up cells, and a
//! doorway is a gap).
//!
//! ```
//! let s = sim::scenario::Scenario::builtin("three-rooms").unwrap();
//! assert_eq!(s.size, [14, 14]);
//! assert_eq!(s.free_cells().len(), 144); // the 12×12 interior
//! ```

use std::path::{Path, PathBuf};

use serde::Deserialize;

/// The paper's three-room scene (§3.1, Fig. 1).
pub const THREE_ROOMS_TOML: &str = include_str!("../scenarios/three-rooms.toml");
/// The earlier paper's one-room scene with two cylinders.
pub const ONE_ROOM_TOML: &str = include_str!("../scenarios/one-room.toml");
/// Names accepted by [`Scenario::builtin`].
pub const BUILTIN_NAMES: [&str; 2] = ["three-rooms", "one-room"];

/// A validated scenario.
#[derive(Debug, Clone, PartialEq)]
pub struct Scenario {
    /// Short name.
    pub name: String,
    /// One line for humans.
    pub description: String,
    /// Extent in cells along x and y; the scene spans `[0, size.x] × [0, size.y]`.
    pub size: [u32; 2],
    /// Whether there is a floor that returns points (background). Rays that miss everything
    /// else end on it either way when `floor` is true; without it they escape.
    pub floor: bool,
    /// Wall boxes.
    pub walls: Vec<Wall>,
    /// Target groups.
    pub targets: Vec<TargetGroup>,
    /// Cells the start pose is drawn from (inclusive ranges), intersected with the free cells.
    pub start_cells: [[u32; 2]; 2],
    /// Where the scenario came from (a file path or `builtin:NAME`), for error messages.
    pub source: String,
}

/// An axis-aligned box from the floor up to `height`.
#[derive(Debug, Clone, PartialEq)]
pub struct Wall {
    /// Minimum corner (x, y) in cells.
    pub from: [f32; 2],
    /// Maximum corner (x, y) in cells.
    pub to: [f32; 2],
    /// Height in cells.
    pub height: f32,
}

/// The shape of a target.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum TargetShape {
    /// A square pyramid standing on its base (paper: 2×2 base, 2 high).
    Pyramid,
    /// An upright cylinder (earlier paper: radius 0.4, length 1.5).
    Cylinder,
}

/// One or more targets of the same shape.
#[derive(Debug, Clone, PartialEq)]
pub struct TargetGroup {
    /// Shape.
    pub shape: TargetShape,
    /// Pyramid: base side; cylinder: diameter (cells).
    pub width: f32,
    /// Height (cells).
    pub height: f32,
    /// Footprint side in cells (`ceil(width)`): the cells the target blocks.
    pub footprint: u32,
    /// How the targets are placed.
    pub placement: Placement,
    /// Whether these objects are targets (TOML `target`, default true). With `target = false` the
    /// group is a distractor: the same geometry, placement and collisions, but its points are
    /// labelled background, earn the background reward and count for no coverage. Two scenarios
    /// that differ only in this flag give the agent the same observations.
    pub is_target: bool,
}

/// Where targets go.
#[derive(Debug, Clone, PartialEq)]
pub enum Placement {
    /// Fixed lower-left footprint cells, one per target.
    Fixed(Vec<[u32; 2]>),
    /// `count` targets whose lower-left footprint cell is drawn uniformly from the inclusive ranges
    /// `cells = [[x0, x1], [y0, y1]]`, rejecting overlaps, walls and placements that cut off part of
    /// the free area.
    Random {
        /// Number of targets.
        count: u32,
        /// Inclusive ranges for x and y of the lower-left footprint cell.
        cells: [[u32; 2]; 2],
    },
}

/// Why a scenario could not be loaded.
#[derive(Debug, thiserror::Error)]
pub enum ScenarioError {
    /// The file could not be read.
    #[error("cannot read scenario file {path}: {source}")]
    Read {
        /// The file.
        path: PathBuf,
        /// The I/O error.
        source: std::io::Error,
    },
    /// Not valid TOML or a field has the wrong type / is unknown.
    #[error("scenario {source_name}: {field}: {message}")]
    Parse {
        /// File path or `builtin:NAME`.
        source_name: String,
        /// Dotted field path.
        field: String,
        /// The parser's message.
        message: String,
    },
    /// A value is out of range.
    #[error("scenario {source_name}: {field}: {message}")]
    Invalid {
        /// File path or `builtin:NAME`.
        source_name: String,
        /// Dotted field path, e.g. `walls[2].to`.
        field: String,
        /// What is wrong.
        message: String,
    },
    /// Two fixed targets overlap.
    #[error("scenario {source_name}: {a} and {b} overlap at cell ({}, {})", cell[0], cell[1])]
    TargetsOverlap {
        /// File path or `builtin:NAME`.
        source_name: String,
        /// First target, e.g. `targets[0].at[1]`.
        a: String,
        /// Second target.
        b: String,
        /// A shared cell.
        cell: [u32; 2],
    },
    /// A fixed target (or a random range) lies outside the free area.
    #[error("scenario {source_name}: {field}: {message}")]
    TargetOutside {
        /// File path or `builtin:NAME`.
        source_name: String,
        /// The target's field.
        field: String,
        /// Which cell is not free and why.
        message: String,
    },
    /// The free area is split into parts the agent cannot move between.
    #[error(
        "scenario {source_name}: the free area is split into {regions} unconnected regions: cell ({}, {}) cannot be reached from cell ({}, {}) (check the walls' doorways{})",
        unreachable[0], unreachable[1], from[0], from[1], if *with_targets { " and the fixed targets" } else { "" }
    )]
    Unreachable {
        /// File path or `builtin:NAME`.
        source_name: String,
        /// Number of connected regions.
        regions: usize,
        /// A cell of the first region.
        from: [u32; 2],
        /// A cell of another region.
        unreachable: [u32; 2],
        /// Whether fixed targets take part in the split.
        with_targets: bool,
    },
    /// A built-in name that does not exist.
    #[error("unknown built-in scenario '{0}' (expected one of: three-rooms, one-room, or a path to a .toml file)")]
    UnknownBuiltin(String),
}
impl ScenarioError {
    /// The free cells of `source_name` fall apart into `regions` (at least two).
    fn unreachable(source_name: String, regions: &[Vec<[u32; 2]>], with_targets: bool) -> Self {
        ScenarioError::Unreachable {
            source_name,
            regions: regions.len(),
            from: regions[0][0],
            unreachable: regions[1][0],
            with_targets,
        }
    }
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawScenario {
    name: String,
    #[serde(default)]
    description: String,
    size: [u32; 2],
    #[serde(default = "default_true")]
    floor: bool,
    #[serde(default = "default_wall_height")]
    wall_height: f32,
    #[serde(default)]
    walls: Vec<RawWall>,
    #[serde(default)]
    targets: Vec<RawTargets>,
    #[serde(default)]
    start: Option<RawStart>,
}

fn default_true() -> bool {
    true
}
fn default_wall_height() -> f32 {
    2.0
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawWall {
    from: [f32; 2],
    to: [f32; 2],
    height: Option<f32>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawTargets {
    shape: TargetShape,
    width: f32,
    height: f32,
    count: Option<u32>,
    cells: Option<[[u32; 2]; 2]>,
    at: Option<Vec<[u32; 2]>>,
    #[serde(default = "default_true")]
    target: bool,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawStart {
    cells: [[u32; 2]; 2],
}

/// Largest wall or target height, in cells: the scene is at most 1024 cells across, and heights
/// far beyond it would only push the geometry's bounds (and the f32 ray casts against them)
/// towards overflow.
pub const MAX_HEIGHT: f32 = 1024.0;

/// The four moves on the grid, in world directions: +x, +y, −x, −y.
pub const DIRS: [[i32; 2]; 4] = [[1, 0], [0, 1], [-1, 0], [0, -1]];

/// A [`ScenarioError::Invalid`] of the scenario `src`, from the field and what is wrong with it.
fn invalid_in(src: &str) -> impl Fn(String, String) -> ScenarioError + '_ {
    move |field, message| ScenarioError::Invalid { source_name: src.to_string(), field, message }
}

impl Scenario {
    /// A built-in scenario by name (`three-rooms`, `one-room`).
    pub fn builtin(name: &str) -> Result<Scenario, ScenarioError> {
        let text = match name {
            "three-rooms" => THREE_ROOMS_TOML,
            "one-room" => ONE_ROOM_TOML,
            other => return Err(ScenarioError::UnknownBuiltin(other.to_string())),
        };
        Scenario::parse(text, &format!("builtin:{name}"))
    }

    /// A built-in name, or else a path to a scenario TOML file.
    pub fn load(name_or_path: &str) -> Result<Scenario, ScenarioError> {
        if BUILTIN_NAMES.contains(&name_or_path) {
            return Scenario::builtin(name_or_path);
        }
        let path = Path::new(name_or_path);
        if !path.exists() && !name_or_path.ends_with(".toml") && !name_or_path.contains('/') {
            return Err(ScenarioError::UnknownBuiltin(name_or_path.to_string()));
        }
        Scenario::from_file(path)
    }

    /// Reads and validates a scenario file.
    pub fn from_file(path: &Path) -> Result<Scenario, ScenarioError> {
        let text =
            std::fs::read_to_string(path).map_err(|source| ScenarioError::Read { path: path.to_path_buf(), source })?;
        Scenario::parse(&text, &path.display().to_string())
    }

    /// Parses and validates scenario TOML; `source_name` names it in errors.
    pub fn parse(text: &str, source_name: &str) -> Result<Scenario, ScenarioError> {
        let de = toml::Deserializer::parse(text).map_err(|e| ScenarioError::Parse {
            source_name: source_name.to_string(),
            field: "(syntax)".into(),
            message: e.to_string().trim().to_string(),
        })?;
        let raw: RawScenario = serde_path_to_error::deserialize(de).map_err(|e| ScenarioError::Parse {
            source_name: source_name.to_string(),
            field: e.path().to_string(),
            message: e.inner().to_string().lines().next().unwrap_or_default().trim().to_string(),
        })?;
        Scenario::from_raw(raw, source_name)
    }

    fn from_raw(raw: RawScenario, src: &str) -> Result<Scenario, ScenarioError> {
        let invalid = invalid_in(src);
        if raw.name.trim().is_empty() {
            return Err(invalid("name".into(), "must not be empty".into()));
        }
        let [sx, sy] = raw.size;
        if !(1..=1024).contains(&sx) || !(1..=1024).contains(&sy) {
            return Err(invalid("size".into(), format!("each side must be in [1, 1024] cells, got [{sx}, {sy}]")));
        }
        if !(raw.wall_height.is_finite() && raw.wall_height > 0.0 && raw.wall_height <= MAX_HEIGHT) {
            return Err(invalid(
                "wall_height".into(),
                format!("must be in (0, {MAX_HEIGHT}] cells, got {}", raw.wall_height),
            ));
        }
        let walls = Self::walls(&raw, src)?;
        let targets = Self::target_groups(&raw, src)?;
        let start_cells = Self::start_cells(&raw, src)?;
        let sc = Scenario {
            name: raw.name,
            description: raw.description,
            size: raw.size,
            floor: raw.floor,
            walls,
            targets,
            start_cells,
            source: src.to_string(),
        };
        sc.validate_layout()?;
        Ok(sc)
    }

    /// The scene's wall boxes, each inside the scene with a valid height.
    fn walls(raw: &RawScenario, src: &str) -> Result<Vec<Wall>, ScenarioError> {
        let invalid = invalid_in(src);
        let [sx, sy] = raw.size;
        let mut walls = Vec::new();
        for (i, w) in raw.walls.iter().enumerate() {
            let height = w.height.unwrap_or(raw.wall_height);
            let finite = w.from.iter().chain(&w.to).all(|v| v.is_finite());
            if !finite || w.to[0] <= w.from[0] || w.to[1] <= w.from[1] {
                return Err(invalid(
                    format!("walls[{i}].to"),
                    format!("must be finite and > from on both axes, got from {:?} to {:?}", w.from, w.to),
                ));
            }
            if w.from[0] < 0.0 || w.from[1] < 0.0 || w.to[0] > sx as f32 || w.to[1] > sy as f32 {
                return Err(invalid(
                    format!("walls[{i}]"),
                    format!("must lie inside the scene [0, {sx}] × [0, {sy}], got from {:?} to {:?}", w.from, w.to),
                ));
            }
            if !(height.is_finite() && height > 0.0 && height <= MAX_HEIGHT) {
                return Err(invalid(
                    format!("walls[{i}].height"),
                    format!("must be in (0, {MAX_HEIGHT}] cells, got {height}"),
                ));
            }
            walls.push(Wall { from: w.from, to: w.to, height });
        }
        Ok(walls)
    }

    /// The target (and distractor) groups: each fixed at listed cells or placed at random in a range
    /// that keeps its footprint inside the scene.
    fn target_groups(raw: &RawScenario, src: &str) -> Result<Vec<TargetGroup>, ScenarioError> {
        let invalid = invalid_in(src);
        let [sx, sy] = raw.size;
        let mut targets = Vec::new();
        for (i, t) in raw.targets.iter().enumerate() {
            if !(t.width.is_finite() && t.width > 0.0 && t.width <= 16.0) {
                return Err(invalid(
                    format!("targets[{i}].width"),
                    format!("must be in (0, 16] cells, got {}", t.width),
                ));
            }
            if !(t.height.is_finite() && t.height > 0.0 && t.height <= MAX_HEIGHT) {
                return Err(invalid(
                    format!("targets[{i}].height"),
                    format!("must be in (0, {MAX_HEIGHT}] cells, got {}", t.height),
                ));
            }
            let footprint = (t.width - 1e-4).ceil().max(1.0) as u32;
            let placement = match (&t.at, t.count, t.cells) {
                (Some(at), None, None) => {
                    if at.is_empty() {
                        return Err(invalid(format!("targets[{i}].at"), "must list at least one cell".into()));
                    }
                    Placement::Fixed(at.clone())
                }
                (None, Some(count), Some(cells)) => {
                    if count == 0 {
                        return Err(invalid(format!("targets[{i}].count"), "must be >= 1".into()));
                    }
                    for (a, axis) in ["x", "y"].iter().enumerate() {
                        let [lo, hi] = cells[a];
                        let lim = if a == 0 { sx } else { sy };
                        // u64: `hi` comes from the file and may be any u32.
                        if lo > hi || hi as u64 + footprint as u64 > lim as u64 {
                            return Err(ScenarioError::TargetOutside {
                                source_name: src.to_string(),
                                field: format!("targets[{i}].cells"),
                                message: format!(
                                    "{axis} range [{lo}, {hi}] must be ordered and keep the {footprint}-cell footprint inside the scene (< {lim})"
                                ),
                            });
                        }
                    }
                    Placement::Random { count, cells }
                }
                _ => {
                    return Err(invalid(format!("targets[{i}]"), "give either `at = [[x, y], ...]` (fixed) or both `count` and `cells = [[x0, x1], [y0, y1]]` (random)".into()));
                }
            };
            targets.push(TargetGroup {
                shape: t.shape,
                width: t.width,
                height: t.height,
                footprint,
                placement,
                is_target: t.target,
            });
        }
        Ok(targets)
    }

    /// The cells the agent may start in (the whole scene when the file names none).
    fn start_cells(raw: &RawScenario, src: &str) -> Result<[[u32; 2]; 2], ScenarioError> {
        let invalid = invalid_in(src);
        let [sx, sy] = raw.size;
        Ok(match &raw.start {
            Some(s) => {
                for a in 0..2 {
                    let lim = raw.size[a];
                    if s.cells[a][0] > s.cells[a][1] || s.cells[a][1] >= lim {
                        return Err(invalid(
                            "start.cells".into(),
                            format!("ranges must be ordered and inside the scene, got {:?}", s.cells),
                        ));
                    }
                }
                s.cells
            }
            None => [[0, sx - 1], [0, sy - 1]],
        })
    }

    /// Whether a wall box contains the centre of cell (x, y).
    pub fn wall_at(&self, x: u32, y: u32) -> bool {
        let (cx, cy) = (x as f32 + 0.5, y as f32 + 0.5);
        self.walls.iter().any(|w| cx >= w.from[0] && cx <= w.to[0] && cy >= w.from[1] && cy <= w.to[1])
    }

    /// Whether a wall box crosses the segment between the centres of (x, y) and its neighbour in
    /// world direction `dir` (an index into [`DIRS`]). Does not check that the neighbour exists.
    pub fn wall_between(&self, x: u32, y: u32, dir: usize) -> bool {
        let (ax, ay) = (x as f32 + 0.5, y as f32 + 0.5);
        let (bx, by) = (ax + DIRS[dir][0] as f32, ay + DIRS[dir][1] as f32);
        let (lx, hx) = (ax.min(bx), ax.max(bx));
        let (ly, hy) = (ay.min(by), ay.max(by));
        // The segment is axis-aligned: it meets a box iff their bounding boxes overlap.
        self.walls.iter().any(|w| lx <= w.to[0] && hx >= w.from[0] && ly <= w.to[1] && hy >= w.from[1])
    }

    /// Cells not covered by walls, in row-major order (y outer).
    pub fn free_cells(&self) -> Vec<[u32; 2]> {
        let mut v = Vec::new();
        for y in 0..self.size[1] {
            for x in 0..self.size[0] {
                if !self.wall_at(x, y) {
                    v.push([x, y]);
                }
            }
        }
        v
    }

    /// Whether a footprint of side `fp` with lower-left cell `at` overlaps a wall: a wall containing
    /// one of its cell centres or a wall crossing the open square.
    pub fn footprint_hits_wall(&self, at: [u32; 2], fp: u32) -> Option<[u32; 2]> {
        let (x0, y0) = (at[0] as f32, at[1] as f32);
        let (x1, y1) = (x0 + fp as f32, y0 + fp as f32);
        for w in &self.walls {
            if w.from[0] < x1 && w.to[0] > x0 && w.from[1] < y1 && w.to[1] > y0 {
                let cx = (w.from[0].max(x0).floor() as u32).clamp(at[0], at[0] + fp - 1);
                let cy = (w.from[1].max(y0).floor() as u32).clamp(at[1], at[1] + fp - 1);
                return Some([cx, cy]);
            }
        }
        None
    }

    /// Connected regions of the free cells, given extra blocked cells; each region as a list of cells.
    pub fn regions(&self, blocked: &[bool]) -> Vec<Vec<[u32; 2]>> {
        let [sx, sy] = self.size;
        let idx = |x: u32, y: u32| (y * sx + x) as usize;
        let mut seen = vec![false; (sx * sy) as usize];
        let mut out = Vec::new();
        for y in 0..sy {
            for x in 0..sx {
                if seen[idx(x, y)] || blocked[idx(x, y)] || self.wall_at(x, y) {
                    continue;
                }
                let mut region = Vec::new();
                let mut stack = vec![[x, y]];
                seen[idx(x, y)] = true;
                while let Some([cx, cy]) = stack.pop() {
                    region.push([cx, cy]);
                    for (d, dv) in DIRS.iter().enumerate() {
                        let (nx, ny) = (cx as i64 + dv[0] as i64, cy as i64 + dv[1] as i64);
                        if nx < 0 || ny < 0 || nx >= sx as i64 || ny >= sy as i64 {
                            continue;
                        }
                        let (nx, ny) = (nx as u32, ny as u32);
                        if seen[idx(nx, ny)]
                            || blocked[idx(nx, ny)]
                            || self.wall_at(nx, ny)
                            || self.wall_between(cx, cy, d)
                        {
                            continue;
                        }
                        seen[idx(nx, ny)] = true;
                        stack.push([nx, ny]);
                    }
                }
                region.sort_by_key(|c| (c[1], c[0]));
                out.push(region);
            }
        }
        out
    }

    fn validate_layout(&self) -> Result<(), ScenarioError> {
        let src = self.source.clone();
        let [sx, sy] = self.size;
        let empty = vec![false; (sx * sy) as usize];
        let regions = self.regions(&empty);
        if regions.is_empty() {
            return Err(ScenarioError::Invalid {
                source_name: src,
                field: "walls".into(),
                message: "no free cell is left for the agent".into(),
            });
        }
        if regions.len() > 1 {
            return Err(ScenarioError::unreachable(src, &regions, false));
        }
        // Fixed targets: inside, off walls, no overlaps.
        let mut owner: Vec<Option<String>> = vec![None; (sx * sy) as usize];
        let mut blocked = empty.clone();
        for (i, t) in self.targets.iter().enumerate() {
            let Placement::Fixed(at) = &t.placement else { continue };
            for (j, &c) in at.iter().enumerate() {
                let field = format!("targets[{i}].at[{j}]");
                // u64: the cell comes from the file and may be any u32.
                if c[0] as u64 + t.footprint as u64 > sx as u64 || c[1] as u64 + t.footprint as u64 > sy as u64 {
                    return Err(ScenarioError::TargetOutside {
                        source_name: src,
                        field,
                        message: format!(
                            "footprint {}×{} at cell ({}, {}) leaves the {sx}×{sy} scene",
                            t.footprint, t.footprint, c[0], c[1]
                        ),
                    });
                }
                if let Some(w) = self.footprint_hits_wall(c, t.footprint) {
                    return Err(ScenarioError::TargetOutside {
                        source_name: src,
                        field,
                        message: format!(
                            "footprint at cell ({}, {}) overlaps a wall at cell ({}, {}): targets must stand in the free area",
                            c[0], c[1], w[0], w[1]
                        ),
                    });
                }
                for dy in 0..t.footprint {
                    for dx in 0..t.footprint {
                        let k = ((c[1] + dy) * sx + c[0] + dx) as usize;
                        if let Some(prev) = &owner[k] {
                            return Err(ScenarioError::TargetsOverlap {
                                source_name: src,
                                a: prev.clone(),
                                b: field,
                                cell: [c[0] + dx, c[1] + dy],
                            });
                        }
                        owner[k] = Some(field.clone());
                        blocked[k] = true;
                    }
                }
            }
        }
        let regions = self.regions(&blocked);
        if regions.len() > 1 {
            return Err(ScenarioError::unreachable(src, &regions, true));
        }
        if regions.is_empty() {
            return Err(ScenarioError::Invalid {
                source_name: src,
                field: "targets".into(),
                message: "the targets leave no free cell for the agent".into(),
            });
        }
        // Random groups: at least one candidate cell must be free of walls.
        for (i, t) in self.targets.iter().enumerate() {
            let Placement::Random { count, cells } = &t.placement else { continue };
            let mut n = 0u64;
            for y in cells[1][0]..=cells[1][1] {
                for x in cells[0][0]..=cells[0][1] {
                    if self.footprint_hits_wall([x, y], t.footprint).is_none() {
                        n += 1;
                    }
                }
            }
            if n < *count as u64 {
                return Err(ScenarioError::TargetOutside {
                    source_name: src,
                    field: format!("targets[{i}].cells"),
                    message: format!("only {n} wall-free placements for {count} targets"),
                });
            }
        }
        let starts = regions[0]
            .iter()
            .filter(|c| {
                (self.start_cells[0][0]..=self.start_cells[0][1]).contains(&c[0])
                    && (self.start_cells[1][0]..=self.start_cells[1][1]).contains(&c[1])
            })
            .count();
        if starts == 0 {
            return Err(ScenarioError::Invalid {
                source_name: src,
                field: "start.cells".into(),
                message: "contains no free cell".into(),
            });
        }
        Ok(())
    }

    /// Total number of targets placed each episode (distractor groups, `target = false`, excluded).
    pub fn target_count(&self) -> usize {
        self.targets
            .iter()
            .filter(|t| t.is_target)
            .map(|t| match &t.placement {
                Placement::Fixed(v) => v.len(),
                Placement::Random { count, .. } => *count as usize,
            })
            .sum()
    }
}
