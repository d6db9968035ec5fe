//! The top view of an episode (feature `draw`): walls, targets, the cloud coloured by height and
//! the trajectory, drawn with plotters as a PNG file ([`save_png`]) or an RGB frame
//! ([`render_rgb`], the Python environment's `render()`). The run's own processes (the rollout
//! actor) build `sim` without it.

use common::error::IoAt;
use std::path::{Path, PathBuf};

use common::cloud::LABEL_TARGET;
use plotters::prelude::*;

use crate::env::Env;
use crate::scenario::TargetShape;
use crate::simulate::OutputError;

/// A colour for a height in [0, top]: blue (low) through green to red (high).
fn height_colour(z: f32, top: f32) -> RGBColor {
    let t = (z / top).clamp(0.0, 1.0) as f64;
    let hue = (1.0 - t) * 0.66;
    let c = HSLColor(hue, 0.9, 0.45).to_rgba();
    RGBColor(c.0, c.1, c.2)
}

/// Draws a top-down picture of `env`'s scene, its trajectory and its cloud coloured by height
/// (blue low → red high); target points are drawn larger. No text (no font backend).
pub fn save_png(env: &Env, dir: &Path, episode: u64) -> Result<PathBuf, OutputError> {
    std::fs::create_dir_all(dir).at(dir)?;
    let path = dir.join(format!("episode-{episode:04}.png"));
    // The temporary file keeps the extension last: plotters picks the image format from it.
    common::run::write_atomic_with(
        &path,
        |tmp| draw_png(env, tmp).map_err(|message| OutputError::Draw { path: path.clone(), message }),
        common::error::at(&path),
    )?;
    Ok(path)
}

/// Pixels per cell of the top view (PNG and [`render_rgb`]).
const PX: f32 = 48.0;

/// The top view's size in pixels for `env`'s scene.
fn top_view_size(env: &Env) -> (u32, u32) {
    let [sx, sy] = env.scene().size();
    ((sx as f32 * PX) as u32, (sy as f32 * PX) as u32)
}

fn draw_png(env: &Env, path: &Path) -> Result<(), String> {
    draw_top_view(env, BitMapBackend::new(path, top_view_size(env)).into_drawing_area())
}

/// The top view of `env` (what [`save_png`] writes) as an RGB image: its width, its height and
/// `width · height · 3` bytes, row by row from the top.
pub fn render_rgb(env: &Env) -> Result<(u32, u32, Vec<u8>), String> {
    let (w, h) = top_view_size(env);
    let mut buf = vec![0u8; (w * h * 3) as usize];
    draw_top_view(env, BitMapBackend::with_buffer(&mut buf, (w, h)).into_drawing_area())?;
    Ok((w, h, buf))
}

/// Draws the top view of `env` (walls, targets, the cloud coloured by height, the trajectory)
/// on `root`.
fn draw_top_view<DB: DrawingBackend>(env: &Env, root: DrawingArea<DB, plotters::coord::Shift>) -> Result<(), String> {
    let scene = env.scene();
    let [sx, sy] = scene.size();
    let h = top_view_size(env).1;
    // World (x, y) → pixel, y up.
    let px = |x: f32, y: f32| -> (i32, i32) { ((x * PX) as i32, (h as f32 - y * PX) as i32) };
    let e = |e: DrawingAreaErrorKind<DB::ErrorType>| e.to_string();
    root.fill(&RGBColor(250, 250, 250)).map_err(e)?;
    // Cell grid.
    for i in 0..=sx {
        root.draw(&PathElement::new(vec![px(i as f32, 0.0), px(i as f32, sy as f32)], RGBColor(225, 225, 225)))
            .map_err(e)?;
    }
    for j in 0..=sy {
        root.draw(&PathElement::new(vec![px(0.0, j as f32), px(sx as f32, j as f32)], RGBColor(225, 225, 225)))
            .map_err(e)?;
    }
    for wall in &scene.statics.scenario.walls {
        root.draw(&Rectangle::new(
            [px(wall.from[0], wall.to[1]), px(wall.to[0], wall.from[1])],
            RGBColor(70, 70, 80).filled(),
        ))
        .map_err(e)?;
    }
    // Targets: footprint and edges to the apex.
    for t in &scene.targets {
        let [cx, cy] = t.centre();
        let r = t.width / 2.0;
        match t.shape {
            TargetShape::Pyramid => {
                let c = [(cx - r, cy - r), (cx + r, cy - r), (cx + r, cy + r), (cx - r, cy + r)];
                root.draw(&Polygon::new(
                    c.iter().map(|&(x, y)| px(x, y)).collect::<Vec<_>>(),
                    RGBColor(255, 220, 180).filled(),
                ))
                .map_err(e)?;
                for &(x, y) in &c {
                    root.draw(&PathElement::new(vec![px(x, y), px(cx, cy)], RGBColor(200, 120, 60))).map_err(e)?;
                }
            }
            TargetShape::Cylinder => {
                root.draw(&Circle::new(px(cx, cy), (r * PX) as i32, RGBColor(255, 220, 180).filled())).map_err(e)?;
            }
        }
    }
    // Cloud, low points first so high ones stay visible; targets larger.
    let cloud = env.cloud();
    let top = scene.statics.scenario.walls.iter().map(|w| w.height).fold(2.0f32, f32::max);
    let mut order: Vec<usize> = (0..cloud.len()).collect();
    order.sort_by(|&a, &b| cloud.points()[a][2].total_cmp(&cloud.points()[b][2]));
    for i in order {
        let p = cloud.points()[i];
        let size = if cloud.labels()[i] == LABEL_TARGET { 4 } else { 3 };
        root.draw(&Circle::new(px(p[0], p[1]), size, height_colour(p[2], top).filled())).map_err(e)?;
    }
    // Trajectory: a polyline through cell centres, start (green) and end (red) marked, yaw ticks.
    // Moves are axis-aligned, so each segment is a thin filled rectangle (plotters' wide strokes
    // render unevenly).
    const HALF: f32 = 0.04;
    for w in env.trajectory().windows(2) {
        let (a, b) = (w[0].cell, w[1].cell);
        let (x0, x1) = (a[0].min(b[0]) as f32 + 0.5 - HALF, a[0].max(b[0]) as f32 + 0.5 + HALF);
        let (y0, y1) = (a[1].min(b[1]) as f32 + 0.5 - HALF, a[1].max(b[1]) as f32 + 0.5 + HALF);
        root.draw(&Rectangle::new([px(x0, y1), px(x1, y0)], BLACK.filled())).map_err(e)?;
    }
    if let (Some(first), Some(last)) = (env.trajectory().first(), env.trajectory().last()) {
        for (q, colour) in [(first, RGBColor(0, 170, 0)), (last, RGBColor(220, 0, 0))] {
            let (x, y) = (q.cell[0] as f32 + 0.5, q.cell[1] as f32 + 0.5);
            let (dx, dy) = [(1.0, 0.0), (0.0, 1.0), (-1.0, 0.0), (0.0, -1.0)][q.yaw as usize];
            root.draw(&Circle::new(px(x, y), 9, colour.filled())).map_err(e)?;
            root.draw(&PathElement::new(
                vec![px(x, y), px(x + 0.45 * dx, y + 0.45 * dy)],
                ShapeStyle::from(&colour).stroke_width(4),
            ))
            .map_err(e)?;
        }
    }
    root.present().map_err(e)?;
    Ok(())
}
