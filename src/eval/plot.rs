//! PNG plots of evaluation episodes: position error over time (mean ± std band per
//! policy, over the episodes still flying at each time) and x–y / x–z views of the
//! paths with the target (×), the starts (•), the obstacle (circle, its section
//! through the centre) and where episodes collided (red ✕) or crashed (▲); the paper's
//! validation figure ([`plot_validation`]) and the bundling test ([`plot_bundles`]). Text uses a font embedded in the binary (no system fonts needed).

use std::path::Path;
use std::sync::OnceLock;

use anyhow::anyhow;
use plotters::prelude::*;
use plotters::style::FontStyle;

use super::{EpisodeTrace, mean_std};
use crate::io::atomic_with;

const FONT: &str = "sans-serif";
const PALETTE: [RGBColor; 6] = [
    RGBColor(31, 119, 180),
    RGBColor(214, 39, 40),
    RGBColor(44, 160, 44),
    RGBColor(148, 103, 189),
    RGBColor(255, 127, 14),
    RGBColor(140, 86, 75),
];

fn ensure_font() -> anyhow::Result<()> {
    static DONE: OnceLock<bool> = OnceLock::new();
    let ok = *DONE.get_or_init(|| {
        plotters::style::register_font(FONT, FontStyle::Normal, epaint_default_fonts::UBUNTU_LIGHT).is_ok()
    });
    if ok { Ok(()) } else { Err(anyhow!("the embedded plot font failed to load")) }
}

/// One policy's episodes, drawn in one colour.
pub struct PolicyTraces<'a> {
    /// Legend label.
    pub label: &'a str,
    /// Its episodes.
    pub traces: &'a [EpisodeTrace],
}

fn err<E: std::fmt::Debug>(e: E) -> anyhow::Error {
    anyhow!("plotting failed: {e:?}")
}

/// Draws the error-over-time panel and the two path views into `path` (PNG, written
/// atomically). `dt_s` converts steps to seconds.
pub fn plot_episodes(path: &Path, title: &str, policies: &[PolicyTraces], dt_s: f64) -> anyhow::Result<()> {
    ensure_font()?;
    atomic_with(path, |tmp| draw(tmp, title, policies, dt_s))
}

fn draw(path: &Path, title: &str, policies: &[PolicyTraces], dt_s: f64) -> anyhow::Result<()> {
    let root = BitMapBackend::new(path, (1400, 1050)).into_drawing_area();
    root.fill(&WHITE).map_err(err)?;
    let root = root.titled(title, (FONT, 26)).map_err(err)?;
    let (top, bottom) = root.split_vertically(470);
    let (left, right) = bottom.split_horizontally(700);

    let (steps, t_max) = time_axis(policies, dt_s);
    let bands: Vec<_> = policies.iter().map(|p| (format!("{} (mean ± std, {} episodes)", p.label, p.traces.len()), error_band(p.traces, steps, dt_s))).collect();
    draw_bands(&top, &bands, "position error [m]", t_max)?;
    draw_view(&left, policies, (0, 1), ("x [m]", "y [m]"))?;
    draw_view(&right, policies, (0, 2), ("x [m]", "z [m]"))?;
    root.present().map_err(err)?;
    Ok(())
}

/// The longest episode's number of recorded states and its duration [s].
fn time_axis(policies: &[PolicyTraces], dt_s: f64) -> (usize, f64) {
    let steps = policies.iter().flat_map(|p| p.traces.iter().map(|t| t.states.len())).max().unwrap_or(1);
    (steps, (steps.max(2) - 1) as f64 * dt_s)
}

/// (t, mean, std) of the position error over the episodes that are still flying at
/// each step.
fn error_band(traces: &[EpisodeTrace], steps: usize, dt_s: f64) -> Vec<(f64, f64, f64)> {
    band(&traces.iter().map(|t| t.position_errors()).collect::<Vec<_>>(), steps, dt_s)
}

/// (t, mean, std) at each step of per-episode series, over the series that reach it.
fn band(series: &[Vec<f64>], steps: usize, dt_s: f64) -> Vec<(f64, f64, f64)> {
    (0..steps)
        .filter_map(|k| {
            let at: Vec<f64> = series.iter().filter_map(|e| e.get(k).copied()).collect();
            (!at.is_empty()).then(|| {
                let (m, s) = mean_std(&at);
                (k as f64 * dt_s, m, s)
            })
        })
        .collect()
}

/// (t, mean, std) points of one band.
type Band = Vec<(f64, f64, f64)>;

/// A chart of mean ± std bands over time, one per policy.
fn draw_bands(area: &Area, bands: &[(String, Band)], y_label: &str, t_max: f64) -> anyhow::Result<()> {
    let y_max = bands.iter().flat_map(|(_, b)| b.iter()).map(|(_, m, s)| m + s).filter(|v| v.is_finite()).fold(1e-3f64, f64::max) * 1.05;
    let mut chart = ChartBuilder::on(area)
        .margin(12)
        .x_label_area_size(40)
        .y_label_area_size(60)
        .build_cartesian_2d(0f64..t_max.max(1e-3), 0f64..y_max)
        .map_err(err)?;
    chart.configure_mesh().x_desc("time [s]").y_desc(y_label).label_style((FONT, 15)).draw().map_err(err)?;
    for (k, (label, band)) in bands.iter().enumerate() {
        let c = PALETTE[k % PALETTE.len()];
        let band: Vec<(f64, f64, f64)> = band.iter().copied().filter(|(_, m, s)| m.is_finite() && s.is_finite()).collect();
        let upper = band.iter().map(|(t, m, s)| (*t, m + s));
        let lower = band.iter().rev().map(|(t, m, s)| (*t, (m - s).max(0.0)));
        chart.draw_series(std::iter::once(Polygon::new(upper.chain(lower).collect::<Vec<_>>(), c.mix(0.15).filled()))).map_err(err)?;
        chart
            .draw_series(LineSeries::new(band.iter().map(|(t, m, _)| (*t, *m)), c.stroke_width(2)))
            .map_err(err)?
            .label(label.clone())
            .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], c.stroke_width(2)));
    }
    chart.configure_series_labels().background_style(WHITE.mix(0.8)).border_style(BLACK).label_font((FONT, 14)).draw().map_err(err)?;
    Ok(())
}

/// The paper's validation figure (Fig. 2) for one scenario and loop, written atomically:
/// position error and attitude error, mean ± std over time, for every policy; below, for
/// each policy, its first `max_paths` paths from above (x–y) and from the side (y–z),
/// with the obstacle's section, collisions marked ✕ (red) and crashes ▲ (black) where the
/// episode ended.
pub fn plot_validation(path: &Path, title: &str, policies: &[PolicyTraces], dt_s: f64, max_paths: usize) -> anyhow::Result<()> {
    ensure_font()?;
    let columns = policies.len().max(1) as u32;
    let width = (400 * columns).max(1200);
    atomic_with(path, |tmp| {
        let root = BitMapBackend::new(tmp, (width, 1300)).into_drawing_area();
        root.fill(&WHITE).map_err(err)?;
        let root = root.titled(title, (FONT, 24)).map_err(err)?;
        let (top, bottom) = root.split_vertically(460);
        let (left, right) = top.split_horizontally(width / 2);
        let (steps, t_max) = time_axis(policies, dt_s);
        let label = |p: &PolicyTraces| format!("{} ({} ep.)", p.label, p.traces.len());
        let pos: Vec<_> = policies.iter().map(|p| (label(p), error_band(p.traces, steps, dt_s))).collect();
        draw_bands(&left, &pos, "position error [m]", t_max)?;
        let att: Vec<_> = policies
            .iter()
            .map(|p| {
                let series: Vec<Vec<f64>> = p.traces.iter().map(|t| t.attitude_errors()).collect();
                (label(p), band(&series, steps, dt_s))
            })
            .collect();
        draw_bands(&right, &att, "attitude error |θ| [rad]", t_max)?;
        let cells = bottom.split_evenly((2, columns as usize));
        for (k, p) in policies.iter().enumerate() {
            let shown = PolicyTraces { label: p.label, traces: &p.traces[..p.traces.len().min(max_paths)] };
            let one = [(k, &shown)];
            let caption = |view: &str| format!("{}: {view}", p.label);
            draw_view_of(&cells[k].titled(&caption("top (x–y)"), (FONT, 16)).map_err(err)?, &one, (0, 1), ("x [m]", "y [m]"))?;
            draw_view_of(&cells[columns as usize + k].titled(&caption("side (y–z)"), (FONT, 16)).map_err(err)?, &one, (1, 2), ("y [m]", "z [m]"))?;
        }
        root.present().map_err(err)?;
        Ok(())
    })
}

/// The bundling test's figure, written atomically: the spread of each policy's rollouts
/// from one start (RMS distance from their mean position, over the rollouts still
/// flying) over time, and the paths from above and from the side.
pub fn plot_bundles(path: &Path, title: &str, policies: &[PolicyTraces], dt_s: f64) -> anyhow::Result<()> {
    ensure_font()?;
    atomic_with(path, |tmp| {
        let root = BitMapBackend::new(tmp, (1400, 1050)).into_drawing_area();
        root.fill(&WHITE).map_err(err)?;
        let root = root.titled(title, (FONT, 24)).map_err(err)?;
        let (top, bottom) = root.split_vertically(470);
        let (left, right) = bottom.split_horizontally(700);
        let (_, t_max) = time_axis(policies, dt_s);
        let spreads: Vec<_> = policies
            .iter()
            .map(|p| {
                let s = super::bundle_spread(p.traces);
                (format!("{} ({} rollouts)", p.label, p.traces.len()), s.iter().enumerate().map(|(k, v)| (k as f64 * dt_s, *v, 0.0)).collect::<Vec<_>>())
            })
            .collect();
        draw_bands(&top, &spreads, "spread of the bundle [m]", t_max)?;
        let all: Vec<(usize, &PolicyTraces)> = policies.iter().enumerate().collect();
        draw_view_of(&left, &all, (0, 1), ("x [m]", "y [m]"))?;
        draw_view_of(&right, &all, (1, 2), ("y [m]", "z [m]"))?;
        root.present().map_err(err)?;
        Ok(())
    })
}

type Area<'a> = DrawingArea<BitMapBackend<'a>, plotters::coord::Shift>;

fn draw_view(area: &Area, policies: &[PolicyTraces], axes: (usize, usize), labels: (&str, &str)) -> anyhow::Result<()> {
    let all: Vec<(usize, &PolicyTraces)> = policies.iter().enumerate().collect();
    draw_view_of(area, &all, axes, labels)
}

/// Paths of `policies` (each with its palette index) projected on axes (a, b), with
/// starts, targets, the obstacle's section and the end of collided (red ✕) and crashed
/// (black ▲) episodes.
fn draw_view_of(area: &Area, policies: &[(usize, &PolicyTraces)], (a, b): (usize, usize), labels: (&str, &str)) -> anyhow::Result<()> {
    // Range: the data plus targets and obstacles, padded, with equal spans on both axes.
    let mut lo = [f64::INFINITY; 2];
    let mut hi = [f64::NEG_INFINITY; 2];
    let mut include = |u: f64, v: f64| {
        for (i, w) in [u, v].into_iter().enumerate() {
            if w.is_finite() {
                lo[i] = lo[i].min(w);
                hi[i] = hi[i].max(w);
            }
        }
    };
    for (_, p) in policies {
        for t in p.traces {
            for x in &t.states {
                include(x.p[a], x.p[b]);
            }
            include(t.target.p[a], t.target.p[b]);
            if let Some(s) = &t.obstacle {
                include(s.centre[a] - s.radius_m, s.centre[b] - s.radius_m);
                include(s.centre[a] + s.radius_m, s.centre[b] + s.radius_m);
            }
        }
    }
    if !lo[0].is_finite() {
        lo = [-1.0, -1.0];
        hi = [1.0, 1.0];
    }
    let span = (hi[0] - lo[0]).max(hi[1] - lo[1]).max(0.2) * 1.1;
    let centre = [(lo[0] + hi[0]) / 2.0, (lo[1] + hi[1]) / 2.0];
    let range = |i: usize| (centre[i] - span / 2.0)..(centre[i] + span / 2.0);
    let mut chart = ChartBuilder::on(area)
        .margin(12)
        .x_label_area_size(40)
        .y_label_area_size(55)
        .build_cartesian_2d(range(0), range(1))
        .map_err(err)?;
    chart.configure_mesh().x_desc(labels.0).y_desc(labels.1).label_style((FONT, 15)).draw().map_err(err)?;

    let mut obstacles_drawn = Vec::new();
    let mut ends: Vec<((f64, f64), bool)> = Vec::new();
    for (k, p) in policies {
        let c = PALETTE[*k % PALETTE.len()];
        for t in p.traces {
            if let (Some(term), Some(x)) = (t.termination, t.states.last()) {
                ends.push(((x.p[a], x.p[b]), term == crate::env::Termination::Collision));
            }
            chart
                .draw_series(LineSeries::new(t.states.iter().map(|x| (x.p[a], x.p[b])), c.mix(0.7).stroke_width(1)))
                .map_err(err)?;
            let s0 = &t.states[0];
            chart.draw_series(std::iter::once(Circle::new((s0.p[a], s0.p[b]), 3, c.filled()))).map_err(err)?;
            chart
                .draw_series(std::iter::once(Cross::new((t.target.p[a], t.target.p[b]), 7, BLACK.stroke_width(2))))
                .map_err(err)?;
            if let Some(s) = t.obstacle {
                let key = (s.centre[a], s.centre[b], s.radius_m);
                if !obstacles_drawn.contains(&key) {
                    obstacles_drawn.push(key);
                    let ring: Vec<(f64, f64)> = (0..=72)
                        .map(|i| {
                            let th = i as f64 / 72.0 * std::f64::consts::TAU;
                            (s.centre[a] + s.radius_m * th.cos(), s.centre[b] + s.radius_m * th.sin())
                        })
                        .collect();
                    chart.draw_series(std::iter::once(Polygon::new(ring.clone(), RGBColor(120, 120, 120).mix(0.35).filled()))).map_err(err)?;
                    chart.draw_series(std::iter::once(PathElement::new(ring, BLACK.stroke_width(1)))).map_err(err)?;
                }
            }
        }
    }
    for (at, collided) in ends {
        if collided {
            chart.draw_series(std::iter::once(Cross::new(at, 6, RGBColor(220, 0, 0).stroke_width(3)))).map_err(err)?;
        } else {
            chart.draw_series(std::iter::once(TriangleMarker::new(at, 6, BLACK.filled()))).map_err(err)?;
        }
    }
    Ok(())
}

/// Curves over the iterations in one chart (a learning curve).
pub fn plot_curves(path: &Path, title: &str, y_label: &str, series: &[(&str, Vec<(f64, f64)>)]) -> anyhow::Result<()> {
    let panel = Panel { y_label: y_label.to_string(), series: series.iter().map(|(l, s)| (l.to_string(), s.clone())).collect() };
    plot_panels(path, title, std::slice::from_ref(&panel), 1)
}

/// One chart of [`plot_panels`]: curves over the iterations sharing a y axis.
#[derive(Clone, Debug)]
pub struct Panel {
    /// The y axis label.
    pub y_label: String,
    /// (legend label, (iteration, value) points); non-finite points are skipped.
    pub series: Vec<(String, Vec<(f64, f64)>)>,
}

/// Charts in a grid of `columns` columns (a learning dashboard), written atomically.
pub fn plot_panels(path: &Path, title: &str, panels: &[Panel], columns: usize) -> anyhow::Result<()> {
    ensure_font()?;
    let columns = columns.clamp(1, panels.len().max(1));
    let rows = panels.len().div_ceil(columns).max(1);
    let size = if panels.len() == 1 { (1000, 600) } else { (520 * columns as u32, 380 * rows as u32 + 40) };
    atomic_with(path, |tmp| {
        let root = BitMapBackend::new(tmp, size).into_drawing_area();
        root.fill(&WHITE).map_err(err)?;
        let root = root.titled(title, (FONT, 22)).map_err(err)?;
        let areas = root.split_evenly((rows, columns));
        for (panel, area) in panels.iter().zip(areas.iter()) {
            let pts = || panel.series.iter().flat_map(|(_, s)| s.iter()).filter(|(x, y)| x.is_finite() && y.is_finite());
            let (x0, x1) = pts().fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), (x, _)| (a.min(*x), b.max(*x)));
            let (y0, y1) = pts().fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), (_, y)| (a.min(*y), b.max(*y)));
            let (x0, x1) = if x0.is_finite() { (x0, x1.max(x0 + 1.0)) } else { (0.0, 1.0) };
            let (y0, y1) = if y0.is_finite() { (y0, y1.max(y0 + 1e-9)) } else { (0.0, 1.0) };
            let pad = 0.05 * (y1 - y0);
            let mut chart = ChartBuilder::on(area)
                .margin(12)
                .x_label_area_size(40)
                .y_label_area_size(70)
                .build_cartesian_2d(x0..x1, (y0 - pad)..(y1 + pad))
                .map_err(err)?;
            chart.configure_mesh().x_desc("iteration").y_desc(panel.y_label.as_str()).label_style((FONT, 15)).draw().map_err(err)?;
            for (k, (label, s)) in panel.series.iter().enumerate() {
                let c = PALETTE[k % PALETTE.len()];
                let pts: Vec<(f64, f64)> = s.iter().copied().filter(|(x, y)| x.is_finite() && y.is_finite()).collect();
                chart
                    .draw_series(LineSeries::new(pts.clone(), c.stroke_width(2)))
                    .map_err(err)?
                    .label(label.clone())
                    .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], c.stroke_width(2)));
                chart.draw_series(pts.into_iter().map(|p| Circle::new(p, 3, c.filled()))).map_err(err)?;
            }
            chart.configure_series_labels().background_style(WHITE.mix(0.8)).border_style(BLACK).label_font((FONT, 15)).draw().map_err(err)?;
        }
        root.present().map_err(err)?;
        Ok(())
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::control::PdController;
    use crate::env::ScenarioKind;
    use crate::preset::Preset;
    use crate::quadrotor::Quadrotor;

    #[test]
    fn plot_writes_a_png() {
        let preset = Preset::builtin(ScenarioKind::Obstacle);
        let model = Quadrotor::new(preset.quadrotor).unwrap();
        let mut cfg = preset.scenario.clone();
        cfg.episode_steps = 30;
        let traces = super::super::run_episodes(&model, &cfg, &mut PdController::default(), 2, 0).unwrap();
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("p.png");
        plot_episodes(&path, "test", &[PolicyTraces { label: "pd", traces: &traces }], 0.02).unwrap();
        let bytes = std::fs::read(&path).unwrap();
        assert_eq!(&bytes[1..4], b"PNG");
        assert!(bytes.len() > 10_000, "suspiciously small PNG ({} bytes)", bytes.len());
        let set = [PolicyTraces { label: "pd", traces: &traces }, PolicyTraces { label: "pd again", traces: &traces }];
        for (name, draw) in [("v.png", plot_validation as fn(&Path, &str, &[PolicyTraces], f64, usize) -> anyhow::Result<()>), ("b.png", |p, t, s, d, _| plot_bundles(p, t, s, d))] {
            let path = dir.path().join(name);
            draw(&path, "test", &set, 0.02, 1).unwrap();
            let bytes = std::fs::read(&path).unwrap();
            assert!(&bytes[1..4] == b"PNG" && bytes.len() > 10_000, "{name}: {} bytes", bytes.len());
        }
    }
}
