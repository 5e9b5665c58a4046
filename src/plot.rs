//! PNG plots (plotters, bitmap backend). Text is drawn with DejaVu Sans when the system
//! has it (Debian's fonts-dejavu-core); without it the plot keeps its lines and axes.
use anyhow::{Result, anyhow};
use plotters::prelude::*;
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
    draw_curves(path, (800, 500), title, x_label, &[(String::new(), points.to_vec())], switch, true)
}

/// One labelled learning curve: points `(x, mean, std)`.
pub type Curve = (String, Vec<(f64, f64, f64)>);

/// Several learning curves on one chart, each with a band of ± std, in the palette's
/// colours, with a legend; written atomically.
pub fn curves(path: &Path, title: &str, x_label: &str, series: &[Curve]) -> Result<()> {
    draw_curves(path, (900, 560), title, x_label, series, None, false)
}

/// The chart both of the above draw: series (a blue one alone, else the palette's) with
/// bands, optional point markers, an optional labelled vertical line, a legend of the
/// labelled series and the line.
fn draw_curves(
    path: &Path,
    (w, h): (u32, u32),
    title: &str,
    x_label: &str,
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
            mesh.x_desc(x_label).y_desc("evaluation return");
        } else {
            mesh.disable_x_axis().disable_y_axis();
        }
        mesh.draw().map_err(|e| anyhow!("plot: {e}"))?;
        let mut legend = false;
        if let Some((x, label)) = switch {
            let line = chart
                .draw_series(LineSeries::new([(x, lo - pad), (x, hi + pad)], BLACK.mix(0.5).stroke_width(1)))
                .map_err(|e| anyhow!("plot: {e}"))?;
            if text {
                line.label(label).legend(|(x, y)| PathElement::new([(x, y), (x + 20, y)], BLACK.mix(0.5)));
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
            chart
                .draw_series(std::iter::once(Polygon::new(band, colour.mix(0.2))))
                .map_err(|e| anyhow!("plot: {e}"))?;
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

/// Per-agent decision round trip (p50, p90, p99 in µs, log scale), written atomically.
pub fn latency(path: &Path, title: &str, agents: &[(String, [f64; 3])]) -> Result<()> {
    let (w, h) = (800u32, 500u32);
    let mut pixels = vec![0u8; (w * h * 3) as usize];
    {
        let text = font_ready();
        let root = BitMapBackend::with_buffer(&mut pixels, (w, h)).into_drawing_area();
        root.fill(&WHITE).map_err(|e| anyhow!("plot: {e}"))?;
        let hi = agents.iter().flat_map(|(_, q)| q.iter().copied()).fold(1.0, f64::max) * 2.0;
        let mut builder = ChartBuilder::on(&root);
        builder.margin(20).x_label_area_size(if text { 40 } else { 5 }).y_label_area_size(if text {
            60
        } else {
            5
        });
        if text {
            builder.caption(title, ("sans-serif", 22));
        }
        let n = agents.len().max(1) as f64;
        let mut chart = builder
            .build_cartesian_2d(-0.5f64..(n - 0.5), (1.0f64..hi).log_scale())
            .map_err(|e| anyhow!("plot: {e}"))?;
        let mut mesh = chart.configure_mesh();
        if text {
            mesh.x_desc("agent").y_desc("decision round trip (µs)").x_labels(agents.len().max(1));
        } else {
            mesh.disable_x_axis().disable_y_axis();
        }
        mesh.draw().map_err(|e| anyhow!("plot: {e}"))?;
        for (q, color) in [(0usize, BLUE), (1, GREEN), (2, RED)] {
            chart
                .draw_series(LineSeries::new(
                    agents.iter().enumerate().map(|(i, (_, v))| (i as f64, v[q].max(1.0))),
                    color.stroke_width(2),
                ))
                .map_err(|e| anyhow!("plot: {e}"))?;
            chart
                .draw_series(
                    agents
                        .iter()
                        .enumerate()
                        .map(|(i, (_, v))| Circle::new((i as f64, v[q].max(1.0)), 4, color.filled())),
                )
                .map_err(|e| anyhow!("plot: {e}"))?;
        }
        root.present().map_err(|e| anyhow!("plot: {e}"))?;
    }
    write_png(path, &pixels, w, h)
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
