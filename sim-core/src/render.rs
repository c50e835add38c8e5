//! Figures of one episode like the paper's Figures 10–12: the arena with obstacles, their
//! paths, the robot's path, start and goal; the four sector signals; the actions and
//! velocities over time. Written as PNG and SVG with an embedded font (DejaVu Sans), so it
//! needs no system font libraries.

use plotters::coord::Shift;
use plotters::prelude::*;
use std::path::{Path, PathBuf};
use std::sync::Once;

use crate::episode::Trace;
use crate::geometry::Vec2;

/// Why a figure could not be written.
#[derive(Debug, thiserror::Error)]
#[error("render: {0}")]
pub struct RenderError(String);

const ROBOT: RGBColor = RGBColor(31, 119, 180);
const STATIC: RGBColor = RGBColor(214, 39, 40);
const DYNAMIC: RGBColor = RGBColor(44, 160, 44);
const GOAL: RGBColor = RGBColor(255, 127, 14);
const SERIES: [RGBColor; 4] = [
    RGBColor(31, 119, 180),
    RGBColor(255, 127, 14),
    RGBColor(44, 160, 44),
    RGBColor(214, 39, 40),
];

/// Registers the embedded DejaVu Sans as plotters' `sans-serif` (once per process), so
/// figures need no system fonts.
pub fn register_font() {
    static ONCE: Once = Once::new();
    ONCE.call_once(|| {
        // The bytes are DejaVu Sans from the `dejavu` crate: a valid font by construction.
        let _ = plotters::style::register_font(
            "sans-serif",
            FontStyle::Normal,
            dejavu::sans::regular(),
        );
    });
}

fn circle_points(c: Vec2, r: f32) -> Vec<(f32, f32)> {
    (0..=48)
        .map(|i| {
            let a = i as f32 / 48.0 * std::f32::consts::TAU;
            (c.x + r * a.cos(), c.y + r * a.sin())
        })
        .collect()
}

type DrawResult<DB> = Result<(), DrawingAreaErrorKind<<DB as DrawingBackend>::ErrorType>>;

fn draw_arena<DB: DrawingBackend>(
    area: &DrawingArea<DB, Shift>,
    t: &Trace,
    half: f32,
    obstacle_r: f32,
    body_r: f32,
    title: &str,
) -> DrawResult<DB> {
    let mut chart = ChartBuilder::on(area)
        .caption(title, ("sans-serif", 22))
        .margin(12)
        .x_label_area_size(36)
        .y_label_area_size(44)
        .build_cartesian_2d(-half..half, -half..half)?;
    chart
        .configure_mesh()
        .x_desc("x (m)")
        .y_desc("y (m)")
        .light_line_style(WHITE.mix(0.0))
        .draw()?;
    for s in &t.statics {
        chart.draw_series(std::iter::once(Polygon::new(
            circle_points(*s, obstacle_r),
            STATIC.filled(),
        )))?;
    }
    let n_dyn = t.dynamic_start.len();
    for j in 0..n_dyn {
        let path: Vec<(f32, f32)> = std::iter::once(t.dynamic_start[j])
            .chain(t.steps.iter().map(|s| s.dynamic[j]))
            .map(|p| (p.x, p.y))
            .collect();
        chart.draw_series(LineSeries::new(path, DYNAMIC.mix(0.5).stroke_width(1)))?;
        let end = t.steps.last().map_or(t.dynamic_start[j], |s| s.dynamic[j]);
        chart.draw_series(std::iter::once(PathElement::new(
            circle_points(t.dynamic_start[j], obstacle_r),
            DYNAMIC.mix(0.5),
        )))?;
        chart.draw_series(std::iter::once(Polygon::new(
            circle_points(end, obstacle_r),
            DYNAMIC.filled(),
        )))?;
    }
    chart
        .draw_series(std::iter::once(PathElement::new(
            circle_points(t.goal, 0.2),
            GOAL.stroke_width(2),
        )))?
        .label("goal (arrival radius)")
        .legend(|(x, y)| Circle::new((x + 8, y), 5, GOAL.stroke_width(2)));
    let path: Vec<(f32, f32)> = std::iter::once((t.start.x, t.start.y))
        .chain(t.steps.iter().map(|s| (s.pose.x, s.pose.y)))
        .collect();
    chart
        .draw_series(LineSeries::new(path, ROBOT.stroke_width(2)))?
        .label("robot path")
        .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 16, y)], ROBOT.stroke_width(2)));
    let heading = |p: (f32, f32), h: f32| vec![p, (p.0 + 0.3 * h.cos(), p.1 + 0.3 * h.sin())];
    chart.draw_series(std::iter::once(PathElement::new(
        circle_points(t.start.position(), body_r),
        ROBOT,
    )))?;
    chart.draw_series(std::iter::once(PathElement::new(
        heading((t.start.x, t.start.y), t.start.heading),
        ROBOT,
    )))?;
    if let Some(last) = t.steps.last() {
        chart.draw_series(std::iter::once(Polygon::new(
            circle_points(last.pose.position(), body_r),
            ROBOT.mix(0.6).filled(),
        )))?;
    }
    chart
        .configure_series_labels()
        .background_style(WHITE.mix(0.8))
        .border_style(BLACK)
        .label_font(("sans-serif", 14))
        .draw()?;
    Ok(())
}

fn draw_traces<DB: DrawingBackend>(
    area: &DrawingArea<DB, Shift>,
    caption: &str,
    y_desc: &str,
    times: &[f32],
    series: &[(&str, Vec<f32>)],
    y_range: (f32, f32),
) -> DrawResult<DB> {
    let t_max = times.last().copied().unwrap_or(1.0).max(1e-3);
    let mut chart = ChartBuilder::on(area)
        .caption(caption, ("sans-serif", 18))
        .margin(8)
        .x_label_area_size(32)
        .y_label_area_size(52)
        .build_cartesian_2d(0.0..t_max, y_range.0..y_range.1)?;
    chart
        .configure_mesh()
        .x_desc("time (s)")
        .y_desc(y_desc)
        .draw()?;
    for (i, (name, ys)) in series.iter().enumerate() {
        let color = SERIES[i % SERIES.len()];
        chart
            .draw_series(LineSeries::new(
                times.iter().copied().zip(ys.iter().copied()),
                color.stroke_width(2),
            ))?
            .label(*name)
            .legend(move |(x, y)| {
                PathElement::new(vec![(x, y), (x + 16, y)], color.stroke_width(2))
            });
    }
    chart
        .configure_series_labels()
        .background_style(WHITE.mix(0.8))
        .border_style(BLACK)
        .label_font(("sans-serif", 13))
        .draw()?;
    Ok(())
}

/// Geometry the figure needs that a trace does not carry (m).
#[derive(Clone, Copy, Debug)]
pub struct FigureGeometry {
    /// Half the arena side (m).
    pub arena_half_size: f32,
    /// Obstacle radius (m).
    pub obstacle_radius: f32,
    /// Robot body radius (m).
    pub body_radius: f32,
    /// LiDAR saturation (m): the sensor plot's upper bound.
    pub saturation: f32,
}

impl FigureGeometry {
    /// The geometry of `world`.
    pub fn of(world: &crate::config::WorldConfig) -> Self {
        Self {
            arena_half_size: world.arena_half_size,
            obstacle_radius: world.obstacles.radius,
            body_radius: world.robot.body_radius,
            saturation: world.lidar.saturation,
        }
    }
}

fn draw_figure<DB: DrawingBackend>(
    root: DrawingArea<DB, Shift>,
    t: &Trace,
    g: &FigureGeometry,
    title: &str,
) -> DrawResult<DB> {
    root.fill(&WHITE)?;
    let (left, right) = root.split_horizontally(900);
    draw_arena(
        &left,
        t,
        g.arena_half_size,
        g.obstacle_radius,
        g.body_radius,
        title,
    )?;
    let panels = right.split_evenly((3, 1));
    let times: Vec<f32> = (1..=t.steps.len()).map(|k| k as f32 * t.dt).collect();
    let col =
        |f: &dyn Fn(&crate::episode::TraceStep) -> f32| t.steps.iter().map(f).collect::<Vec<f32>>();
    let sensors: Vec<(&str, Vec<f32>)> = [
        "Sensor1 (rear-left)",
        "Sensor2 (front-left)",
        "Sensor3 (front-right)",
        "Sensor4 (rear-right)",
    ]
    .into_iter()
    .enumerate()
    .map(|(i, name)| (name, col(&|s| s.info.state[7 + i])))
    .collect();
    draw_traces(
        &panels[0],
        "Sensor signals (Figure 11)",
        "m",
        &times,
        &sensors,
        (0.0, g.saturation * 1.05),
    )?;
    let k = t.action_scale;
    let actions = [
        ("ΔVx (m/s)", col(&|s| s.action[0] * k)),
        ("ΔWz (rad/s)", col(&|s| s.action[1] * k)),
    ];
    draw_traces(
        &panels[1],
        "Actions (Figure 12)",
        "per step",
        &times,
        &actions,
        (-1.1 * k, 1.1 * k),
    )?;
    let vmax = t
        .steps
        .iter()
        .map(|s| s.info.state[5].abs().max(s.info.state[6].abs()))
        .fold(0.2f32, f32::max);
    let velocities = [
        ("Vx (m/s)", col(&|s| s.info.state[5])),
        ("Wz (rad/s)", col(&|s| s.info.state[6])),
    ];
    draw_traces(
        &panels[2],
        "Velocities (Figure 12)",
        "m/s, rad/s",
        &times,
        &velocities,
        (-1.1 * vmax, 1.1 * vmax),
    )?;
    root.present()?;
    Ok(())
}

/// Writes `<stem>.png` and `<stem>.svg` (1600 × 900) of `trace`; returns both paths.
pub fn render_episode(
    trace: &Trace,
    geometry: &FigureGeometry,
    title: &str,
    stem: &Path,
) -> Result<(PathBuf, PathBuf), RenderError> {
    register_font();
    let png = stem.with_extension("png");
    let svg = stem.with_extension("svg");
    if let Some(dir) = stem.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir)
            .map_err(|e| RenderError(format!("cannot create {}: {e}", dir.display())))?;
    }
    draw_figure(
        BitMapBackend::new(&png, (1600, 900)).into_drawing_area(),
        trace,
        geometry,
        title,
    )
    .map_err(|e| RenderError(format!("{}: {e}", png.display())))?;
    draw_figure(
        SVGBackend::new(&svg, (1600, 900)).into_drawing_area(),
        trace,
        geometry,
        title,
    )
    .map_err(|e| RenderError(format!("{}: {e}", svg.display())))?;
    Ok((png, svg))
}
