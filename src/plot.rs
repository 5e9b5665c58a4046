//! PNG plots (plotters, bitmap backend). Text is drawn with DejaVu Sans when the system
//! has it (Debian's fonts-dejavu-core); without it the plot keeps its lines and axes.
use anyhow::{Result, anyhow};
use plotters::prelude::*;
use plotters::style::text_anchor::{HPos, Pos, VPos};
use std::path::Path;
use std::sync::OnceLock;

fn font_ready() -> bool {
    static READY: OnceLock<bool> = OnceLock::new();
    *READY.get_or_init(|| {
        for path in ["/usr/share/fonts/truetype/dejavu/DejaVuSans.ttf", "/usr/share/fonts/TTF/DejaVuSans.ttf"]
        {
            if let Ok(bytes) = std::fs::read(path) {
                let bytes: &'static [u8] = Box::leak(bytes.into_boxed_slice());
                if plotters::style::register_font("sans-serif", FontStyle::Normal, bytes).is_ok() {
                    return true;
                }
            }
        }
        false
    })
}

/// Evaluation return (mean ± std) against `x` (updates, env steps, ...), points `(x,
/// mean, std)`, with an optional vertical line at `switch` (e.g. the offline-to-online
/// switch, labelled); written atomically.
pub fn learning_curve(
    path: &Path,
    title: &str,
    x_label: &str,
    points: &[(f64, f64, f64)],
    switch: Option<(f64, &str)>,
) -> Result<()> {
    let labels = [x_label, "evaluation return"];
    draw_curves(path, (800, 500), title, labels, &[(String::new(), points.to_vec())], switch, true)
}

/// One labelled learning curve: points `(x, mean, std)`.
pub type Curve = (String, Vec<(f64, f64, f64)>);

/// Several learning curves on one chart, each with a band of ± std, in the palette's
/// colours, with a legend and an optional labelled vertical line (the offline/online
/// switch); written atomically.
pub fn curves(
    path: &Path,
    title: &str,
    [x_label, y_label]: [&str; 2],
    series: &[Curve],
    switch: Option<(f64, &str)>,
) -> Result<()> {
    draw_curves(path, (900, 560), title, [x_label, y_label], series, switch, false)
}

/// The chart both of the above draw: series (a blue one alone, else the palette's) with
/// bands, optional point markers, an optional labelled vertical line, a legend of the
/// labelled series and the line.
fn draw_curves(
    path: &Path,
    (w, h): (u32, u32),
    title: &str,
    [x_label, y_label]: [&str; 2],
    series: &[Curve],
    switch: Option<(f64, &str)>,
    markers: bool,
) -> Result<()> {
    let mut pixels = vec![0u8; (w * h * 3) as usize];
    {
        let text = font_ready();
        let root = BitMapBackend::with_buffer(&mut pixels, (w, h)).into_drawing_area();
        root.fill(&WHITE).map_err(|e| anyhow!("plot: {e}"))?;
        let all = || series.iter().flat_map(|(_, p)| p.iter());
        let x_max = all().map(|p| p.0).fold(1.0, f64::max);
        let lo = all().map(|p| p.1 - p.2).fold(f64::INFINITY, f64::min);
        let hi = all().map(|p| p.1 + p.2).fold(f64::NEG_INFINITY, f64::max);
        let (lo, hi) =
            if lo.is_finite() && hi > lo { (lo, hi) } else { (lo.min(0.0) - 1.0, hi.max(0.0) + 1.0) };
        let pad = 0.05 * (hi - lo);
        let mut builder = ChartBuilder::on(&root);
        builder.margin(20).x_label_area_size(if text { 40 } else { 5 }).y_label_area_size(if text {
            60
        } else {
            5
        });
        if text {
            builder.caption(title, ("sans-serif", 22));
        }
        let mut chart = builder
            .build_cartesian_2d(0f64..x_max, (lo - pad)..(hi + pad))
            .map_err(|e| anyhow!("plot: {e}"))?;
        let mut mesh = chart.configure_mesh();
        if text {
            mesh.x_desc(x_label).y_desc(y_label);
        } else {
            mesh.disable_x_axis().disable_y_axis();
        }
        mesh.draw().map_err(|e| anyhow!("plot: {e}"))?;
        let mut legend = false;
        if let Some((x, label)) = switch {
            let line = chart
                .draw_series(DashedLineSeries::new(
                    [(x, lo - pad), (x, hi + pad)],
                    8,
                    5,
                    BLACK.mix(0.8).stroke_width(2),
                ))
                .map_err(|e| anyhow!("plot: {e}"))?;
            if text {
                line.label(label)
                    .legend(|(x, y)| PathElement::new([(x, y), (x + 20, y)], BLACK.mix(0.8).stroke_width(2)));
                legend = true;
            }
        }
        for (i, (label, points)) in series.iter().enumerate() {
            let colour = if series.len() == 1 { BLUE.to_rgba() } else { Palette99::pick(i).to_rgba() };
            let band: Vec<(f64, f64)> = points
                .iter()
                .map(|p| (p.0, p.1 + p.2))
                .chain(points.iter().rev().map(|p| (p.0, p.1 - p.2)))
                .collect();
            // A series without points keeps its legend entry (e.g. one left off the scale).
            if !band.is_empty() {
                chart
                    .draw_series(std::iter::once(Polygon::new(band, colour.mix(0.2))))
                    .map_err(|e| anyhow!("plot: {e}"))?;
            }
            let line = chart
                .draw_series(LineSeries::new(points.iter().map(|p| (p.0, p.1)), colour.stroke_width(2)))
                .map_err(|e| anyhow!("plot: {e}"))?;
            if text && !label.is_empty() {
                line.label(label.as_str())
                    .legend(move |(x, y)| PathElement::new([(x, y), (x + 20, y)], colour.stroke_width(2)));
                legend = true;
            }
            if markers {
                chart
                    .draw_series(points.iter().map(|p| Circle::new((p.0, p.1), 3, colour.filled())))
                    .map_err(|e| anyhow!("plot: {e}"))?;
            }
        }
        if legend {
            chart
                .configure_series_labels()
                .position(SeriesLabelPosition::LowerRight)
                .background_style(WHITE.mix(0.8))
                .border_style(BLACK)
                .draw()
                .map_err(|e| anyhow!("plot: {e}"))?;
        }
        root.present().map_err(|e| anyhow!("plot: {e}"))?;
    }
    write_png(path, &pixels, w, h)
}

/// What [`latency`] draws, as plain numbers (µs, seconds).
#[derive(Clone, Debug, Default)]
pub struct LatencyFigure {
    pub title: String,
    pub agents: Vec<AgentLatency>,
    /// The round trip over the run, per second over all agents.
    pub seconds: Vec<SecondLatency>,
    /// Seconds at which the learner published weights.
    pub publishes_s: Vec<f64>,
    /// `(t_s, updates)`: the learner's updates in `[t_s, t_s + 1)`.
    pub updates_per_second: Vec<(f64, f64)>,
    /// Seconds at which the learner began a checkpoint.
    pub checkpoints_s: Vec<f64>,
    /// `(start, end)` seconds of the learner's evaluations.
    pub evaluations_s: Vec<(f64, f64)>,
}

/// One agent's round trip: percentiles, and its mean split into parts.
#[derive(Clone, Debug, Default)]
pub struct AgentLatency {
    /// The x-axis label (the agent's index).
    pub label: String,
    pub p50_us: f64,
    pub p90_us: f64,
    pub p99_us: f64,
    /// Means, in the order of [`PARTS`].
    pub mean_parts_us: [f64; 4],
}

/// The parts of a mean round trip, bottom to top of a stacked bar.
pub const PARTS: [&str; 4] = ["observation hop", "inference", "action hop", "waiting"];

/// The round trips that ended in `[t_s, t_s + 1)`.
#[derive(Clone, Copy, Debug, Default)]
pub struct SecondLatency {
    pub t_s: f64,
    pub p50_us: f64,
    pub p99_us: f64,
}

/// The size of [`latency`]'s picture.
pub const LATENCY_SIZE: (u32, u32) = (1500, 1000);

const QUANTILE_COLOURS: [RGBColor; 3] =
    [RGBColor(107, 174, 214), RGBColor(33, 113, 181), RGBColor(8, 48, 107)];
const PART_COLOURS: [RGBColor; 4] =
    [RGBColor(102, 194, 165), RGBColor(252, 141, 98), RGBColor(141, 160, 203), RGBColor(200, 200, 200)];
const UPDATES_COLOUR: RGBColor = RGBColor(116, 196, 118);
const PUBLISH_COLOUR: RGBColor = RGBColor(230, 85, 13);
const CHECKPOINT_COLOUR: RGBColor = RGBColor(136, 65, 157);
const EVALUATION_COLOUR: RGBColor = RGBColor(150, 150, 150);

type Area<'a> = DrawingArea<BitMapBackend<'a>, plotters::coord::Shift>;

fn err<E: std::fmt::Display>(e: E) -> anyhow::Error {
    anyhow!("plot: {e}")
}

/// `12 µs`, `3.4 ms`, `1 s`.
fn fmt_us(v: f64) -> String {
    let (x, unit) = if v >= 1e6 {
        (v / 1e6, "s")
    } else if v >= 1e3 {
        (v / 1e3, "ms")
    } else {
        (v, "µs")
    };
    let digits = if x >= 10.0 || (x - x.round()).abs() < 0.05 { 0 } else { 1 };
    format!("{x:.digits$} {unit}")
}

/// The decades around `values` (10 µs to 10 ms if there are none).
fn log_range(values: impl Iterator<Item = f64>) -> (f64, f64) {
    let (lo, hi) = values
        .filter(|v| *v > 0.0 && v.is_finite())
        .fold((f64::INFINITY, 0f64), |(lo, hi), v| (lo.min(v), hi.max(v)));
    if hi > 0.0 { decades(lo, hi) } else { (10.0, 10_000.0) }
}

/// A tick label: whole numbers without decimals, others with one.
fn tick(v: f64) -> String {
    if (v - v.round()).abs() < 1e-9 { format!("{v:.0}") } else { format!("{v:.1}") }
}

/// The decades `[10^a, 10^b]` around `lo..hi`, at least two, with room under `lo` for a
/// bar to show.
fn decades(lo: f64, hi: f64) -> (f64, f64) {
    let lo = 10f64.powf((lo / 2.0).max(1.0).log10().floor());
    let hi = 10f64.powf(hi.max(lo * 1.01).log10().ceil()).max(lo * 100.0);
    (lo, hi)
}

enum Swatch {
    Bar(RGBColor),
    Line(RGBAColor, u32),
}

/// A panel's caption and, under it, its legend in one row.
fn header(area: &Area, caption: &str, items: &[(&str, Swatch)]) -> Result<()> {
    let caption_style = TextStyle::from(("sans-serif", 21).into_font()).color(&BLACK);
    area.draw_text(caption, &caption_style, (16, 6)).map_err(err)?;
    let style = TextStyle::from(("sans-serif", 17).into_font()).color(&BLACK);
    let (mut x, y) = (16, 38);
    for (label, swatch) in items {
        match swatch {
            Swatch::Bar(c) => area.draw(&Rectangle::new([(x, y), (x + 16, y + 16)], c.filled())),
            Swatch::Line(c, w) => {
                area.draw(&PathElement::new(vec![(x, y + 8), (x + 22, y + 8)], c.stroke_width(*w)))
            }
        }
        .map_err(err)?;
        area.draw_text(label, &style, (x + 28, y)).map_err(err)?;
        x += 28 + area.estimate_text_size(label, &style).map_err(err)?.0 as i32 + 30;
    }
    Ok(())
}

/// Splits off a panel's header strip (caption and legend) when text is drawn.
fn panel<'a>(area: &Area<'a>, text: bool) -> (Area<'a>, Area<'a>) {
    area.split_vertically(if text { 66 } else { 0 })
}

/// The agent whose bars are centred on `x`, if `x` is one.
fn agent_label(agents: &[AgentLatency], x: f64) -> String {
    let i = x.round();
    if (x - i).abs() > 1e-6 || i < 0.0 {
        return String::new();
    }
    agents.get(i as usize).map(|a| a.label.clone()).unwrap_or_default()
}

/// The decision round trip as one figure: per agent, p50/p90/p99 as grouped bars (log
/// scale) and the mean split into observation hop, inference, action hop and waiting as
/// a stacked bar; under them, the round trip over the run (p50 and p99 per second, over
/// all agents) with the learner's weights publishes and updates per second. Written
/// atomically, [`LATENCY_SIZE`] pixels.
pub fn latency(path: &Path, fig: &LatencyFigure) -> Result<()> {
    let (w, h) = LATENCY_SIZE;
    let mut pixels = vec![0u8; (w * h * 3) as usize];
    {
        let text = font_ready();
        let root = BitMapBackend::with_buffer(&mut pixels, (w, h)).into_drawing_area();
        root.fill(&WHITE).map_err(err)?;
        let body =
            if text { root.titled(&fig.title, ("sans-serif", 26)).map_err(err)? } else { root.clone() };
        let (top, bottom) = body.split_vertically(body.dim_in_pixel().1 * 47 / 100);
        let (left, right) = top.split_horizontally(w / 2);
        percentiles_panel(&left, fig, text)?;
        breakdown_panel(&right, fig, text)?;
        timeline_panel(&bottom, fig, text)?;
        root.present().map_err(err)?;
    }
    write_png(path, &pixels, w, h)
}

fn percentiles_panel(area: &Area, fig: &LatencyFigure, text: bool) -> Result<()> {
    let (head, body) = panel(area, text);
    let agents = &fig.agents;
    if text {
        let labels: Vec<String> = ["p50", "p90", "p99"]
            .iter()
            .enumerate()
            .map(|(q, name)| {
                let v = || agents.iter().map(|a| [a.p50_us, a.p90_us, a.p99_us][q]);
                let (lo, hi) = (fmt_us(v().fold(f64::INFINITY, f64::min)), fmt_us(v().fold(0.0, f64::max)));
                match () {
                    _ if agents.is_empty() => name.to_string(),
                    _ if lo == hi => format!("{name} {lo}"),
                    _ => format!("{name} {lo} to {hi}"),
                }
            })
            .collect();
        let items: Vec<(&str, Swatch)> =
            labels.iter().zip(QUANTILE_COLOURS).map(|(l, c)| (l.as_str(), Swatch::Bar(c))).collect();
        header(&head, "Round trip per agent: p50, p90, p99 (log scale)", &items)?;
    }
    let n = agents.len().max(1);
    let (lo, hi) = log_range(agents.iter().flat_map(|a| [a.p50_us, a.p90_us, a.p99_us]));
    let mut chart = ChartBuilder::on(&body)
        .margin(12)
        .margin_right(24)
        .x_label_area_size(if text { 52 } else { 0 })
        .y_label_area_size(if text { 84 } else { 0 })
        .build_cartesian_2d(-0.5f64..(n as f64 - 0.5), (lo..hi).log_scale())
        .map_err(err)?;
    if text {
        let xf = |x: &f64| agent_label(agents, *x);
        let yf = |y: &f64| fmt_us(*y);
        chart
            .configure_mesh()
            .disable_x_mesh()
            .y_max_light_lines(0)
            .bold_line_style(BLACK.mix(0.12))
            .x_labels(n + 1)
            .x_label_formatter(&xf)
            .y_label_formatter(&yf)
            .x_desc("agent")
            .y_desc("round trip")
            .label_style(("sans-serif", 16))
            .axis_desc_style(("sans-serif", 17))
            .draw()
            .map_err(err)?;
    }
    let width = 0.8 / 3.0;
    for (i, a) in agents.iter().enumerate() {
        for (q, v) in [a.p50_us, a.p90_us, a.p99_us].into_iter().enumerate() {
            let x0 = i as f64 - 0.4 + q as f64 * width;
            chart
                .draw_series(std::iter::once(Rectangle::new(
                    [(x0 + 0.01, lo), (x0 + width - 0.01, v.clamp(lo, hi))],
                    QUANTILE_COLOURS[q].filled(),
                )))
                .map_err(err)?;
        }
    }
    Ok(())
}

fn breakdown_panel(area: &Area, fig: &LatencyFigure, text: bool) -> Result<()> {
    let (head, body) = panel(area, text);
    if text {
        let items: Vec<(&str, Swatch)> =
            PARTS.iter().zip(PART_COLOURS).map(|(p, c)| (*p, Swatch::Bar(c))).collect();
        header(&head, "Mean round trip per agent, split into its parts", &items)?;
    }
    let agents = &fig.agents;
    let n = agents.len().max(1);
    let total = |a: &AgentLatency| a.mean_parts_us.iter().map(|v| v.max(0.0)).sum::<f64>();
    let hi = agents.iter().map(total).fold(1.0, f64::max) * 1.15;
    let mut chart = ChartBuilder::on(&body)
        .margin(12)
        .margin_right(24)
        .x_label_area_size(if text { 52 } else { 0 })
        .y_label_area_size(if text { 84 } else { 0 })
        .build_cartesian_2d(-0.5f64..(n as f64 - 0.5), 0f64..hi)
        .map_err(err)?;
    if text {
        let xf = |x: &f64| agent_label(agents, *x);
        let yf = |y: &f64| fmt_us(*y);
        chart
            .configure_mesh()
            .disable_x_mesh()
            .y_max_light_lines(1)
            .bold_line_style(BLACK.mix(0.12))
            .light_line_style(BLACK.mix(0.04))
            .x_labels(n + 1)
            .x_label_formatter(&xf)
            .y_label_formatter(&yf)
            .x_desc("agent")
            .y_desc("mean round trip")
            .label_style(("sans-serif", 16))
            .axis_desc_style(("sans-serif", 17))
            .draw()
            .map_err(err)?;
    }
    for (i, a) in agents.iter().enumerate() {
        let mut y = 0.0;
        for (v, c) in a.mean_parts_us.iter().zip(PART_COLOURS) {
            let top = y + v.max(0.0);
            chart
                .draw_series(std::iter::once(Rectangle::new(
                    [(i as f64 - 0.3, y), (i as f64 + 0.3, top)],
                    c.filled(),
                )))
                .map_err(err)?;
            y = top;
        }
        if text && n <= 12 {
            let style = TextStyle::from(("sans-serif", 15).into_font())
                .color(&BLACK)
                .pos(Pos::new(HPos::Center, VPos::Bottom));
            chart
                .draw_series(std::iter::once(Text::new(fmt_us(y), (i as f64, y + hi * 0.01), style)))
                .map_err(err)?;
        }
    }
    Ok(())
}

fn timeline_panel(area: &Area, fig: &LatencyFigure, text: bool) -> Result<()> {
    let (head, body) = panel(area, text);
    if text {
        let mut items = vec![
            ("p50", Swatch::Line(QUANTILE_COLOURS[1].to_rgba(), 3)),
            ("p99", Swatch::Line(QUANTILE_COLOURS[2].to_rgba(), 3)),
            ("weights publish", Swatch::Line(PUBLISH_COLOUR.mix(0.8), 2)),
        ];
        if !fig.checkpoints_s.is_empty() {
            items.push(("checkpoint", Swatch::Line(CHECKPOINT_COLOUR.mix(0.8), 3)));
        }
        if !fig.evaluations_s.is_empty() {
            items.push(("evaluation", Swatch::Bar(EVALUATION_COLOUR)));
        }
        items.push(("learner updates per second (right axis)", Swatch::Bar(UPDATES_COLOUR)));
        header(&head, "Round trip over the run: p50 and p99 of each second, all agents together", &items)?;
    }
    let secs = &fig.seconds;
    let t_max = secs
        .iter()
        .map(|s| s.t_s + 1.0)
        .chain(fig.updates_per_second.iter().map(|u| u.0 + 1.0))
        .chain(fig.publishes_s.iter().copied())
        .chain(fig.checkpoints_s.iter().copied())
        .chain(fig.evaluations_s.iter().map(|e| e.1))
        .fold(10.0, f64::max);
    let (lo, hi) = log_range(secs.iter().flat_map(|s| [s.p50_us, s.p99_us]));
    let u_max = fig.updates_per_second.iter().map(|u| u.1).fold(10.0, f64::max) * 1.1;
    let mut chart = ChartBuilder::on(&body)
        .margin(12)
        .x_label_area_size(if text { 52 } else { 0 })
        .y_label_area_size(if text { 84 } else { 0 })
        .right_y_label_area_size(if text { 84 } else { 0 })
        .build_cartesian_2d(0f64..t_max, (lo..hi).log_scale())
        .map_err(err)?
        .set_secondary_coord(0f64..t_max, 0f64..u_max);
    if text {
        let yf = |y: &f64| fmt_us(*y);
        let tf = |t: &f64| tick(*t);
        chart
            .configure_mesh()
            .disable_x_mesh()
            .y_max_light_lines(0)
            .bold_line_style(BLACK.mix(0.12))
            .x_label_formatter(&tf)
            .y_label_formatter(&yf)
            .x_desc("time since the run's first recorded event (s)")
            .y_desc("round trip")
            .label_style(("sans-serif", 16))
            .axis_desc_style(("sans-serif", 17))
            .draw()
            .map_err(err)?;
        let uf = |u: &f64| tick(*u);
        chart
            .configure_secondary_axes()
            .y_label_formatter(&uf)
            .y_desc("learner updates per second")
            .label_style(("sans-serif", 16))
            .axis_desc_style(("sans-serif", 17))
            .draw()
            .map_err(err)?;
    }
    chart
        .draw_series(fig.evaluations_s.iter().map(|&(a, b)| {
            Rectangle::new([(a, lo), (b.max(a + t_max * 0.002), hi)], EVALUATION_COLOUR.mix(0.3).filled())
        }))
        .map_err(err)?;
    chart
        .draw_secondary_series(
            fig.updates_per_second
                .iter()
                .map(|&(t, u)| Rectangle::new([(t, 0.0), (t + 1.0, u)], UPDATES_COLOUR.mix(0.3).filled())),
        )
        .map_err(err)?;
    let vertical = |t: f64, style: ShapeStyle| PathElement::new(vec![(t, lo), (t, hi)], style);
    chart
        .draw_series(fig.publishes_s.iter().map(|&t| vertical(t, PUBLISH_COLOUR.mix(0.7).stroke_width(1))))
        .map_err(err)?;
    chart
        .draw_series(
            fig.checkpoints_s.iter().map(|&t| vertical(t, CHECKPOINT_COLOUR.mix(0.8).stroke_width(3))),
        )
        .map_err(err)?;
    // A line per run of consecutive seconds: a second without round trips breaks it.
    for run in secs.chunk_by(|a, b| b.t_s - a.t_s <= 1.0 + 1e-9) {
        for (q, colour) in [(0, QUANTILE_COLOURS[1]), (1, QUANTILE_COLOURS[2])] {
            let point = |s: &SecondLatency| (s.t_s + 0.5, [s.p50_us, s.p99_us][q].clamp(lo, hi));
            chart.draw_series(LineSeries::new(run.iter().map(point), colour.stroke_width(3))).map_err(err)?;
            if run.len() == 1 {
                chart
                    .draw_series(run.iter().map(|s| Circle::new(point(s), 3, colour.filled())))
                    .map_err(err)?;
            }
        }
    }
    if text && secs.is_empty() {
        let style = TextStyle::from(("sans-serif", 20).into_font()).color(&BLACK);
        body.draw_text(
            "no timeline recorded (no online steps, or a run from before timelines)",
            &style,
            (120, 60),
        )
        .map_err(err)?;
    }
    Ok(())
}

fn write_png(path: &Path, pixels: &[u8], w: u32, h: u32) -> Result<()> {
    let mut png = Vec::new();
    {
        let mut enc = png::Encoder::new(&mut png, w, h);
        enc.set_color(png::ColorType::Rgb);
        enc.set_depth(png::BitDepth::Eight);
        let mut writer = enc.write_header()?;
        writer.write_image_data(pixels)?;
    }
    crate::fsutil::atomic_write(path, &png)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn size_of_png(path: &Path) -> (u32, u32) {
        let decoder = png::Decoder::new(std::fs::File::open(path).unwrap());
        let reader = decoder.read_info().unwrap();
        let info = reader.info();
        (info.width, info.height)
    }

    #[test]
    fn latency_figure_is_written_from_plain_data() {
        let dir = tempfile::tempdir().unwrap();
        let agents = (0..3)
            .map(|i| AgentLatency {
                label: i.to_string(),
                p50_us: 130.0 + i as f64,
                p90_us: 2100.0,
                p99_us: 9000.0,
                mean_parts_us: [20.0, 60.0, 30.0, 5.0],
            })
            .collect();
        let seconds = (0..20)
            .filter(|t| *t != 7)
            .map(|t| SecondLatency {
                t_s: t as f64,
                p50_us: 140.0,
                p99_us: if t == 12 { 20_000.0 } else { 900.0 },
            })
            .collect();
        let fig = LatencyFigure {
            title: "decision latency".into(),
            agents,
            seconds,
            publishes_s: vec![1.5, 6.2, 12.3],
            updates_per_second: (0..20).map(|t| (t as f64, 50.0 + t as f64)).collect(),
            checkpoints_s: vec![12.1],
            evaluations_s: vec![(15.0, 17.5)],
        };
        let path = dir.path().join("latency.png");
        latency(&path, &fig).unwrap();
        assert_eq!(size_of_png(&path), LATENCY_SIZE);
        // A run without a timeline (or agents) still draws.
        let empty = dir.path().join("empty.png");
        latency(&empty, &LatencyFigure { title: "none".into(), ..Default::default() }).unwrap();
        assert_eq!(size_of_png(&empty), LATENCY_SIZE);
    }

    #[test]
    fn microseconds_read_with_their_unit() {
        assert_eq!(fmt_us(140.0), "140 µs");
        assert_eq!(fmt_us(2100.0), "2.1 ms");
        assert_eq!(fmt_us(10_000.0), "10 ms");
        assert_eq!(fmt_us(1e6), "1 s");
        assert_eq!(decades(130.0, 2100.0), (10.0, 10_000.0));
        assert_eq!(decades(900.0, 950.0), (100.0, 10_000.0));
        assert_eq!(log_range([0.0, 130.0, 2100.0].into_iter()), (10.0, 10_000.0));
        assert_eq!(log_range(std::iter::empty()), (10.0, 10_000.0));
        assert_eq!((tick(20.0), tick(2.5)), ("20".to_string(), "2.5".to_string()));
    }
}
