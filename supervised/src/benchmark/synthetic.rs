//! The procedural dataset behind `supervised gen-dataset`: clouds sampled on the surfaces of primitive
//! shapes, written in the official HDF5 layout (see [`super::data`]) so the same loader reads them.
//!
//! * **Classification**: eight classes, one primitive each — box, cylinder, cone, sphere, torus,
//!   square pyramid, capsule, octahedron — with per-cloud random proportions.
//! * **Segmentation**: six objects built from primitives, each primitive a part with a global part
//!   id as in ShapeNet Parts (a category owns a contiguous range of ids): table (top, legs),
//!   mushroom lamp (stem, cap), rocket (body, nose, fins), mug (body, handle), dumbbell (bar,
//!   weights), chair (seat, back, legs) — 14 part types.
//!
//! Points are drawn uniformly over the surface (each piece chosen with probability proportional to
//! its area), then every cloud gets a uniformly random rotation, a random scale in [0.6, 1.2] and
//! Gaussian noise (σ = 0.01 of the unit size). The generator is a ChaCha8 stream per cloud seeded
//! from `--seed`, the split and the cloud's index, so a seed gives the same clouds whatever else
//! changes. Clouds are shuffled across classes and written 2048 per file with deflate
//! compression, like the official files.

use std::f32::consts::PI;
use std::path::{Path, PathBuf};

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};

use super::data::Task;

/// What to generate.
#[derive(Debug, Clone)]
pub struct GenConfig {
    /// Classification or segmentation.
    pub task: Task,
    /// Training clouds per class (category).
    pub per_class: usize,
    /// Test clouds per class (category).
    pub test_per_class: usize,
    /// Points per cloud (the official files: 2048).
    pub points: usize,
    /// Seed of every random choice.
    pub seed: u64,
}

/// Why generation failed.
#[derive(Debug, thiserror::Error)]
pub enum GenError {
    /// An I/O error, with its file.
    #[error(transparent)]
    Io(#[from] common::error::PathIo),
    /// HDF5 could not write a file.
    #[error("writing {path}: {source}")]
    Hdf5 {
        /// The file.
        path: PathBuf,
        /// HDF5's error.
        source: hdf5::Error,
    },
    /// A count is out of range.
    #[error("{0}")]
    Config(String),
}

/// What was written.
#[derive(Debug, Clone, serde::Serialize)]
pub struct GenSummary {
    /// The task.
    pub task: Task,
    /// Class (category) names, in label order.
    pub classes: Vec<String>,
    /// Part types (segmentation; 0 for classification).
    pub part_types: usize,
    /// Training clouds.
    pub train_clouds: usize,
    /// Test clouds.
    pub test_clouds: usize,
    /// Points per cloud.
    pub points: usize,
    /// Files written, relative to the output directory.
    pub files: Vec<String>,
}

type V3 = [f32; 3];

/// A primitive surface in its local frame (z up, centred at the origin unless said otherwise).
#[derive(Debug, Clone, Copy)]
enum Shape {
    /// Box with half extents.
    Cuboid(V3),
    /// Cylinder of radius r and height h along z, with or without its two caps.
    Cylinder { r: f32, h: f32, caps: bool },
    /// Cone of base radius r at z = −h/2 and apex at z = +h/2, with its base disc.
    Cone { r: f32, h: f32 },
    /// Sphere of radius r (the upper half, z ≥ 0, with `half`).
    Sphere { r: f32, half: bool },
    /// Torus around z: major radius big, tube radius small, over the fraction `arc` of the turn.
    Torus { big: f32, small: f32, arc: f32 },
    /// Square pyramid: base side s at z = −h/2, apex at +h/2, with its base.
    Pyramid { s: f32, h: f32 },
    /// Octahedron with semi-axes.
    Octahedron(V3),
}

fn tri_area(a: V3, b: V3, c: V3) -> f32 {
    let u = sub(b, a);
    let v = sub(c, a);
    let n = [u[1] * v[2] - u[2] * v[1], u[2] * v[0] - u[0] * v[2], u[0] * v[1] - u[1] * v[0]];
    0.5 * (n[0] * n[0] + n[1] * n[1] + n[2] * n[2]).sqrt()
}

fn sub(a: V3, b: V3) -> V3 {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}

fn tri_sample(a: V3, b: V3, c: V3, rng: &mut ChaCha8Rng) -> V3 {
    let (mut u, mut v): (f32, f32) = (rng.random(), rng.random());
    if u + v > 1.0 {
        u = 1.0 - u;
        v = 1.0 - v;
    }
    [0, 1, 2].map(|i| a[i] + u * (b[i] - a[i]) + v * (c[i] - a[i]))
}

fn pick<R: Rng>(weights: &[f32], rng: &mut R) -> usize {
    let total: f32 = weights.iter().sum();
    let mut x = rng.random::<f32>() * total;
    for (i, w) in weights.iter().enumerate() {
        if x < *w {
            return i;
        }
        x -= w;
    }
    weights.len() - 1
}

impl Shape {
    fn triangles(&self) -> Vec<[V3; 3]> {
        match *self {
            Shape::Pyramid { s, h } => {
                let (a, z0, z1) = (s / 2.0, -h / 2.0, h / 2.0);
                let base = [[-a, -a, z0], [a, -a, z0], [a, a, z0], [-a, a, z0]];
                let apex = [0.0, 0.0, z1];
                let mut t: Vec<[V3; 3]> = (0..4).map(|i| [base[i], base[(i + 1) % 4], apex]).collect();
                t.push([base[0], base[1], base[2]]);
                t.push([base[0], base[2], base[3]]);
                t
            }
            Shape::Octahedron([x, y, z]) => {
                let mut t = Vec::new();
                for sx in [-x, x] {
                    for sy in [-y, y] {
                        for sz in [-z, z] {
                            t.push([[sx, 0.0, 0.0], [0.0, sy, 0.0], [0.0, 0.0, sz]]);
                        }
                    }
                }
                t
            }
            _ => Vec::new(),
        }
    }

    fn area(&self) -> f32 {
        match *self {
            Shape::Cuboid([a, b, c]) => 8.0 * (a * b + b * c + a * c),
            Shape::Cylinder { r, h, caps } => 2.0 * PI * r * h + if caps { 2.0 * PI * r * r } else { 0.0 },
            Shape::Cone { r, h } => PI * r * (r * r + h * h).sqrt() + PI * r * r,
            Shape::Sphere { r, half } => 4.0 * PI * r * r * if half { 0.5 } else { 1.0 },
            Shape::Torus { big, small, arc } => 4.0 * PI * PI * big * small * arc,
            Shape::Pyramid { .. } | Shape::Octahedron(_) => {
                self.triangles().iter().map(|t| tri_area(t[0], t[1], t[2])).sum()
            }
        }
    }

    fn sample(&self, rng: &mut ChaCha8Rng) -> V3 {
        let u = |rng: &mut ChaCha8Rng| rng.random::<f32>();
        let disc = |r: f32, z: f32, rng: &mut ChaCha8Rng| {
            let (rr, t) = (r * rng.random::<f32>().sqrt(), 2.0 * PI * rng.random::<f32>());
            [rr * t.cos(), rr * t.sin(), z]
        };
        match *self {
            Shape::Cuboid([a, b, c]) => {
                let faces = [b * c, b * c, a * c, a * c, a * b, a * b];
                let f = pick(&faces, rng);
                let (s, t) = (2.0 * u(rng) - 1.0, 2.0 * u(rng) - 1.0);
                match f {
                    0 => [a, s * b, t * c],
                    1 => [-a, s * b, t * c],
                    2 => [s * a, b, t * c],
                    3 => [s * a, -b, t * c],
                    4 => [s * a, t * b, c],
                    _ => [s * a, t * b, -c],
                }
            }
            Shape::Cylinder { r, h, caps } => {
                let side = 2.0 * PI * r * h;
                let cap = if caps { PI * r * r } else { 0.0 };
                match pick(&[side, cap, cap], rng) {
                    0 => {
                        let t = 2.0 * PI * u(rng);
                        [r * t.cos(), r * t.sin(), h * (u(rng) - 0.5)]
                    }
                    1 => disc(r, h / 2.0, rng),
                    _ => disc(r, -h / 2.0, rng),
                }
            }
            Shape::Cone { r, h } => {
                let lateral = PI * r * (r * r + h * h).sqrt();
                if pick(&[lateral, PI * r * r], rng) == 0 {
                    // Uniform on the lateral surface: the distance from the apex grows as √u.
                    let (d, t) = (u(rng).sqrt(), 2.0 * PI * u(rng));
                    [d * r * t.cos(), d * r * t.sin(), h / 2.0 - d * h]
                } else {
                    disc(r, -h / 2.0, rng)
                }
            }
            Shape::Sphere { r, half } => {
                let g: V3 = [0; 3].map(|_| StandardNormal.sample(rng));
                let n = (g[0] * g[0] + g[1] * g[1] + g[2] * g[2]).sqrt().max(1e-12);
                let z = if half { (g[2] / n).abs() } else { g[2] / n };
                [r * g[0] / n, r * g[1] / n, r * z]
            }
            Shape::Torus { big, small, arc } => loop {
                // Rejection on the tube angle: the area element grows with the distance from the axis.
                let (t, p) = (2.0 * PI * arc * u(rng), 2.0 * PI * u(rng));
                if u(rng) * (big + small) <= big + small * p.cos() {
                    let d = big + small * p.cos();
                    break [d * t.cos(), d * t.sin(), small * p.sin()];
                }
            },
            Shape::Pyramid { .. } | Shape::Octahedron(_) => {
                let tris = self.triangles();
                let areas: Vec<f32> = tris.iter().map(|t| tri_area(t[0], t[1], t[2])).collect();
                let t = tris[pick(&areas, rng)];
                tri_sample(t[0], t[1], t[2], rng)
            }
        }
    }
}

/// A placed primitive: rotation (row-major) and offset, and the part it belongs to.
#[derive(Debug, Clone, Copy)]
struct Piece {
    shape: Shape,
    rot: [V3; 3],
    offset: V3,
    part: u8,
}

const ID: [V3; 3] = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]];

fn piece(shape: Shape, offset: V3, part: u8) -> Piece {
    Piece { shape, rot: ID, offset, part }
}

fn rot_z(a: f32) -> [V3; 3] {
    [[a.cos(), -a.sin(), 0.0], [a.sin(), a.cos(), 0.0], [0.0, 0.0, 1.0]]
}

fn rot_x(a: f32) -> [V3; 3] {
    [[1.0, 0.0, 0.0], [0.0, a.cos(), -a.sin()], [0.0, a.sin(), a.cos()]]
}

fn mat_mul(a: &[V3; 3], b: &[V3; 3]) -> [V3; 3] {
    let mut m = [[0f32; 3]; 3];
    for i in 0..3 {
        for j in 0..3 {
            m[i][j] = (0..3).map(|k| a[i][k] * b[k][j]).sum();
        }
    }
    m
}

fn apply(m: &[V3; 3], v: V3) -> V3 {
    [0, 1, 2].map(|i| m[i][0] * v[0] + m[i][1] * v[1] + m[i][2] * v[2])
}

/// A uniformly random rotation (from a uniformly random unit quaternion).
fn random_rotation(rng: &mut ChaCha8Rng) -> [V3; 3] {
    let q: [f32; 4] = loop {
        let g: [f32; 4] = [0; 4].map(|_| StandardNormal.sample(rng));
        let n = g.iter().map(|x| x * x).sum::<f32>().sqrt();
        if n > 1e-6 {
            break g.map(|x| x / n);
        }
    };
    let [w, x, y, z] = q;
    [
        [1.0 - 2.0 * (y * y + z * z), 2.0 * (x * y - w * z), 2.0 * (x * z + w * y)],
        [2.0 * (x * y + w * z), 1.0 - 2.0 * (x * x + z * z), 2.0 * (y * z - w * x)],
        [2.0 * (x * z - w * y), 2.0 * (y * z + w * x), 1.0 - 2.0 * (x * x + y * y)],
    ]
}

const CLASS_NAMES: [&str; 8] = ["box", "cylinder", "cone", "sphere", "torus", "pyramid", "capsule", "octahedron"];
const OBJECT_NAMES: [&str; 6] = ["table", "lamp", "rocket", "mug", "dumbbell", "chair"];
const PART_TYPES: usize = 14;

fn range(rng: &mut ChaCha8Rng, lo: f32, hi: f32) -> f32 {
    rng.random_range(lo..hi)
}

/// The pieces of one cloud of classification class `c`.
fn class_pieces(c: usize, rng: &mut ChaCha8Rng) -> Vec<Piece> {
    let s = match c {
        0 => Shape::Cuboid([range(rng, 0.3, 1.0), range(rng, 0.3, 1.0), range(rng, 0.3, 1.0)]),
        1 => Shape::Cylinder { r: range(rng, 0.3, 0.7), h: range(rng, 0.8, 2.0), caps: true },
        2 => Shape::Cone { r: range(rng, 0.4, 0.8), h: range(rng, 0.8, 1.6) },
        3 => Shape::Sphere { r: 1.0, half: false },
        4 => Shape::Torus { big: 0.8, small: range(rng, 0.15, 0.4), arc: 1.0 },
        5 => Shape::Pyramid { s: range(rng, 0.8, 1.4), h: range(rng, 0.8, 1.5) },
        6 => {
            let (r, h) = (range(rng, 0.25, 0.5), range(rng, 0.6, 1.4));
            return vec![
                piece(Shape::Cylinder { r, h, caps: false }, [0.0; 3], 0),
                piece(Shape::Sphere { r, half: true }, [0.0, 0.0, h / 2.0], 0),
                Piece { shape: Shape::Sphere { r, half: true }, rot: rot_x(PI), offset: [0.0, 0.0, -h / 2.0], part: 0 },
            ];
        }
        _ => Shape::Octahedron([range(rng, 0.6, 1.0), range(rng, 0.6, 1.0), range(rng, 0.6, 1.0)]),
    };
    vec![piece(s, [0.0; 3], 0)]
}

/// The pieces of one object of segmentation category `c`, with global part ids.
fn object_pieces(c: usize, rng: &mut ChaCha8Rng) -> Vec<Piece> {
    let mut v = Vec::new();
    match c {
        0 => {
            // Table: top (0), four legs (1).
            let (w, d, t, h) =
                (range(rng, 0.7, 1.2), range(rng, 0.4, 0.8), range(rng, 0.03, 0.08), range(rng, 0.5, 0.9));
            v.push(piece(Shape::Cuboid([w, d, t]), [0.0, 0.0, h], 0));
            let r = range(rng, 0.03, 0.07);
            for (sx, sy) in [(-1.0, -1.0), (1.0, -1.0), (1.0, 1.0), (-1.0, 1.0)] {
                v.push(piece(
                    Shape::Cylinder { r, h, caps: false },
                    [sx * (w - 2.0 * r), sy * (d - 2.0 * r), h / 2.0],
                    1,
                ));
            }
        }
        1 => {
            // Lamp: stem (2), cap (3).
            let (h, r, cap) = (range(rng, 0.8, 1.4), range(rng, 0.05, 0.12), range(rng, 0.35, 0.6));
            v.push(piece(Shape::Cylinder { r, h, caps: true }, [0.0, 0.0, h / 2.0], 2));
            v.push(piece(Shape::Sphere { r: cap, half: true }, [0.0, 0.0, h], 3));
        }
        2 => {
            // Rocket: body (4), nose (5), three fins (6).
            let (r, h, nose) = (range(rng, 0.15, 0.3), range(rng, 1.0, 1.6), range(rng, 0.3, 0.6));
            v.push(piece(Shape::Cylinder { r, h, caps: false }, [0.0; 3], 4));
            v.push(piece(Shape::Cone { r, h: nose }, [0.0, 0.0, h / 2.0 + nose / 2.0], 5));
            let (fw, fh) = (range(rng, 0.15, 0.3), range(rng, 0.2, 0.4));
            for k in 0..3 {
                let a = 2.0 * PI * k as f32 / 3.0;
                let m = rot_z(a);
                let off = apply(&m, [r + fw, 0.0, -h / 2.0 + fh]);
                v.push(Piece { shape: Shape::Cuboid([fw, 0.015, fh]), rot: m, offset: off, part: 6 });
            }
        }
        3 => {
            // Mug: body (7, open top), handle (8, half torus on the side).
            let (r, h) = (range(rng, 0.35, 0.55), range(rng, 0.6, 1.1));
            v.push(piece(Shape::Cylinder { r, h, caps: false }, [0.0; 3], 7));
            v.push(piece(Shape::Cylinder { r, h: 0.0, caps: true }, [0.0, 0.0, -h / 2.0], 7));
            let big = range(rng, 0.2, 0.3);
            let m = mat_mul(&rot_x(PI / 2.0), &rot_z(-PI / 2.0));
            v.push(Piece {
                shape: Shape::Torus { big, small: 0.05, arc: 0.5 },
                rot: m,
                offset: [r, 0.0, 0.0],
                part: 8,
            });
        }
        4 => {
            // Dumbbell: bar (9), two weights (10).
            let (len, r, w) = (range(rng, 0.8, 1.4), range(rng, 0.04, 0.09), range(rng, 0.2, 0.4));
            v.push(piece(Shape::Cylinder { r, h: len, caps: false }, [0.0; 3], 9));
            v.push(piece(Shape::Sphere { r: w, half: false }, [0.0, 0.0, len / 2.0], 10));
            v.push(piece(Shape::Sphere { r: w, half: false }, [0.0, 0.0, -len / 2.0], 10));
        }
        _ => {
            // Chair: seat (11), back (12), legs (13).
            let (w, t, h, bh) =
                (range(rng, 0.35, 0.55), range(rng, 0.03, 0.07), range(rng, 0.4, 0.7), range(rng, 0.4, 0.8));
            v.push(piece(Shape::Cuboid([w, w, t]), [0.0, 0.0, h], 11));
            v.push(piece(Shape::Cuboid([w, t, bh / 2.0]), [0.0, w - t, h + t + bh / 2.0], 12));
            let r = range(rng, 0.03, 0.06);
            for (sx, sy) in [(-1.0, -1.0), (1.0, -1.0), (1.0, 1.0), (-1.0, 1.0)] {
                v.push(piece(Shape::Cylinder { r, h, caps: false }, [sx * (w - r), sy * (w - r), h / 2.0], 13));
            }
        }
    }
    v
}

/// Samples one cloud of class (category) `c`: `[points, 3]` positions and per-point parts.
fn cloud(task: Task, c: usize, points: usize, rng: &mut ChaCha8Rng) -> (Vec<f32>, Vec<u8>) {
    let pieces = match task {
        Task::Classification => class_pieces(c, rng),
        Task::Segmentation => object_pieces(c, rng),
    };
    let areas: Vec<f32> = pieces.iter().map(|p| p.shape.area().max(1e-6)).collect();
    let rot = random_rotation(rng);
    let scale = range(rng, 0.6, 1.2);
    let mut pos = Vec::with_capacity(points * 3);
    let mut parts = Vec::with_capacity(points);
    for _ in 0..points {
        let p = &pieces[pick(&areas, rng)];
        let local = p.shape.sample(rng);
        let placed = apply(&p.rot, local);
        let world = apply(&rot, [0, 1, 2].map(|i| placed[i] + p.offset[i]));
        for x in world {
            let n: f32 = StandardNormal.sample(rng);
            pos.push(x * scale + 0.01 * n);
        }
        parts.push(p.part);
    }
    (pos, parts)
}

fn seed_for(seed: u64, split: u64, index: u64) -> u64 {
    // SplitMix64 of the three, so nearby seeds give unrelated streams.
    let mut z = seed ^ split.wrapping_mul(0xd1b5_4a32_d192_ed03) ^ index.wrapping_mul(0x9e37_79b9_7f4a_7c15);
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
}

/// Clouds per HDF5 file (the official releases: 2048).
pub const CLOUDS_PER_FILE: usize = 2048;

/// Generates the dataset into `out` (created if needed; existing files of the same names are
/// replaced atomically, each written to a temporary name and renamed).
pub fn generate(out: &Path, cfg: &GenConfig, mut progress: impl FnMut(usize, usize)) -> Result<GenSummary, GenError> {
    if cfg.per_class == 0 || cfg.test_per_class == 0 {
        return Err(GenError::Config(format!(
            "--per-class ({}) and the test clouds per class ({}) must be at least 1",
            cfg.per_class, cfg.test_per_class
        )));
    }
    if cfg.points == 0 {
        return Err(GenError::Config("--points must be at least 1".into()));
    }
    let io = |path: &Path| common::error::at::<GenError>(path);
    std::fs::create_dir_all(out).map_err(io(out))?;
    let names: Vec<String> = match cfg.task {
        Task::Classification => CLASS_NAMES.iter().map(|s| s.to_string()).collect(),
        Task::Segmentation => OBJECT_NAMES.iter().map(|s| s.to_string()).collect(),
    };
    let classes = names.len();
    let total = classes * (cfg.per_class + cfg.test_per_class);
    let mut done = 0;
    let mut files = Vec::new();
    let mut counts = [0usize; 2];
    for (si, (split, per)) in [("train", cfg.per_class), ("test", cfg.test_per_class)].into_iter().enumerate() {
        // Labels in class order, then shuffled (the official files mix classes).
        let mut labels: Vec<usize> = (0..classes).flat_map(|c| std::iter::repeat_n(c, per)).collect();
        let mut order_rng = ChaCha8Rng::seed_from_u64(seed_for(cfg.seed, 10 + si as u64, 0));
        rand::seq::SliceRandom::shuffle(labels.as_mut_slice(), &mut order_rng);
        counts[si] = labels.len();
        let mut list = String::new();
        for (k, chunk) in labels.chunks(CLOUDS_PER_FILE).enumerate() {
            let name = format!("ply_data_{split}{k}.h5");
            let mut data = Vec::with_capacity(chunk.len() * cfg.points * 3);
            let mut pid = Vec::with_capacity(chunk.len() * cfg.points);
            let mut label = Vec::with_capacity(chunk.len());
            for (j, &c) in chunk.iter().enumerate() {
                let index = (k * CLOUDS_PER_FILE + j) as u64;
                let mut rng = ChaCha8Rng::seed_from_u64(seed_for(cfg.seed, si as u64, index));
                let (pos, parts) = cloud(cfg.task, c, cfg.points, &mut rng);
                data.extend(pos);
                pid.extend(parts);
                label.push(c as u8);
                done += 1;
                progress(done, total);
            }
            let path = out.join(&name);
            write_h5(
                &path,
                chunk.len(),
                cfg.points,
                &data,
                &label,
                (cfg.task == Task::Segmentation).then_some(&pid[..]),
            )?;
            list.push_str(&name);
            list.push('\n');
            files.push(name);
        }
        let list_name = format!("{split}_files.txt");
        common::run::write_atomic(&out.join(&list_name), list.as_bytes()).map_err(io(&out.join(&list_name)))?;
        files.push(list_name);
    }
    let mut shape_names = names.join("\n");
    shape_names.push('\n');
    common::run::write_atomic(&out.join("shape_names.txt"), shape_names.as_bytes())
        .map_err(io(&out.join("shape_names.txt")))?;
    files.push("shape_names.txt".into());
    Ok(GenSummary {
        task: cfg.task,
        classes: names,
        part_types: if cfg.task == Task::Segmentation { PART_TYPES } else { 0 },
        train_clouds: counts[0],
        test_clouds: counts[1],
        points: cfg.points,
        files,
    })
}

/// Writes one file of the official layout: `data` f32 `[n, p, 3]`, `label` u8 `[n, 1]` and, for
/// segmentation, `pid` u8 `[n, p]`, chunked per cloud and deflate-compressed (level 4, like
/// PointNet's `save_h5`). Written under a temporary name and renamed into place.
pub fn write_h5(
    path: &Path,
    n: usize,
    p: usize,
    data: &[f32],
    label: &[u8],
    pid: Option<&[u8]>,
) -> Result<(), GenError> {
    let h5 = |source| GenError::Hdf5 { path: path.to_path_buf(), source };
    let write = |tmp: &Path| {
        {
            let f = hdf5::File::create(tmp).map_err(h5)?;
            let d = f.new_dataset::<f32>().shape([n, p, 3]).chunk([1, p, 3]).deflate(4).create("data").map_err(h5)?;
            d.write_raw(data).map_err(h5)?;
            let l = f.new_dataset::<u8>().shape([n, 1]).create("label").map_err(h5)?;
            l.write_raw(label).map_err(h5)?;
            if let Some(pid) = pid {
                let d = f.new_dataset::<u8>().shape([n, p]).chunk([1, p]).deflate(4).create("pid").map_err(h5)?;
                d.write_raw(pid).map_err(h5)?;
            }
            f.flush().map_err(h5)?;
        }
        std::fs::File::open(tmp).and_then(|f| f.sync_all()).map_err(common::error::at(tmp))
    };
    common::run::write_atomic_with(path, write, common::error::at(path))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn areas_match_sampling_extent_and_shapes_are_bounded() {
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        for c in 0..CLASS_NAMES.len() {
            let (pos, parts) = cloud(Task::Classification, c, 500, &mut rng);
            assert_eq!((pos.len(), parts.len()), (1500, 500));
            assert!(pos.iter().all(|x| x.is_finite() && x.abs() < 3.0), "class {c}");
        }
        for c in 0..OBJECT_NAMES.len() {
            let (_, parts) = cloud(Task::Segmentation, c, 2000, &mut rng);
            let set: std::collections::BTreeSet<u8> = parts.iter().copied().collect();
            // Every part of the object is hit with 2000 points, and all ids are the category's.
            let want: std::collections::BTreeSet<u8> = object_pieces(c, &mut rng).iter().map(|p| p.part).collect();
            assert_eq!(set, want, "object {c}");
            assert!(set.iter().all(|p| (*p as usize) < PART_TYPES));
        }
        // Closed-form areas: unit sphere 4π, a 1×1×1 half-extent box 24.
        assert!((Shape::Sphere { r: 1.0, half: false }.area() - 4.0 * PI).abs() < 1e-5);
        assert!((Shape::Cuboid([1.0; 3]).area() - 24.0).abs() < 1e-5);
        assert!((Shape::Octahedron([1.0; 3]).area() - 4.0 * 3f32.sqrt()).abs() < 1e-4);
        // Samples lie on the surfaces.
        for _ in 0..200 {
            let p = Shape::Torus { big: 0.8, small: 0.2, arc: 1.0 }.sample(&mut rng);
            let d = ((p[0] * p[0] + p[1] * p[1]).sqrt() - 0.8).hypot(p[2]);
            assert!((d - 0.2).abs() < 1e-4);
            let q = Shape::Cone { r: 0.5, h: 1.0 }.sample(&mut rng);
            let on_side = ((q[0] * q[0] + q[1] * q[1]).sqrt() - 0.5 * (0.5 - q[2])).abs() < 1e-4;
            assert!(on_side || (q[2] + 0.5).abs() < 1e-5);
        }
        let r = random_rotation(&mut rng);
        let rt = mat_mul(&r, &[[r[0][0], r[1][0], r[2][0]], [r[0][1], r[1][1], r[2][1]], [r[0][2], r[1][2], r[2][2]]]);
        for (i, row) in rt.iter().enumerate() {
            for (j, v) in row.iter().enumerate() {
                assert!((v - if i == j { 1.0 } else { 0.0 }).abs() < 1e-5, "R·Rᵀ = I");
            }
        }
    }
}
