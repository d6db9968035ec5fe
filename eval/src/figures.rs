//! The report's figures, each written as PNG and SVG with plotters: the paper's Fig. 3 left
//! (learning curves), Fig. 3 right (the paired evaluation per step), Fig. 4 (a trajectory at four
//! moments) and Fig. 5 (the representative points FPS and CSS keep); and a run's validation curve
//! (`actor curve`).
//!
//! Text is drawn with DejaVu Sans, embedded (`assets/DejaVuSans.ttf`, Bitstream Vera licence beside
//! it), so a figure looks the same on any machine; axes carry their units (cells, points of reward,
//! episodes, steps).

use std::path::{Path, PathBuf};
use std::sync::Once;

use plotters::coord::Shift;
use plotters::prelude::*;
use plotters::style::FontStyle;

use common::cloud::LABEL_TARGET;

use crate::evaluate::PolicySummary;
use sim::env::Env;

const FONT: &str = "sans-serif";
static FONT_BYTES: &[u8] = include_bytes!("../../assets/DejaVuSans.ttf");

fn register_font() {
    static ONCE: Once = Once::new();
    ONCE.call_once(|| {
        if plotters::style::register_font(FONT, FontStyle::Normal, FONT_BYTES).is_err() {
            tracing::warn!("the embedded font did not load; figure text may be missing");
        }
    });
}

/// Why a figure could not be written.
#[derive(Debug, thiserror::Error)]
pub enum FigureError {
    /// Drawing failed.
    #[error("cannot draw {path}: {message}")]
    Draw {
        /// The file.
        path: PathBuf,
        /// plotters' message.
        message: String,
    },
    /// An I/O error, with its file.
    #[error(transparent)]
    Io(#[from] common::error::PathIo),
}

/// A figure that can be drawn on any plotters backend.
pub trait Figure {
    /// Size in pixels.
    fn size(&self) -> (u32, u32);
    /// Draws the figure.
    fn draw<DB: DrawingBackend>(&self, root: &DrawingArea<DB, Shift>) -> Result<(), String>;
}

/// Writes `fig` as `stem.png` and `stem.svg` (each drawn to a temporary file, then renamed).
pub fn save(fig: &impl Figure, stem: &Path) -> Result<Vec<PathBuf>, FigureError> {
    register_font();
    let mut out = Vec::new();
    for ext in ["png", "svg"] {
        let path = stem.with_extension(ext);
        let draw = |tmp: &Path| {
            let drawn = if ext == "png" {
                let root = BitMapBackend::new(tmp, fig.size()).into_drawing_area();
                fig.draw(&root).and_then(|_| root.present().map_err(|e| e.to_string()))
            } else {
                let root = SVGBackend::new(tmp, fig.size()).into_drawing_area();
                fig.draw(&root).and_then(|_| root.present().map_err(|e| e.to_string()))
            };
            drawn.map_err(|message| FigureError::Draw { path: path.clone(), message })
        };
        common::run::write_atomic_with(&path, draw, common::error::at(&path))?;
        out.push(path);
    }
    Ok(out)
}

fn err<E: std::fmt::Display>(e: E) -> String {
    e.to_string()
}

/// The colour of a network family in the learning curves (the paper: EncDec blue, Segm red).
pub fn network_colour(network: &str) -> RGBColor {
    if network.starts_with("encdec") {
        RGBColor(31, 90, 180)
    } else if network.starts_with("segm") {
        RGBColor(200, 30, 30)
    } else if network.starts_with("classif") {
        RGBColor(120, 60, 170)
    } else {
        RGBColor(230, 120, 10)
    }
}

/// `c` lightened towards white by `t` in [0, 1].
pub fn lighten(c: RGBColor, t: f64) -> RGBColor {
    let f = |x: u8| (x as f64 + (255.0 - x as f64) * t).round() as u8;
    RGBColor(f(c.0), f(c.1), f(c.2))
}

const GREEDY: RGBColor = RGBColor(20, 140, 40);
const RANDOM: RGBColor = RGBColor(120, 120, 120);
const RL: RGBColor = RGBColor(31, 90, 180);

/// One smoothed learning curve of Fig. 3 left.
#[derive(Debug, Clone)]
pub struct RunCurve {
    /// Legend text (network and seed).
    pub label: String,
    /// Its colour (network hue, seed shade).
    pub colour: RGBColor,
    /// The smoothed return per episode.
    pub smoothed: Vec<f64>,
    /// The raw return per episode, drawn as faint dots under the line (empty: none; with no
    /// `smoothed` line the dots carry the legend's label).
    pub points: Vec<f64>,
}

/// The paper's caption of Fig. 3 left, the default title of [`LearningCurves`].
pub const LEARNING_CURVES_TITLE: &str = "Learning curves, smoothed as in the paper: S ← 0.99·S + 0.01·return";

/// Learning curves against the baselines' mean returns (horizontal lines): `report`'s Fig. 3 left
/// (one smoothed curve per run) and `plot`'s curve of one run (its returns, their 0.99 EMA and
/// trailing mean).
pub struct LearningCurves {
    /// The caption.
    pub title: String,
    /// The runs.
    pub runs: Vec<RunCurve>,
    /// (label, mean return, colour) of the baselines.
    pub baselines: Vec<(String, f64, RGBColor)>,
}

impl Figure for LearningCurves {
    fn size(&self) -> (u32, u32) {
        (1100, 680)
    }
    fn draw<DB: DrawingBackend>(&self, root: &DrawingArea<DB, Shift>) -> Result<(), String> {
        root.fill(&WHITE).map_err(err)?;
        let n = self.runs.iter().map(|r| r.smoothed.len()).max().unwrap_or(1).max(2) as f64;
        let ys = self.runs.iter().flat_map(|r| r.smoothed.iter().chain(&r.points).copied());
        let ys = ys.chain(self.baselines.iter().map(|b| b.1));
        let (lo, hi) = ys.fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), y| (a.min(y), b.max(y)));
        let (lo, hi) = if lo.is_finite() { (lo.min(0.0), hi * 1.08 + 1.0) } else { (0.0, 1.0) };
        let mut chart = ChartBuilder::on(root)
            .caption(&self.title, (FONT, 26))
            .margin(18)
            .x_label_area_size(60)
            .y_label_area_size(80)
            .build_cartesian_2d(1f64..n, lo..hi)
            .map_err(err)?;
        chart
            .configure_mesh()
            .x_desc("episode")
            .y_desc("return per episode (reward points)")
            .label_style((FONT, 18))
            .axis_desc_style((FONT, 20))
            .light_line_style(RGBColor(235, 235, 235))
            .draw()
            .map_err(err)?;
        for (label, mean, colour) in &self.baselines {
            let c = *colour;
            chart
                .draw_series(DashedLineSeries::new([(1.0, *mean), (n, *mean)], 10, 6, c.stroke_width(2)))
                .map_err(err)?
                .label(format!("{label} (mean {mean:.1})"))
                .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 28, y)], c.stroke_width(2)));
        }
        for r in self.runs.iter().filter(|r| !r.points.is_empty()) {
            let c = lighten(r.colour, 0.6);
            chart
                .draw_series(r.points.iter().enumerate().map(|(i, y)| Circle::new((i as f64 + 1.0, *y), 2, c.filled())))
                .map_err(err)?
                .label(if r.smoothed.is_empty() { r.label.clone() } else { format!("{}: returns", r.label) })
                .legend(move |(x, y)| Circle::new((x + 14, y), 3, c.filled()));
        }
        for r in self.runs.iter().filter(|r| !r.smoothed.is_empty()) {
            let c = r.colour;
            chart
                .draw_series(LineSeries::new(
                    r.smoothed.iter().enumerate().map(|(i, y)| (i as f64 + 1.0, *y)),
                    c.stroke_width(3),
                ))
                .map_err(err)?
                .label(r.label.clone())
                .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 28, y)], c.stroke_width(3)));
        }
        legend_box(&mut chart, SeriesLabelPosition::LowerRight, 18)
    }
}

/// Fig. 3 right: per step, each policy's mean cumulative reward with its shaded 95 % CI and dashed
/// best and worst trials.
pub struct PerStep<'a> {
    /// (policy name, its summary); `rl` blue, `greedy` green, `random` grey and lighter.
    pub policies: Vec<(&'a str, &'a PolicySummary)>,
    /// Trials behind each line.
    pub trials: u64,
}

/// The colour of a policy in every figure: `rl` blue, the oracles green and their tie-rule
/// variants orange and purple, anything else (random) grey.
pub fn policy_colour(name: &str) -> RGBColor {
    match name {
        "rl" => RL,
        "greedy" => GREEDY,
        "greedy_authors" => RGBColor(200, 120, 20),
        "greedy_first" => RGBColor(150, 90, 170),
        _ => RANDOM,
    }
}

impl Figure for PerStep<'_> {
    fn size(&self) -> (u32, u32) {
        (1100, 680)
    }
    fn draw<DB: DrawingBackend>(&self, root: &DrawingArea<DB, Shift>) -> Result<(), String> {
        root.fill(&WHITE).map_err(err)?;
        let steps = self.policies.iter().map(|(_, s)| s.per_step_mean.len()).max().unwrap_or(1).max(2) as f64;
        let hi = self.policies.iter().flat_map(|(_, s)| s.per_step_best.iter().copied()).fold(1.0f64, f64::max) * 1.05;
        let mut chart = ChartBuilder::on(root)
            .caption(format!("Cumulative reward per step, {} paired trials", self.trials), (FONT, 26))
            .margin(18)
            .x_label_area_size(60)
            .y_label_area_size(80)
            .build_cartesian_2d(1f64..steps, 0f64..hi)
            .map_err(err)?;
        chart
            .configure_mesh()
            .x_desc("step")
            .y_desc("cumulative reward (reward points)")
            .label_style((FONT, 18))
            .axis_desc_style((FONT, 20))
            .light_line_style(RGBColor(235, 235, 235))
            .draw()
            .map_err(err)?;
        // Draw the baselines first so that rl stays on top; random is lighter.
        let mut order = self.policies.clone();
        order.sort_by_key(|(n, _)| match *n {
            "random" => 0,
            "greedy" | "greedy_authors" | "greedy_first" => 1,
            _ => 2,
        });
        for (name, s) in order {
            let base = policy_colour(name);
            let c = if name == "random" { lighten(base, 0.35) } else { base };
            let xs = |v: &[f64]| v.iter().enumerate().map(|(i, y)| (i as f64 + 1.0, *y)).collect::<Vec<_>>();
            let mut band = xs(&s.per_step_ci95_high);
            band.extend(xs(&s.per_step_ci95_low).into_iter().rev());
            let alpha = if name == "random" { 0.15 } else { 0.25 };
            chart.draw_series(std::iter::once(Polygon::new(band, c.mix(alpha).filled()))).map_err(err)?;
            for v in [&s.per_step_best, &s.per_step_worst] {
                chart.draw_series(DashedLineSeries::new(xs(v), 8, 6, c.stroke_width(1))).map_err(err)?;
            }
            chart
                .draw_series(LineSeries::new(xs(&s.per_step_mean), c.stroke_width(3)))
                .map_err(err)?
                .label(format!(
                    "{name}: mean {:.1} (95% CI {:.1}–{:.1}); dashed: best/worst",
                    s.mean_return, s.ci95_low, s.ci95_high
                ))
                .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 28, y)], c.stroke_width(3)));
        }
        legend_box(&mut chart, SeriesLabelPosition::UpperLeft, 18)
    }
}

/// A run's validation curve (`actor curve`): plain greedy's mean return per checkpoint with its
/// 95 % CI as a shaded band, against the oracle's mean on the same trials (dashed, its CI shaded).
pub struct ValidationCurve<'a> {
    /// The curve.
    pub curve: &'a crate::curve::Curve,
}

impl Figure for ValidationCurve<'_> {
    fn size(&self) -> (u32, u32) {
        (1100, 680)
    }
    fn draw<DB: DrawingBackend>(&self, root: &DrawingArea<DB, Shift>) -> Result<(), String> {
        root.fill(&WHITE).map_err(err)?;
        let c = self.curve;
        let xs: Vec<f64> = c.points.iter().map(|p| p.updates as f64).collect();
        let (x0, x1) = match (xs.first(), xs.last()) {
            (Some(&a), Some(&b)) if b > a => (a, b),
            (Some(&a), _) => (a - 1.0, a + 1.0),
            _ => (0.0, 1.0),
        };
        let pad = (x1 - x0) * 0.03;
        let (x0, x1) = (x0 - pad, x1 + pad);
        let hi = c.points.iter().map(|p| p.ci95_high).chain([c.oracle.ci95_high]).fold(1.0f64, f64::max) * 1.08;
        let mut chart = ChartBuilder::on(root)
            .caption(
                format!("Validation curve: plain greedy on {} paired trials (seed {})", c.trials, c.seed),
                (FONT, 26),
            )
            .margin(18)
            .x_label_area_size(60)
            .y_label_area_size(80)
            .build_cartesian_2d(x0..x1, 0f64..hi)
            .map_err(err)?;
        chart
            .configure_mesh()
            .x_desc("learner updates")
            .y_desc("true-label return per trial (reward points)")
            .x_label_formatter(&|x| format!("{x:.0}"))
            .y_label_formatter(&|y| format!("{y:.0}"))
            .label_style((FONT, 18))
            .axis_desc_style((FONT, 20))
            .light_line_style(RGBColor(235, 235, 235))
            .draw()
            .map_err(err)?;
        let o = &c.oracle;
        chart
            .draw_series(std::iter::once(Polygon::new(
                vec![(x0, o.ci95_low), (x1, o.ci95_low), (x1, o.ci95_high), (x0, o.ci95_high)],
                GREEDY.mix(0.15).filled(),
            )))
            .map_err(err)?;
        chart
            .draw_series(DashedLineSeries::new(
                [(x0, o.mean_return), (x1, o.mean_return)],
                10,
                6,
                GREEDY.stroke_width(2),
            ))
            .map_err(err)?
            .label(format!("greedy oracle: {:.1} (95% CI {:.1}–{:.1})", o.mean_return, o.ci95_low, o.ci95_high))
            .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 28, y)], GREEDY.stroke_width(2)));
        let colour = network_colour(&c.network);
        let mut band: Vec<(f64, f64)> = c.points.iter().map(|p| (p.updates as f64, p.ci95_high)).collect();
        band.extend(c.points.iter().rev().map(|p| (p.updates as f64, p.ci95_low)));
        chart.draw_series(std::iter::once(Polygon::new(band, colour.mix(0.2).filled()))).map_err(err)?;
        let line: Vec<(f64, f64)> = c.points.iter().map(|p| (p.updates as f64, p.mean_return)).collect();
        let last = c.points.last();
        chart
            .draw_series(LineSeries::new(line.clone(), colour.stroke_width(3)))
            .map_err(err)?
            .label(match last {
                Some(p) => format!(
                    "{} plain greedy: {:.1} at {} updates (95% CI {:.1}–{:.1})",
                    c.network, p.mean_return, p.updates, p.ci95_low, p.ci95_high
                ),
                None => format!("{} plain greedy", c.network),
            })
            .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 28, y)], colour.stroke_width(3)));
        chart.draw_series(line.iter().map(|&p| Circle::new(p, 4, colour.filled()))).map_err(err)?;
        legend_box(&mut chart, SeriesLabelPosition::LowerRight, 18)
    }
}

/// Draws a scene top-down on `chart`: walls, targets' footprints.
fn draw_scene<DB: DrawingBackend>(chart: &mut SceneChart<'_, DB>, env: &Env) -> Result<(), String> {
    let scene = env.scene();
    for w in &scene.statics.scenario.walls {
        chart
            .draw_series(std::iter::once(Rectangle::new(
                [(w.from[0], w.from[1]), (w.to[0], w.to[1])],
                RGBColor(70, 70, 80).filled(),
            )))
            .map_err(err)?;
    }
    for t in &scene.targets {
        let [cx, cy] = t.centre();
        let r = t.width / 2.0;
        chart
            .draw_series(std::iter::once(Rectangle::new(
                [(cx - r, cy - r), (cx + r, cy + r)],
                RGBColor(255, 225, 190).filled(),
            )))
            .map_err(err)?;
        chart
            .draw_series(std::iter::once(Rectangle::new(
                [(cx - r, cy - r), (cx + r, cy + r)],
                RGBColor(200, 120, 60).stroke_width(1),
            )))
            .map_err(err)?;
    }
    Ok(())
}

fn scene_chart<'a, DB: DrawingBackend>(
    area: &'a DrawingArea<DB, Shift>,
    env: &Env,
    caption: &str,
) -> Result<SceneChart<'a, DB>, String> {
    let [sx, sy] = env.scene().size();
    let mut chart = ChartBuilder::on(area)
        .caption(caption, (FONT, 22))
        .margin(10)
        .x_label_area_size(45)
        .y_label_area_size(50)
        .build_cartesian_2d(0f32..sx as f32, 0f32..sy as f32)
        .map_err(err)?;
    chart
        .configure_mesh()
        .x_desc("x (cells)")
        .y_desc("y (cells)")
        .label_style((FONT, 15))
        .axis_desc_style((FONT, 16))
        .light_line_style(RGBColor(240, 240, 240))
        .draw()
        .map_err(err)?;
    draw_scene(&mut chart, env)?;
    Ok(chart)
}

type SceneChart<'a, DB> =
    ChartContext<'a, DB, Cartesian2d<plotters::coord::types::RangedCoordf32, plotters::coord::types::RangedCoordf32>>;

/// A legend of coloured dots in the upper right of a scene panel.
fn point_legend<'a, DB: DrawingBackend + 'a>(
    chart: &mut SceneChart<'a, DB>,
    items: &[(&str, RGBColor)],
) -> Result<(), String> {
    for &(label, c) in items {
        chart
            .draw_series(std::iter::empty::<Circle<(f32, f32), i32>>())
            .map_err(err)?
            .label(label)
            .legend(move |(x, y)| Circle::new((x + 8, y), 5, c.filled()));
    }
    legend_box(chart, SeriesLabelPosition::UpperRight, 14)
}

/// Draws the legend of `chart`'s labelled series in a framed box at `position`.
fn legend_box<'a, DB: DrawingBackend + 'a, CT: plotters::coord::CoordTranslate>(
    chart: &mut ChartContext<'a, DB, CT>,
    position: SeriesLabelPosition,
    size: u32,
) -> Result<(), String> {
    chart
        .configure_series_labels()
        .position(position)
        .label_font((FONT, size))
        .background_style(WHITE.mix(0.85))
        .border_style(BLACK)
        .draw()
        .map_err(err)
}

/// Fig. 4: the trained agent's trajectory at four moments of one episode: the cloud so far
/// coloured by label, the targets, the walls, the path so far and the sensor's field of view.
pub struct Trajectory {
    /// (caption, the environment at that moment).
    pub moments: Vec<(String, Env)>,
    /// Horizontal field of view (degrees) and range (cells) of the sensor.
    pub fov_deg: f32,
    /// Sensor range in cells.
    pub range: f32,
}

impl Figure for Trajectory {
    fn size(&self) -> (u32, u32) {
        (1200, 1200)
    }
    fn draw<DB: DrawingBackend>(&self, root: &DrawingArea<DB, Shift>) -> Result<(), String> {
        root.fill(&WHITE).map_err(err)?;
        let panels = root.split_evenly((2, 2));
        for (i, ((caption, env), area)) in self.moments.iter().zip(panels.iter()).enumerate() {
            let mut chart = scene_chart(area, env, caption)?;
            // Field of view: a wedge of the sensor's range around the viewing direction.
            let pose = env.pose();
            let (cx, cy) = (pose.cell[0] as f32 + 0.5, pose.cell[1] as f32 + 0.5);
            let yaw = pose.yaw as f32 * std::f32::consts::FRAC_PI_2;
            let half = self.fov_deg.to_radians() / 2.0;
            let mut wedge = vec![(cx, cy)];
            for k in 0..=16 {
                let a = yaw - half + 2.0 * half * k as f32 / 16.0;
                wedge.push((cx + self.range * a.cos(), cy + self.range * a.sin()));
            }
            chart
                .draw_series(std::iter::once(Polygon::new(wedge, RGBColor(255, 210, 0).mix(0.25).filled())))
                .map_err(err)?;
            let cloud = env.cloud();
            let pts: Vec<((f32, f32), bool)> =
                cloud.points().iter().zip(cloud.labels()).map(|(p, &l)| ((p[0], p[1]), l == LABEL_TARGET)).collect();
            chart
                .draw_series(
                    pts.iter().filter(|(_, t)| !t).map(|(p, _)| Circle::new(*p, 2, RGBColor(150, 150, 150).filled())),
                )
                .map_err(err)?;
            chart
                .draw_series(
                    pts.iter().filter(|(_, t)| *t).map(|(p, _)| Circle::new(*p, 3, RGBColor(225, 30, 30).filled())),
                )
                .map_err(err)?;
            let path: Vec<(f32, f32)> =
                env.trajectory().iter().map(|q| (q.cell[0] as f32 + 0.5, q.cell[1] as f32 + 0.5)).collect();
            chart.draw_series(std::iter::once(PathElement::new(path.clone(), BLACK.stroke_width(2)))).map_err(err)?;
            if let Some(first) = path.first() {
                chart
                    .draw_series(std::iter::once(Circle::new(*first, 7, RGBColor(0, 160, 0).filled())))
                    .map_err(err)?;
            }
            chart.draw_series(std::iter::once(Circle::new((cx, cy), 7, BLUE.filled()))).map_err(err)?;
            if i == 0 {
                let legend = [
                    ("target points", RGBColor(225, 30, 30)),
                    ("background points", RGBColor(150, 150, 150)),
                    ("start", RGBColor(0, 160, 0)),
                    ("agent now", BLUE),
                    ("field of view", RGBColor(255, 210, 0)),
                ];
                point_legend(&mut chart, &legend)?;
            }
        }
        Ok(())
    }
}

/// One panel of Fig. 5: the points a rule kept at one stage, in world coordinates, each marked
/// whether it lies on a target.
#[derive(Debug, Clone)]
pub struct Representatives {
    /// Panel caption.
    pub caption: String,
    /// Kept points: (x, y, on a target).
    pub kept: Vec<(f32, f32, bool)>,
}

/// Fig. 5: the representative points of each encoder stage, FPS against CSS, on the same cloud.
pub struct Sampling {
    /// The environment whose cloud was sampled.
    pub env: Env,
    /// The network's input points (world x, y).
    pub input: Vec<(f32, f32)>,
    /// Panels, row-major: FPS stage 1, FPS stage 2, CSS stage 1, CSS stage 2.
    pub panels: Vec<Representatives>,
}

impl Figure for Sampling {
    fn size(&self) -> (u32, u32) {
        (1200, 1200)
    }
    fn draw<DB: DrawingBackend>(&self, root: &DrawingArea<DB, Shift>) -> Result<(), String> {
        root.fill(&WHITE).map_err(err)?;
        let cols = self.panels.len().div_ceil(2).max(1);
        let panels = root.split_evenly((2, cols));
        for (i, (p, area)) in self.panels.iter().zip(panels.iter()).enumerate() {
            let mut chart = scene_chart(area, &self.env, &p.caption)?;
            chart
                .draw_series(self.input.iter().map(|q| Circle::new(*q, 2, RGBColor(185, 185, 185).filled())))
                .map_err(err)?;
            chart
                .draw_series(
                    p.kept.iter().filter(|k| !k.2).map(|k| Circle::new((k.0, k.1), 5, RGBColor(40, 90, 200).filled())),
                )
                .map_err(err)?;
            chart
                .draw_series(
                    p.kept.iter().filter(|k| k.2).map(|k| Circle::new((k.0, k.1), 6, RGBColor(0, 170, 60).filled())),
                )
                .map_err(err)?;
            if i == 0 {
                let legend = [
                    ("kept, on a target", RGBColor(0, 170, 60)),
                    ("kept, background", RGBColor(40, 90, 200)),
                    ("network input", RGBColor(185, 185, 185)),
                ];
                point_legend(&mut chart, &legend)?;
            }
        }
        Ok(())
    }
}
