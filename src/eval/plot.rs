//! PNG plots of evaluation episodes: position error over time (mean ± std band per
//! policy, over the episodes still flying at each time) and the paths from above (x–y)
//! and from the side (y–z, across the obstacle scenario's flight direction), on equal
//! axis scales so the obstacle's section is round, with the start (dot), the target (ring),
//! and where episodes collided (red x) or crashed (triangle); the paper's validation figure
//! ([`plot_validation`]), the bundling test ([`plot_bundles`]) and learning curves
//! ([`plot_panels`]). Text uses a font embedded in the binary (no system fonts needed).
//!
//! Every figure is rendered into memory and written as an 8-bit palette PNG (the 255
//! most used colours and white; any other colour, an anti-aliasing shade, to its nearest):
//! about a tenth of the RGB file, so that results/ and checkpoints/ stay small in git.

use std::collections::HashMap;
use std::path::Path;
use std::sync::OnceLock;

use anyhow::anyhow;
use plotters::prelude::*;
use plotters::style::FontStyle;

use super::{EpisodeTrace, mean_std};
use crate::io::atomic_with;

const FONT: &str = "sans-serif";
/// Matplotlib's tab10 order: ten policies before a colour repeats
/// (a `stac reproduce` figure shows up to seven).
const PALETTE: [RGBColor; 10] = [
    RGBColor(31, 119, 180),
    RGBColor(214, 39, 40),
    RGBColor(44, 160, 44),
    RGBColor(148, 103, 189),
    RGBColor(255, 127, 14),
    RGBColor(140, 86, 75),
    RGBColor(227, 119, 194),
    RGBColor(127, 127, 127),
    RGBColor(188, 189, 34),
    RGBColor(23, 190, 207),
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

/// Axis tick and label font size [px].
const LABEL_PX: u32 = 18;
/// Light and bold grid lines.
const GRID_LIGHT: RGBColor = RGBColor(242, 242, 242);
const GRID_BOLD: RGBColor = RGBColor(215, 215, 215);

/// A tick label: as few decimals as the step between ticks needs, and never "-0"; below a
/// step of 10⁻³ a mantissa and exponent with the digits the step needs (`1.05e-4`, where
/// fixed decimals would print `0.000105` or, rounded to six places, one label for all).
fn tick(v: f64, step: f64) -> String {
    if step.is_finite() && step > 0.0 && step < 1e-3 {
        if v.abs() < step / 2.0 {
            return "0".to_string();
        }
        let digits = (v.abs().log10().floor() - step.log10().floor()).clamp(0.0, 4.0) as usize;
        return format!("{v:.digits$e}");
    }
    let decimals = if step >= 1.0 || step <= 0.0 || !step.is_finite() { 0 } else { (-step.log10()).ceil().clamp(0.0, 6.0) as usize };
    let s = format!("{v:.decimals$}");
    if s.trim_start_matches('-').chars().all(|c| c == '0' || c == '.') { s.trim_start_matches('-').to_string() } else { s }
}

/// The step between plotters' ticks for a range split in about `n` parts (1, 2, 5 × 10^k).
fn tick_step(lo: f64, hi: f64, n: f64) -> f64 {
    let raw = ((hi - lo) / n).abs().max(1e-12);
    let mag = 10f64.powf(raw.log10().floor());
    [1.0, 2.0, 5.0, 10.0].into_iter().map(|m| m * mag).find(|s| *s >= raw).unwrap_or(10.0 * mag)
}

/// The y range of a chart of values in [lo, hi]: the range itself, or, where it is empty or
/// narrower than a millionth of the values (a constant series, such as a fixed learning
/// rate), ±5 % around them (±1 around 0), so that the ticks read as distinct values.
fn y_range(lo: f64, hi: f64) -> (f64, f64) {
    if !lo.is_finite() || !hi.is_finite() {
        return (0.0, 1.0);
    }
    let scale = lo.abs().max(hi.abs());
    if hi - lo > 1e-6 * scale && hi > lo {
        return (lo, hi);
    }
    let c = 0.5 * (lo + hi);
    let h = if c == 0.0 { 1.0 } else { 0.05 * c.abs() };
    (c - h, c + h)
}

/// The y ticks a chart drew: (value, label) in drawing order.
pub(crate) type Ticks = Vec<(f64, String)>;

/// Draws the legend of `entries` (label, colour) in rows across the top of `area`, above
/// the chart and so never over its data, and returns the area left below it.
fn legend_strip<'a>(area: &Area<'a>, entries: &[(String, RGBColor)]) -> anyhow::Result<Area<'a>> {
    if entries.is_empty() {
        return Ok(area.clone());
    }
    let font = TextStyle::from((FONT, LABEL_PX - 3).into_font());
    let (width, _) = area.dim_in_pixel();
    let (row_h, left, gap, swatch) = (LABEL_PX as i32 + 4, 70i32, 18i32, 22i32);
    // Lay the entries out in rows: (x, row) of each.
    let mut at = Vec::with_capacity(entries.len());
    let (mut x, mut row) = (left, 0i32);
    for (label, _) in entries {
        let w = swatch + 6 + area.estimate_text_size(label, &font).map_err(err)?.0 as i32;
        if x > left && x + w > width as i32 - 8 {
            x = left;
            row += 1;
        }
        at.push((x, row));
        x += w + gap;
    }
    let height = (row + 1) * row_h + 6;
    let (strip, rest) = area.split_vertically(height);
    for ((label, c), (x, row)) in entries.iter().zip(at) {
        let y = 4 + row * row_h + row_h / 2;
        strip.draw(&PathElement::new(vec![(x, y), (x + swatch, y)], c.stroke_width(3))).map_err(err)?;
        strip.draw(&Text::new(label.clone(), (x + swatch + 6, y - (LABEL_PX as i32 - 3) / 2 - 1), font.clone())).map_err(err)?;
    }
    Ok(rest)
}

/// Renders a `size` figure with `draw` and writes it to `path` atomically as a palette PNG.
fn render(path: &Path, size: (u32, u32), draw: impl FnOnce(&Area) -> anyhow::Result<()>) -> anyhow::Result<()> {
    ensure_font()?;
    let mut rgb = vec![0u8; size.0 as usize * size.1 as usize * 3];
    {
        let root = BitMapBackend::with_buffer(&mut rgb, size).into_drawing_area();
        root.fill(&WHITE).map_err(err)?;
        draw(&root)?;
        root.present().map_err(err)?;
    }
    let (palette, indices) = quantise(&rgb);
    atomic_with(path, |tmp| {
        let file = std::fs::File::create(tmp).map_err(|e| anyhow!("cannot write {}: {e}", tmp.display()))?;
        let mut enc = png::Encoder::new(std::io::BufWriter::new(file), size.0, size.1);
        enc.set_color(png::ColorType::Indexed);
        enc.set_depth(png::BitDepth::Eight);
        enc.set_palette(palette);
        enc.set_compression(png::Compression::Best);
        let mut w = enc.write_header().map_err(err)?;
        w.write_image_data(&indices).map_err(err)?;
        w.finish().map_err(err)?;
        Ok(())
    })
}

/// RGB pixels to (palette, indices): white and the 255 most frequent colours, every other
/// colour mapped to its nearest palette entry (squared RGB distance).
fn quantise(rgb: &[u8]) -> (Vec<u8>, Vec<u8>) {
    let px = |i: usize| [rgb[3 * i], rgb[3 * i + 1], rgb[3 * i + 2]];
    let n = rgb.len() / 3;
    let mut counts: HashMap<[u8; 3], usize> = HashMap::new();
    for i in 0..n {
        *counts.entry(px(i)).or_default() += 1;
    }
    let mut by_use: Vec<([u8; 3], usize)> = counts.into_iter().collect();
    by_use.sort_by(|a, b| b.1.cmp(&a.1).then(a.0.cmp(&b.0)));
    let mut palette: Vec<[u8; 3]> = vec![[255, 255, 255]];
    palette.extend(by_use.iter().map(|(c, _)| *c).filter(|c| *c != [255, 255, 255]).take(255));
    let mut index: HashMap<[u8; 3], u8> = palette.iter().enumerate().map(|(k, c)| (*c, k as u8)).collect();
    let nearest = |c: [u8; 3]| {
        let d = |p: &[u8; 3]| (0..3).map(|k| (p[k] as i32 - c[k] as i32).pow(2)).sum::<i32>();
        (0..palette.len()).min_by_key(|k| d(&palette[*k])).unwrap_or(0) as u8
    };
    let indices = (0..n).map(|i| *index.entry(px(i)).or_insert_with(|| nearest(px(i)))).collect();
    (palette.concat(), indices)
}

/// The grid and tick style every chart shares: light grid, readable labels, ticks without
/// "-0" (`int_x`: whole numbers on the x axis, for iterations).
fn style_mesh<DB: DrawingBackend>(
    chart: &mut ChartContext<'_, DB, Cartesian2d<plotters::coord::types::RangedCoordf64, plotters::coord::types::RangedCoordf64>>,
    x_desc: &str,
    y_desc: &str,
    int_x: bool,
) -> anyhow::Result<Ticks> {
    let (xr, yr) = (chart.x_range(), chart.y_range());
    // Plotters puts up to about ten ticks per axis, sometimes twenty: size the decimals for
    // the finer spacing.
    let (xs, ys) = (tick_step(xr.start, xr.end, 20.0), tick_step(yr.start, yr.end, 20.0));
    let fx = move |v: &f64| if int_x { if (v - v.round()).abs() < 1e-9 { tick(*v, 1.0) } else { String::new() } } else { tick(*v, xs) };
    let drawn = std::cell::RefCell::new(Ticks::new());
    let fy = |v: &f64| {
        let label = tick(*v, ys);
        drawn.borrow_mut().push((*v, label.clone()));
        label
    };
    chart
        .configure_mesh()
        .x_desc(x_desc)
        .y_desc(y_desc)
        .label_style((FONT, LABEL_PX))
        .axis_desc_style((FONT, LABEL_PX + 1))
        .light_line_style(GRID_LIGHT)
        .bold_line_style(GRID_BOLD)
        .x_label_formatter(&fx)
        .y_label_formatter(&fy)
        .draw()
        .map_err(|e| anyhow!("plotting failed: {e:?}"))?;
    // Plotters may format a tick more than once: keep each value once, in order.
    let mut seen = Vec::new();
    let mut ticks = drawn.into_inner();
    ticks.retain(|(v, _)| !seen.contains(&v.to_bits()) && {
        seen.push(v.to_bits());
        true
    });
    Ok(ticks)
}

/// Draws the error-over-time panel and the two path views into `path` (PNG, written
/// atomically). `dt_s` converts steps to seconds.
pub fn plot_episodes(path: &Path, title: &str, policies: &[PolicyTraces], dt_s: f64) -> anyhow::Result<()> {
    plot_episodes_ticks(path, title, policies, dt_s).map(|_| ())
}

/// [`plot_episodes`], returning the error chart's y ticks.
fn plot_episodes_ticks(path: &Path, title: &str, policies: &[PolicyTraces], dt_s: f64) -> anyhow::Result<Ticks> {
    let mut ticks = Ticks::new();
    render(path, (1400, 1050), |root| {
        let root = root.titled(title, (FONT, 26)).map_err(err)?;
        let (top, bottom) = root.split_vertically(450);
        let (left, right) = bottom.split_horizontally(700);
        let (steps, t_max) = time_axis(policies, dt_s);
        let bands: Vec<_> = policies.iter().map(|p| (format!("{} (mean ± std, {} episodes)", p.label, p.traces.len()), error_band(p.traces, steps, dt_s))).collect();
        ticks = draw_bands(&top, &bands, "position error [m]", t_max)?;
        let all: Vec<(usize, &PolicyTraces)> = policies.iter().enumerate().collect();
        draw_view_of(&left.titled(&format!("from above (x–y)  {MARKER_KEY}"), (FONT, 17)).map_err(err)?, &all, (0, 1), ("x [m]", "y [m]"))?;
        draw_view_of(&right.titled("from the side (y–z)", (FONT, 17)).map_err(err)?, &all, (1, 2), ("y [m]", "z [m]"))?;
        Ok(())
    })?;
    Ok(ticks)
}

/// What the path views' markers mean.
const MARKER_KEY: &str = "(dot: start, ring: target, red x: collision, triangle: crash)";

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

/// A chart of mean ± std bands over time, one per policy, its legend in a strip above it.
fn draw_bands(area: &Area, bands: &[(String, Band)], y_label: &str, t_max: f64) -> anyhow::Result<Ticks> {
    let y_max = bands.iter().flat_map(|(_, b)| b.iter()).map(|(_, m, s)| m + s).filter(|v| v.is_finite()).fold(1e-3f64, f64::max) * 1.05;
    let legend: Vec<(String, RGBColor)> = bands.iter().enumerate().map(|(k, (l, _))| (l.clone(), PALETTE[k % PALETTE.len()])).collect();
    let below = legend_strip(area, &legend)?;
    let mut chart = ChartBuilder::on(&below)
        .margin(12)
        .margin_top(4)
        .x_label_area_size(40)
        .y_label_area_size(60)
        .build_cartesian_2d(0f64..t_max.max(1e-3), 0f64..y_max)
        .map_err(err)?;
    let ticks = style_mesh(&mut chart, "time [s]", y_label, false)?;
    for (k, (_, band)) in bands.iter().enumerate() {
        let c = PALETTE[k % PALETTE.len()];
        let band: Vec<(f64, f64, f64)> = band.iter().copied().filter(|(_, m, s)| m.is_finite() && s.is_finite()).collect();
        let upper = band.iter().map(|(t, m, s)| (*t, m + s));
        let lower = band.iter().rev().map(|(t, m, s)| (*t, (m - s).max(0.0)));
        chart.draw_series(std::iter::once(Polygon::new(upper.chain(lower).collect::<Vec<_>>(), c.mix(0.15).filled()))).map_err(err)?;
        chart.draw_series(LineSeries::new(band.iter().map(|(t, m, _)| (*t, *m)), c.stroke_width(2))).map_err(err)?;
    }
    Ok(ticks)
}

/// The paper's validation figure (Fig. 2) for one scenario and loop, written atomically:
/// position error and attitude error, mean ± std over time, for every policy; below, for
/// each policy, its first `max_paths` paths from above (x–y) and from the side (y–z),
/// with the obstacle's section, collisions marked ✕ (red) and crashes ▲ (black) where the
/// episode ended.
pub fn plot_validation(path: &Path, title: &str, policies: &[PolicyTraces], dt_s: f64, max_paths: usize) -> anyhow::Result<()> {
    let columns = policies.len().max(1) as u32;
    let width = (400 * columns).max(1200);
    render(path, (width, 1300), |root| {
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
        Ok(())
    })
}

/// The bundling test's figure, written atomically: the spread of each policy's rollouts
/// from one start (RMS distance from their mean position, over the rollouts still
/// flying) over time, and the paths from above and from the side.
pub fn plot_bundles(path: &Path, title: &str, policies: &[PolicyTraces], dt_s: f64) -> anyhow::Result<()> {
    render(path, (1400, 1050), |root| {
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
        Ok(())
    })
}

type Area<'a> = DrawingArea<BitMapBackend<'a>, plotters::coord::Shift>;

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
    // Equal metres per pixel on both axes (the sphere's section is a circle): the span of
    // each axis is the data's, widened to the plotting area's aspect ratio.
    let (margin, x_area, y_area) = (12u32, 45u32, 65u32);
    let (w, h) = area.dim_in_pixel();
    let (pw, ph) = ((w.saturating_sub(2 * margin + y_area)).max(1) as f64, (h.saturating_sub(2 * margin + x_area)).max(1) as f64);
    let span = (hi[0] - lo[0]).max(hi[1] - lo[1]).max(0.2) * 1.1;
    let per_px = (span / pw).max(span / ph);
    let spans = [per_px * pw, per_px * ph];
    let centre = [(lo[0] + hi[0]) / 2.0, (lo[1] + hi[1]) / 2.0];
    let range = |i: usize| (centre[i] - spans[i] / 2.0)..(centre[i] + spans[i] / 2.0);
    let mut chart = ChartBuilder::on(area)
        .margin(margin)
        .x_label_area_size(x_area)
        .y_label_area_size(y_area)
        .build_cartesian_2d(range(0), range(1))
        .map_err(err)?;
    style_mesh(&mut chart, labels.0, labels.1, false)?;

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
            let goal = (t.target.p[a], t.target.p[b]);
            chart.draw_series([Circle::new(goal, 8, BLACK.stroke_width(2)), Circle::new(goal, 2, BLACK.filled())]).map_err(err)?;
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
            chart.draw_series(std::iter::once(Cross::new(at, 7, RGBColor(220, 0, 0).stroke_width(3)))).map_err(err)?;
        } else {
            chart.draw_series(std::iter::once(TriangleMarker::new(at, 7, BLACK.filled()))).map_err(err)?;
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
    plot_panels_ticks(path, title, panels, columns).map(|_| ())
}

/// [`plot_panels`], returning each panel's y ticks (for the tests of what a reader sees).
pub(crate) fn plot_panels_ticks(path: &Path, title: &str, panels: &[Panel], columns: usize) -> anyhow::Result<Vec<Ticks>> {
    let columns = columns.clamp(1, panels.len().max(1));
    let rows = panels.len().div_ceil(columns).max(1);
    let size = if panels.len() == 1 { (1000, 600) } else { (560 * columns as u32, 410 * rows as u32 + 40) };
    let mut all = Vec::with_capacity(panels.len());
    render(path, size, |root| {
        let root = root.titled(title, (FONT, 22)).map_err(err)?;
        let areas = root.split_evenly((rows, columns));
        for (panel, area) in panels.iter().zip(areas.iter()) {
            let pts = || panel.series.iter().flat_map(|(_, s)| s.iter()).filter(|(x, y)| x.is_finite() && y.is_finite());
            let (x0, x1) = pts().fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), (x, _)| (a.min(*x), b.max(*x)));
            let (y0, y1) = pts().fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), (_, y)| (a.min(*y), b.max(*y)));
            let (x0, x1) = if x0.is_finite() { (x0, x1.max(x0 + 1.0)) } else { (0.0, 1.0) };
            let (y0, y1) = y_range(y0, y1);
            let pad = 0.05 * (y1 - y0);
            let legend: Vec<(String, RGBColor)> = panel.series.iter().enumerate().map(|(k, (l, _))| (l.clone(), PALETTE[k % PALETTE.len()])).collect();
            let below = legend_strip(area, &legend)?;
            let mut chart = ChartBuilder::on(&below)
                .margin(12)
                .margin_top(4)
                .x_label_area_size(45)
                .y_label_area_size(95)
                .build_cartesian_2d(x0..x1, (y0 - pad)..(y1 + pad))
                .map_err(err)?;
            all.push(style_mesh(&mut chart, "iteration", panel.y_label.as_str(), true)?);
            for (k, (_, s)) in panel.series.iter().enumerate() {
                let c = PALETTE[k % PALETTE.len()];
                let pts: Vec<(f64, f64)> = s.iter().copied().filter(|(x, y)| x.is_finite() && y.is_finite()).collect();
                chart.draw_series(LineSeries::new(pts.clone(), c.stroke_width(2))).map_err(err)?;
                chart.draw_series(pts.into_iter().map(|p| Circle::new(p, 3, c.filled()))).map_err(err)?;
            }
        }
        Ok(())
    })?;
    Ok(all)
}

/// What a reader needs of an axis (for the tests of the figures): at least three ticks, and
/// no two of them with one label.
#[cfg(test)]
pub(crate) fn assert_readable(ticks: &Ticks, what: &str) {
    assert!(ticks.len() >= 3, "{what}: only {} ticks: {ticks:?}", ticks.len());
    let labels: std::collections::BTreeSet<&str> = ticks.iter().map(|(_, l)| l.as_str()).collect();
    assert_eq!(labels.len(), ticks.len(), "{what}: ticks of different values share a label: {ticks:?}");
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
        let dir = crate::tempfile::tempdir().unwrap();
        let path = dir.path().join("p.png");
        plot_episodes(&path, "test", &[PolicyTraces { label: "pd", traces: &traces }], 0.02).unwrap();
        check_png(&path, (1400, 1050));
        let set = [PolicyTraces { label: "pd", traces: &traces }, PolicyTraces { label: "pd again", traces: &traces }];
        for (name, draw) in [("v.png", plot_validation as fn(&Path, &str, &[PolicyTraces], f64, usize) -> anyhow::Result<()>), ("b.png", |p, t, s, d, _| plot_bundles(p, t, s, d))] {
            let path = dir.path().join(name);
            draw(&path, "test", &set, 0.02, 1).unwrap();
            check_png(&path, if name == "v.png" { (1200, 1300) } else { (1400, 1050) });
        }
        let panel = Panel { y_label: "y".into(), series: vec![("rising".into(), (0..20).map(|i| (i as f64, i as f64)).collect())] };
        let path = dir.path().join("c.png");
        plot_panels(&path, "test", &[panel.clone(), panel], 2).unwrap();
        check_png(&path, (1120, 450));
    }

    /// A palette PNG of the given size that decodes, uses several colours and is not blank.
    fn check_png(path: &Path, size: (u32, u32)) {
        let decoder = png::Decoder::new(std::fs::File::open(path).unwrap());
        let mut reader = decoder.read_info().unwrap();
        let info = reader.info();
        assert_eq!((info.width, info.height, info.color_type), (size.0, size.1, png::ColorType::Indexed), "{}", path.display());
        let palette = info.palette.as_ref().expect("a palette").len() / 3;
        let mut buf = vec![0u8; reader.output_buffer_size()];
        reader.next_frame(&mut buf).unwrap();
        let drawn = buf.iter().filter(|i| **i != 0).count() as f64 / buf.len() as f64;
        assert!(palette > 16 && drawn > 0.02, "{}: {palette} colours, {:.1} % drawn", path.display(), 100.0 * drawn);
    }

    #[test]
    fn quantise_keeps_exact_colours_and_maps_the_rest_to_the_nearest() {
        // 300 distinct greys (more than a palette holds) and pure red: red survives exactly,
        // every grey lands within a few levels of itself.
        let mut rgb: Vec<u8> = (0..300u32).flat_map(|i| { let g = (i * 255 / 299) as u8; [g, g, g] }).collect();
        rgb.extend([255, 0, 0].repeat(50));
        let (palette, idx) = quantise(&rgb);
        assert!(palette.len() <= 256 * 3 && palette[..3] == [255, 255, 255]);
        let colour = |i: usize| &palette[3 * idx[i] as usize..3 * idx[i] as usize + 3];
        assert_eq!(colour(300), &[255, 0, 0]);
        for i in 0..300 {
            assert!((colour(i)[0] as i32 - rgb[3 * i] as i32).abs() <= 2, "grey {i}");
        }
    }

    #[test]
    fn every_axis_reads_distinct_ticks_even_for_a_constant_or_tiny_series() {
        let dir = crate::tempfile::tempdir().unwrap();
        let flat = |v: f64| (1..=20).map(|i| (i as f64, v)).collect::<Vec<_>>();
        let panels = [
            ("constant learning rate", flat(1e-4)),
            ("constant zero", flat(0.0)),
            ("constant one", flat(1.0)),
            ("tiny and varying", (1..=20).map(|i| (i as f64, 1e-4 + 1e-6 * i as f64)).collect()),
            ("large", (1..=20).map(|i| (i as f64, 600.0 + 5.0 * i as f64)).collect()),
            ("fraction", (1..=20).map(|i| (i as f64, i as f64 / 20.0)).collect()),
        ]
        .map(|(l, s)| Panel { y_label: l.into(), series: vec![(l.into(), s)] });
        let ticks = plot_panels_ticks(&dir.path().join("p.png"), "test", &panels, 3).unwrap();
        assert_eq!(ticks.len(), panels.len());
        for (t, p) in ticks.iter().zip(&panels) {
            assert_readable(t, &p.y_label);
        }
        // The constant learning rate's ticks bracket its value.
        let lr = &ticks[0];
        assert!(lr.first().unwrap().0 < 1e-4 && lr.last().unwrap().0 > 1e-4, "{lr:?}");
        let traces_dir = dir.path().join("e.png");
        let preset = crate::preset::Preset::builtin(ScenarioKind::Reach);
        let model = Quadrotor::new(preset.quadrotor).unwrap();
        let mut cfg = preset.scenario.clone();
        cfg.episode_steps = 30;
        let traces = super::super::run_episodes(&model, &cfg, &mut PdController::default(), 2, 0).unwrap();
        let t = plot_episodes_ticks(&traces_dir, "test", &[PolicyTraces { label: "pd", traces: &traces }], 0.02).unwrap();
        assert_readable(&t, "eval.png's error chart");
    }

    #[test]
    fn ticks_have_no_negative_zero_and_as_many_decimals_as_their_step() {
        assert_eq!(tick(1.05e-4, 5e-6), "1.05e-4");
        assert_eq!(tick(1e-4, 2e-6), "1.00e-4");
        assert_eq!(tick(9.6e-5, 2e-6), "9.6e-5");
        assert_eq!(tick(1e-12, 2e-6), "0");
        assert_eq!(tick(-0.0001, 0.1), "0.0");
        assert_eq!(tick(-0.25, 0.05), "-0.25");
        assert_eq!(tick(5.0, 1.0), "5");
        assert_eq!(tick(-0.0, 2.0), "0");
        assert_eq!(tick_step(0.0, 1.0, 10.0), 0.1);
        assert_eq!(tick_step(0.0, 37.0, 10.0), 5.0);
    }
}
