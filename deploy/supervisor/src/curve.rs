//! Learning curves of a run: the mean return per episode from `metrics/episodes.csv`, smoothed as
//! in the paper's Fig. 3 (`C̄_{τ+1} = 0.99·C̄_τ + 0.01·C_τ`) and as a trailing 100-episode mean,
//! drawn against the random and greedy baselines as an SVG. Text is laid out with the repository's
//! embedded DejaVu Sans (`assets/`), as in `report`'s figures.

use std::path::Path;

use plotters::prelude::*;

/// One episode of a run.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Episode {
    /// Run-wide episode number: the row's position among the valid rows, i.e. the order the
    /// episodes finished in (actors append their rows when an episode ends).
    pub episode: u64,
    /// Return.
    pub ret: f64,
}

/// Reads `episodes.csv` (columns `episode` and `return`), numbering episodes by row order. The
/// `episode` column (the actors' run-wide count when the row was written) must parse, but its
/// value is not used: two actors finishing at once can write the same count.
pub fn read_episodes(path: &Path) -> std::io::Result<Vec<Episode>> {
    let text = std::fs::read_to_string(path)?;
    let mut lines = text.lines();
    let header: Vec<&str> = lines.next().unwrap_or_default().split(',').collect();
    let col = |name: &str| {
        header.iter().position(|c| *c == name).ok_or_else(|| {
            std::io::Error::new(std::io::ErrorKind::InvalidData, format!("{}: no column {name}", path.display()))
        })
    };
    let (ie, ir) = (col("episode")?, col("return")?);
    let rows = lines.filter_map(|l| {
        let c: Vec<&str> = l.split(',').collect();
        c.get(ie)?.parse::<u64>().ok()?;
        c.get(ir)?.parse::<f64>().ok()
    });
    Ok(rows.enumerate().map(|(i, ret)| Episode { episode: i as u64, ret }).collect())
}

/// The paper's exponential smoothing with factor `alpha` (0.99), started at the first return.
pub fn ema(returns: &[f64], alpha: f64) -> Vec<f64> {
    common::stats::smooth(returns, alpha)
}

/// Trailing mean over `window` episodes.
pub fn trailing_mean(returns: &[f64], window: usize) -> Vec<f64> {
    let mut out = Vec::with_capacity(returns.len());
    let mut sum = 0.0;
    for (i, &r) in returns.iter().enumerate() {
        sum += r;
        if i >= window {
            sum -= returns[i - window];
        }
        out.push(sum / (i + 1).min(window) as f64);
    }
    out
}

/// A horizontal reference line.
#[derive(Debug, Clone)]
pub struct Baseline {
    /// Legend label.
    pub label: String,
    /// Mean return.
    pub mean: f64,
}

/// Draws the learning curve with `baselines` into `out` (SVG).
pub fn plot(episodes: &[Episode], baselines: &[Baseline], title: &str, out: &Path) -> Result<(), String> {
    static ONCE: std::sync::Once = std::sync::Once::new();
    ONCE.call_once(|| {
        static FONT: &[u8] = include_bytes!("../../../assets/DejaVuSans.ttf");
        let _ = plotters::style::register_font("sans-serif", plotters::style::FontStyle::Normal, FONT);
    });
    let returns: Vec<f64> = episodes.iter().map(|e| e.ret).collect();
    let smooth = ema(&returns, 0.99);
    let window = trailing_mean(&returns, 100);
    let xmax = episodes.last().map(|e| e.episode as f64).unwrap_or(1.0).max(1.0);
    let ymax = returns.iter().chain(baselines.iter().map(|b| &b.mean)).fold(1.0f64, |a, &b| a.max(b)) * 1.05;
    let root = SVGBackend::new(out, (900, 540)).into_drawing_area();
    let e = |e: &dyn std::fmt::Display| e.to_string();
    root.fill(&WHITE).map_err(|x| e(&x))?;
    let mut chart = ChartBuilder::on(&root)
        .caption(title, ("sans-serif", 20))
        .margin(12)
        .x_label_area_size(40)
        .y_label_area_size(60)
        .build_cartesian_2d(0f64..xmax, 0f64..ymax)
        .map_err(|x| e(&x))?;
    chart.configure_mesh().x_desc("episode").y_desc("return").draw().map_err(|x| e(&x))?;
    chart
        .draw_series(
            episodes.iter().map(|p| Circle::new((p.episode as f64, p.ret), 1, RGBColor(150, 170, 220).filled())),
        )
        .map_err(|x| e(&x))?
        .label("return per episode")
        .legend(|(x, y)| Circle::new((x + 10, y), 2, RGBColor(150, 170, 220).filled()));
    chart
        .draw_series(LineSeries::new(
            episodes.iter().zip(&window).map(|(p, &m)| (p.episode as f64, m)),
            BLUE.stroke_width(2),
        ))
        .map_err(|x| e(&x))?
        .label("mean of last 100")
        .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], BLUE.stroke_width(2)));
    chart
        .draw_series(LineSeries::new(
            episodes.iter().zip(&smooth).map(|(p, &m)| (p.episode as f64, m)),
            RGBColor(0, 0, 110).stroke_width(1),
        ))
        .map_err(|x| e(&x))?
        .label("EMA 0.99 (paper Fig. 3)")
        .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], RGBColor(0, 0, 110)));
    let colors = [RED, GREEN, MAGENTA, CYAN];
    for (i, b) in baselines.iter().enumerate() {
        let c = colors[i % colors.len()];
        chart
            .draw_series(LineSeries::new(vec![(0.0, b.mean), (xmax, b.mean)], c.stroke_width(2)))
            .map_err(|x| e(&x))?
            .label(format!("{} ({:.1})", b.label, b.mean))
            .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], c.stroke_width(2)));
    }
    chart
        .configure_series_labels()
        .background_style(WHITE.mix(0.8))
        .border_style(BLACK)
        .position(SeriesLabelPosition::LowerRight)
        .draw()
        .map_err(|x| e(&x))?;
    root.present().map_err(|x| e(&x))?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn smoothing_and_plot() {
        let r = [10.0, 20.0, 30.0];
        let s = ema(&r, 0.5);
        assert_eq!(s, vec![10.0, 15.0, 22.5]);
        assert_eq!(trailing_mean(&r, 2), vec![10.0, 15.0, 25.0]);
        let d = tempfile::tempdir().unwrap();
        let csv = d.path().join("e.csv");
        std::fs::write(&csv, "episode,actor,return\n1,0,5\n0,1,3\nbad\n").unwrap();
        let eps = read_episodes(&csv).unwrap();
        assert_eq!(
            eps,
            vec![Episode { episode: 0, ret: 5.0 }, Episode { episode: 1, ret: 3.0 }],
            "row order, bad rows skipped"
        );
        let out = d.path().join("c.svg");
        plot(&eps, &[Baseline { label: "greedy".into(), mean: 4.0 }], "t", &out).unwrap();
        let svg = std::fs::read_to_string(&out).unwrap();
        assert!(svg.contains("<svg") && svg.contains("greedy (4.0)") && svg.contains("episode"));
    }
}
