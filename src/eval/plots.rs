//! Per-scenario plots (docs/results.md#reading-the-plots): opposite decisions (top) and mission-time increase (bottom) per
//! mission, one line per method, each with a box plot of its per-mission values (missions 2..N)
//! beside it. PNG, drawn with `plotters`.
//!
//! Text needs a TrueType font: `STAYGO_FONT`, or DejaVu Sans where Debian, Fedora or Arch put it
//! (Debian: `apt-get install fonts-dejavu-core`). Without one the plots are skipped with a warning.

use std::path::Path;
use std::sync::OnceLock;

use plotters::prelude::*;

use crate::eval::metrics;
use crate::eval::report::ScenarioResult;

const FONT_PATHS: &[&str] = &[
    "/usr/share/fonts/truetype/dejavu/DejaVuSans.ttf",
    "/usr/share/fonts/dejavu-sans-fonts/DejaVuSans.ttf",
    "/usr/share/fonts/TTF/DejaVuSans.ttf",
    "/usr/share/fonts/dejavu/DejaVuSans.ttf",
];

/// Why a plot was not drawn (the evaluation warns and goes on).
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum PlotError {
    #[error("no TrueType font found (set STAYGO_FONT, or apt-get install fonts-dejavu-core)")]
    NoFont,
    /// The font at `path` cannot be read or used.
    #[error("{path}: {problem}")]
    Font { path: String, problem: String },
    /// `plotters` failed to draw or to write the file.
    #[error("{0}")]
    Drawing(String),
}

/// Registers a font for plotters once; `Err` says why plots cannot have text.
fn font() -> Result<(), PlotError> {
    static FONT: OnceLock<Result<(), PlotError>> = OnceLock::new();
    FONT.get_or_init(|| {
        // A font named on purpose and missing is a mistake to report, not a reason to fall back.
        let chosen = std::env::var("STAYGO_FONT").ok().filter(|p| !p.is_empty());
        if let Some(path) = chosen.as_ref().filter(|p| !Path::new(p).is_file()) {
            return Err(PlotError::Font { path: path.clone(), problem: "no such file (STAYGO_FONT)".into() });
        }
        let candidates: Vec<String> = chosen.into_iter().chain(FONT_PATHS.iter().map(|s| s.to_string())).collect();
        let path = candidates.iter().find(|p| Path::new(p).is_file()).ok_or(PlotError::NoFont)?;
        let unusable = |problem: String| PlotError::Font { path: path.clone(), problem };
        let bytes = std::fs::read(path).map_err(|e| unusable(e.to_string()))?;
        // Fonts live as long as the process: plotters keeps a reference.
        let bytes: &'static [u8] = Box::leak(bytes.into_boxed_slice());
        plotters::style::register_font("sans-serif", FontStyle::Normal, bytes)
            .map_err(|_| unusable("not a usable font".into()))
    })
    .clone()
}

/// A distinct colour per method, stable across plots.
fn colour(i: usize) -> RGBColor {
    const COLOURS: &[RGBColor] = &[
        RGBColor(31, 119, 180),
        RGBColor(255, 127, 14),
        RGBColor(44, 160, 44),
        RGBColor(214, 39, 40),
        RGBColor(148, 103, 189),
        RGBColor(140, 86, 75),
        RGBColor(227, 119, 194),
        RGBColor(127, 127, 127),
        RGBColor(188, 189, 34),
        RGBColor(23, 190, 207),
    ];
    COLOURS[i % COLOURS.len()]
}

type Panel<'a> = DrawingArea<BitMapBackend<'a>, plotters::coord::Shift>;

/// One metric: lines per mission on the left, box plots on the right.
fn panel(
    lines: &Panel<'_>,
    boxes: &Panel<'_>,
    title: &str,
    y_label: &str,
    data: &[(String, Vec<f64>)],
    scale: f64,
) -> Result<(), PlotError> {
    let e = |e: DrawingAreaErrorKind<_>| PlotError::Drawing(e.to_string());
    let missions = data.first().map_or(1, |(_, v)| v.len()).max(2);
    let values = data.iter().flat_map(|(_, v)| v.iter().map(|x| x * scale));
    let (lo, hi) = values.fold((0.0f64, 0.0f64), |(lo, hi), x| (lo.min(x), hi.max(x)));
    let (lo, hi) = (lo - 0.05 * (hi - lo + 1e-9), hi + 0.05 * (hi - lo + 1e-9) + 1e-9);
    let mut chart = ChartBuilder::on(lines)
        .caption(title, ("sans-serif", 20))
        .margin(10)
        .x_label_area_size(35)
        .y_label_area_size(55)
        .build_cartesian_2d(1f64..missions as f64, lo..hi)
        .map_err(e)?;
    chart
        .configure_mesh()
        .x_desc("mission")
        .y_desc(y_label)
        .x_label_formatter(&|x| format!("{x:.0}"))
        .y_label_formatter(&|y| format!("{y:.1}"))
        .label_style(("sans-serif", 13))
        .draw()
        .map_err(e)?;
    for (i, (_, v)) in data.iter().enumerate() {
        let c = colour(i);
        chart
            .draw_series(LineSeries::new(
                v.iter().enumerate().map(|(k, x)| ((k + 1) as f64, x * scale)),
                c.stroke_width(2),
            ))
            .map_err(e)?;
    }
    let names: Vec<String> = data.iter().map(|(m, _)| m.clone()).collect();
    let n = names.len().max(1);
    let mut bx = ChartBuilder::on(boxes)
        .caption("missions 2..N", ("sans-serif", 15))
        .margin(10)
        // Room for the names, written upright: side by side they overlap.
        .x_label_area_size(95)
        .y_label_area_size(45)
        .build_cartesian_2d(-0.5f64..n as f64 - 0.5, lo..hi)
        .map_err(e)?;
    bx.configure_mesh()
        .disable_x_mesh()
        .x_labels(n + 1)
        .label_style(("sans-serif", 10))
        .x_label_style(("sans-serif", 11).into_font().transform(FontTransform::Rotate90))
        // Longer ticks put the upright names below the axis, clear of a flat box at 0.
        .set_tick_mark_size(LabelAreaPosition::Bottom, 12)
        .y_label_formatter(&|y| format!("{y:.1}"))
        .x_label_formatter(&|x| {
            let i = x.round();
            if (x - i).abs() < 1e-6 && i >= 0.0 {
                names.get(i as usize).cloned().unwrap_or_default()
            } else {
                String::new()
            }
        })
        .draw()
        .map_err(e)?;
    for (i, (_, v)) in data.iter().enumerate() {
        let tail: Vec<f64> = v.iter().skip(1).map(|x| x * scale).collect();
        let Some(b) = metrics::box_stats(&tail) else { continue };
        let (x, c) = (i as f64, colour(i));
        let w = 0.3;
        let line = |points: Vec<(f64, f64)>| PathElement::new(points, c.stroke_width(2));
        bx.draw_series([
            line(vec![(x - w, b.q1), (x + w, b.q1), (x + w, b.q3), (x - w, b.q3), (x - w, b.q1)]),
            line(vec![(x - w, b.median), (x + w, b.median)]),
            line(vec![(x, b.q3), (x, b.high)]),
            line(vec![(x, b.q1), (x, b.low)]),
            line(vec![(x - w / 2.0, b.high), (x + w / 2.0, b.high)]),
            line(vec![(x - w / 2.0, b.low), (x + w / 2.0, b.low)]),
        ])
        .map_err(e)?;
        bx.draw_series(b.outliers.iter().map(|&y| Circle::new((x, y), 3, c.stroke_width(1)))).map_err(e)?;
        // The maximum, the table's headline figure, marked whether it is an outlier or not.
        bx.draw_series(std::iter::once(TriangleMarker::new((x, b.max), 6, c.filled()))).map_err(e)?;
    }
    Ok(())
}

/// Draws `result` into `path` (PNG, 1400 × 900).
pub fn draw(path: &Path, result: &ScenarioResult) -> Result<(), PlotError> {
    font()?;
    let e = |e: DrawingAreaErrorKind<_>| PlotError::Drawing(e.to_string());
    let root = BitMapBackend::new(path, (1400, 900)).into_drawing_area();
    root.fill(&WHITE).map_err(e)?;
    // The curves on the left, one legend for both panels in a strip of its own (over the curves it
    // would hide some), the box plots on the right.
    let (left, rest) = root.split_horizontally(900);
    let (legend, right) = rest.split_horizontally(150);
    let (top_lines, bottom_lines) = left.split_vertically(450);
    let (top_boxes, bottom_boxes) = right.split_vertically(450);
    for (i, s) in result.series.iter().enumerate() {
        let y = 60 + 20 * i as i32;
        legend.draw(&PathElement::new(vec![(5, y), (30, y)], colour(i).stroke_width(3))).map_err(e)?;
        legend.draw(&Text::new(s.method.clone(), (36, y - 7), ("sans-serif", 13))).map_err(e)?;
    }
    let opposite: Vec<(String, Vec<f64>)> =
        result.series.iter().map(|s| (s.method.clone(), s.opposite.clone())).collect();
    let increase: Vec<(String, Vec<f64>)> =
        result.series.iter().map(|s| (s.method.clone(), s.increase.clone())).collect();
    let title = format!("{}: decisions opposite to knowledgeable", result.scenario);
    panel(&top_lines, &top_boxes, &title, "opposite decisions", &opposite, 1.0)?;
    let title = format!("{}: mission-time increase vs knowledgeable", result.scenario);
    panel(&bottom_lines, &bottom_boxes, &title, "increase (%)", &increase, 100.0)?;
    root.present().map_err(e)
}

/// The map of what was learned (`report --png`): the points on the plan's local frame (east and
/// north of home, metres), each coloured by the method's estimate of its event probability (blue
/// 0 to red 1; grey where it keeps none) and drawn as a filled disc where it would stay now, a
/// ring where it would go; home as a black square, the path in grey, a scale bar; below, the time
/// each mission saved against staying everywhere.
pub fn draw_map(path: &Path, report: &crate::report::Report) -> Result<(), PlotError> {
    font()?;
    let e = |e: DrawingAreaErrorKind<_>| PlotError::Drawing(e.to_string());
    let route = &report.route;
    let root = BitMapBackend::new(path, (900, 1100)).into_drawing_area();
    root.fill(&WHITE).map_err(e)?;
    let (map, saved) = root.split_vertically(820);
    let xy: Vec<(f64, f64)> = route.points.iter().map(|p| (p.enu.east, p.enu.north)).collect();
    let all = xy.iter().copied().chain(std::iter::once((0.0, 0.0)));
    let (mut x0, mut x1, mut y0, mut y1) = (f64::MAX, f64::MIN, f64::MAX, f64::MIN);
    for (x, y) in all {
        (x0, x1, y0, y1) = (x0.min(x), x1.max(x), y0.min(y), y1.max(y));
    }
    // Square metres: the same span both ways, with a margin.
    let span = (x1 - x0).max(y1 - y0).max(10.0) * 1.15;
    let (cx, cy) = ((x0 + x1) / 2.0, (y0 + y1) / 2.0);
    let (x0, x1, y0, y1) = (cx - span / 2.0, cx + span / 2.0, cy - span / 2.0, cy + span / 2.0);
    let title = format!("{}: what {} learned ({} missions)", report.plan, report.method, report.missions.len());
    let mut chart = ChartBuilder::on(&map)
        .caption(title, ("sans-serif", 22))
        .margin(15)
        .x_label_area_size(55)
        .y_label_area_size(55)
        .build_cartesian_2d(x0..x1, y0..y1)
        .map_err(e)?;
    chart
        .configure_mesh()
        .x_desc("east of home, m")
        .y_desc("north of home, m")
        .label_style(("sans-serif", 13))
        .light_line_style(RGBColor(235, 235, 235))
        .draw()
        .map_err(e)?;
    let mut path_xy = vec![(0.0, 0.0)];
    path_xy.extend(&xy);
    path_xy.push((0.0, 0.0));
    chart.draw_series(LineSeries::new(path_xy, RGBColor(170, 170, 170).stroke_width(2))).map_err(e)?;
    chart
        .draw_series(std::iter::once(Rectangle::new(
            [(-span * 0.012, -span * 0.012), (span * 0.012, span * 0.012)],
            BLACK.filled(),
        )))
        .map_err(e)?;
    chart
        .draw_series(std::iter::once(Text::new("home", (span * 0.018, -span * 0.03), ("sans-serif", 14))))
        .map_err(e)?;
    for (p, &(x, y)) in report.points.iter().zip(&xy) {
        let colour = match p.estimate {
            Some(q) => {
                let q = q.clamp(0.0, 1.0);
                RGBColor((40.0 + 200.0 * q) as u8, 60, (240.0 - 200.0 * q) as u8)
            }
            None => RGBColor(120, 120, 120),
        };
        let style = if p.would == "stay" { colour.filled() } else { colour.stroke_width(4) };
        chart.draw_series(std::iter::once(Circle::new((x, y), 11, style))).map_err(e)?;
        let label = format!("{} {}/{}", p.id, p.events, p.of);
        chart
            .draw_series(std::iter::once(Text::new(label, (x + span * 0.02, y + span * 0.015), ("sans-serif", 13))))
            .map_err(e)?;
    }
    // The scale bar: a round length near a fifth of the span, bottom left.
    let target = span / 5.0;
    let magnitude = 10f64.powf(target.log10().floor());
    let bar = [1.0, 2.0, 5.0, 10.0].iter().map(|k| k * magnitude).rfind(|l| *l <= target).unwrap_or(magnitude);
    let (bx, by) = (x0 + span * 0.05, y0 + span * 0.05);
    chart.draw_series(LineSeries::new([(bx, by), (bx + bar, by)], BLACK.stroke_width(3))).map_err(e)?;
    chart
        .draw_series(std::iter::once(Text::new(format!("{bar:.0} m"), (bx, by + span * 0.015), ("sans-serif", 14))))
        .map_err(e)?;
    let key = "filled: would stay · ring: would go · colour: estimated event probability (blue 0, red 1, grey none) · n/m: events in the last missions";
    map.draw(&Text::new(key, (20, 803), ("sans-serif", 12))).map_err(e)?;

    let flown: Vec<(f64, f64)> =
        report.missions.iter().filter_map(|m| m.saved_s.map(|s| (m.mission as f64, s))).collect();
    let (lo, hi) = flown.iter().fold((0.0f64, 1.0f64), |(lo, hi), &(_, s)| (lo.min(s), hi.max(s)));
    let last = report.missions.last().map_or(1.0, |m| m.mission as f64);
    let mut chart = ChartBuilder::on(&saved)
        .caption("time saved against staying everywhere, per mission", ("sans-serif", 16))
        .margin(10)
        .x_label_area_size(30)
        .y_label_area_size(55)
        .build_cartesian_2d(0.5..last + 0.5, lo * 1.1..hi * 1.1)
        .map_err(e)?;
    chart
        .configure_mesh()
        .x_desc("mission")
        .y_desc("saved, s")
        .x_label_formatter(&|x| format!("{x:.0}"))
        .label_style(("sans-serif", 12))
        .draw()
        .map_err(e)?;
    chart
        .draw_series(flown.iter().map(|&(m, s)| {
            let c = if s >= 0.0 { RGBColor(44, 160, 44) } else { RGBColor(214, 39, 40) };
            Rectangle::new([(m - 0.35, 0.0), (m + 0.35, s)], c.filled())
        }))
        .map_err(e)?;
    root.present().map_err(e)?;
    Ok(())
}
