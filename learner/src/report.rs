//! Training curves like the paper's Figures 5–8, from a run directory's `episodes.csv`.
//!
//! Every curve is over the last 100 episodes, as the paper's are: Figure 5 the episodic
//! return and its moving average, Figure 6 the arrival rate, Figure 7 the crash rate and
//! Figure 8 the score, arrival rate minus crash rate (percentage points).

use plotters::prelude::*;
use std::path::{Path, PathBuf};

/// One row of `episodes.csv`: the fields the curves need.
#[derive(Clone, Debug, PartialEq)]
pub struct EpisodeRow {
    /// "arrived", "crashed" or "timeout".
    pub outcome: String,
    /// Return of the training reward.
    pub episode_return: f64,
}

/// The four curves, one value per episode.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Curves {
    /// Episodic return (Figure 5, thin).
    pub returns: Vec<f64>,
    /// Mean return of the last ≤ 100 episodes (Figure 5, thick).
    pub average_return: Vec<f64>,
    /// Arrivals among the last ≤ 100 episodes, % (Figure 6).
    pub arrival_rate: Vec<f64>,
    /// Crashes among the last ≤ 100 episodes, % (Figure 7).
    pub crash_rate: Vec<f64>,
    /// Arrival rate − crash rate, percentage points (Figure 8).
    pub score: Vec<f64>,
}

/// Why a report could not be made.
#[derive(Debug, thiserror::Error)]
pub enum ReportError {
    /// `episodes.csv` could not be read.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The cause.
        source: std::io::Error,
    },
    /// A line of `episodes.csv` is not what `learner train` writes.
    #[error("{path}, line {line}: {reason}")]
    Parse {
        /// The file.
        path: PathBuf,
        /// 1-based line number.
        line: usize,
        /// What is wrong.
        reason: String,
    },
    /// Plotting failed.
    #[error("plotting {path}: {reason}")]
    Plot {
        /// The figure.
        path: PathBuf,
        /// The cause.
        reason: String,
    },
}

/// Reads a run's `episodes.csv` (header `episode,env,outcome,crash_cause,return,…`).
pub fn read_episodes(path: &Path) -> Result<Vec<EpisodeRow>, ReportError> {
    let text = std::fs::read_to_string(path).map_err(|source| ReportError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    let parse = |line: usize, reason: String| ReportError::Parse {
        path: path.to_path_buf(),
        line,
        reason,
    };
    let mut lines = text.lines().enumerate();
    let header: Vec<&str> = match lines.next() {
        Some((_, h)) => h.split(',').collect(),
        None => return Err(parse(1, "empty file, expected a header".into())),
    };
    let column = |name: &str| {
        header
            .iter()
            .position(|h| *h == name)
            .ok_or_else(|| parse(1, format!("no `{name}` column")))
    };
    let (outcome, ret) = (column("outcome")?, column("return")?);
    let mut rows = Vec::new();
    for (i, line) in lines {
        let fields: Vec<&str> = line.split(',').collect();
        if fields.len() != header.len() {
            return Err(parse(
                i + 1,
                format!("{} fields, the header has {}", fields.len(), header.len()),
            ));
        }
        let o = fields[outcome];
        if !matches!(o, "arrived" | "crashed" | "timeout") {
            return Err(parse(i + 1, format!("unknown outcome `{o}`")));
        }
        let r: f64 = fields[ret]
            .parse()
            .map_err(|_| parse(i + 1, format!("return `{}` is not a number", fields[ret])))?;
        rows.push(EpisodeRow {
            outcome: o.to_string(),
            episode_return: r,
        });
    }
    Ok(rows)
}

impl Curves {
    /// The curves of `episodes` over a moving window of `window` episodes.
    pub fn of(episodes: &[EpisodeRow], window: usize) -> Self {
        let mut c = Curves::default();
        let window = window.max(1);
        for end in 1..=episodes.len() {
            let last = &episodes[end.saturating_sub(window)..end];
            let n = last.len() as f64;
            let share = |o: &str| 100.0 * last.iter().filter(|e| e.outcome == o).count() as f64 / n;
            let (arrived, crashed) = (share("arrived"), share("crashed"));
            c.returns.push(episodes[end - 1].episode_return);
            c.average_return
                .push(last.iter().map(|e| e.episode_return).sum::<f64>() / n);
            c.arrival_rate.push(arrived);
            c.crash_rate.push(crashed);
            c.score.push(arrived - crashed);
        }
        c
    }
}

pub(crate) type Series<'a> = (&'a str, &'a [f64], RGBColor, u32);

/// A line chart of `series` over episodes, written to `path` (PNG).
pub(crate) fn line_plot(
    path: &Path,
    title: &str,
    y_desc: &str,
    series: &[Series],
) -> Result<(), ReportError> {
    line_panels(path, title, y_desc, &[("", series.to_vec())], (1200, 700))
}

/// One figure of `panels` side by side (two columns from two panels on), each a captioned
/// [`line_plot`] of its series over episodes, with its own legend, under one `title`.
pub(crate) fn line_panels(
    path: &Path,
    title: &str,
    y_desc: &str,
    panels: &[(&str, Vec<Series>)],
    size: (u32, u32),
) -> Result<(), ReportError> {
    let err = |e: String| ReportError::Plot {
        path: path.to_path_buf(),
        reason: e,
    };
    let root = BitMapBackend::new(path, size).into_drawing_area();
    root.fill(&WHITE).map_err(|e| err(e.to_string()))?;
    let body = root
        .titled(title, ("sans-serif", 26))
        .map_err(|e| err(e.to_string()))?;
    let cols = if panels.len() > 1 { 2 } else { 1 };
    let rows = panels.len().div_ceil(cols).max(1);
    for ((caption, series), area) in panels.iter().zip(body.split_evenly((rows, cols))) {
        draw_lines(&area, caption, y_desc, series).map_err(err)?;
    }
    root.present().map_err(|e| err(e.to_string()))
}

fn draw_lines<DB: DrawingBackend>(
    area: &DrawingArea<DB, plotters::coord::Shift>,
    caption: &str,
    y_desc: &str,
    series: &[Series],
) -> Result<(), String> {
    let n = series.iter().map(|s| s.1.len()).max().unwrap_or(0).max(2);
    let (lo, hi) = series
        .iter()
        .flat_map(|s| s.1.iter().copied())
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), v| {
            (a.min(v), b.max(v))
        });
    let (lo, hi) = if lo.is_finite() && hi > lo {
        let pad = 0.05 * (hi - lo);
        (lo - pad, hi + pad)
    } else {
        (lo.min(0.0) - 1.0, hi.max(0.0) + 1.0)
    };
    let mut chart = ChartBuilder::on(area)
        .caption(caption, ("sans-serif", 20))
        .margin(20)
        .x_label_area_size(50)
        .y_label_area_size(70)
        .build_cartesian_2d(1f64..n as f64, lo..hi)
        .map_err(|e| e.to_string())?;
    chart
        .configure_mesh()
        .x_desc("episode")
        .y_desc(y_desc)
        .x_label_formatter(&|x| format!("{x:.0}"))
        .y_label_formatter(&|y| format!("{y:.0}"))
        .label_style(("sans-serif", 16))
        .draw()
        .map_err(|e| e.to_string())?;
    for &(name, ys, color, width) in series {
        let drawn = chart
            .draw_series(LineSeries::new(
                ys.iter().enumerate().map(|(i, y)| (i as f64 + 1.0, *y)),
                color.stroke_width(width),
            ))
            .map_err(|e| e.to_string())?;
        // An unnamed series (a band's edge) stays out of the legend.
        if !name.is_empty() {
            drawn.label(name).legend(move |(x, y)| {
                PathElement::new(vec![(x, y), (x + 20, y)], color.stroke_width(3))
            });
        }
    }
    chart
        .configure_series_labels()
        .position(SeriesLabelPosition::LowerRight)
        .background_style(WHITE.mix(0.8))
        .border_style(BLACK)
        .label_font(("sans-serif", 16))
        .draw()
        .map_err(|e| e.to_string())
}

/// Writes Figures 5–8 of `curves` as PNGs into `dir`; returns their paths.
pub fn plot(curves: &Curves, dir: &Path, label: &str) -> Result<Vec<PathBuf>, ReportError> {
    sim_core::render::register_font();
    std::fs::create_dir_all(dir).map_err(|source| ReportError::Io {
        path: dir.to_path_buf(),
        source,
    })?;
    let blue = RGBColor(31, 119, 180);
    let faint = RGBColor(170, 200, 225);
    let figures: [(&str, String, &str, Vec<Series>); 4] = [
        (
            "fig5_reward.png",
            format!("Figure 5 — episodic and average reward ({label})"),
            "return",
            vec![
                ("episodic", &curves.returns, faint, 1),
                ("average of last 100", &curves.average_return, blue, 3),
            ],
        ),
        (
            "fig6_arrival_rate.png",
            format!("Figure 6 — arrival rate, last 100 episodes ({label})"),
            "arrived (%)",
            vec![(
                "arrival rate",
                &curves.arrival_rate,
                RGBColor(44, 160, 44),
                3,
            )],
        ),
        (
            "fig7_crash_rate.png",
            format!("Figure 7 — crash rate, last 100 episodes ({label})"),
            "crashed (%)",
            vec![("crash rate", &curves.crash_rate, RGBColor(214, 39, 40), 3)],
        ),
        (
            "fig8_score.png",
            format!("Figure 8 — score = arrival rate − crash rate ({label})"),
            "score (percentage points)",
            vec![("score", &curves.score, blue, 3)],
        ),
    ];
    let mut out = Vec::new();
    for (file, title, y, series) in figures {
        let path = dir.join(file);
        line_plot(&path, &title, y, &series)?;
        out.push(path);
    }
    Ok(out)
}

/// The paper's Table 4 (fuzzy reward, 1000 training episodes): arrival % per environment.
pub const PAPER_ARRIVAL: [u32; 4] = [100, 100, 100, 91];
/// The paper's Table 4 crash % per environment (only Env 4 reports crashes).
pub const PAPER_CRASH: [u32; 4] = [0, 0, 0, 7];

/// One row of the paper's Table 3: a reward in one environment, trained for 1 000 episodes.
/// Counts are [C, A, S] (crashes, arrivals, A − C) as the paper prints them.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct PaperTable3Row {
    /// Environment 1–4.
    pub env: u8,
    /// The classic reward's (α1, α2, α3); None for the fuzzy reward.
    pub alpha: Option<[f32; 3]>,
    /// Over all 1 000 training episodes.
    pub all: [i32; 3],
    /// Over the last 100.
    pub last: [i32; 3],
    /// The best 100-episode window.
    pub best: [i32; 3],
}

/// The paper's Table 3 (its Env-2 fuzzy row prints S = 644 for A − C = 664; kept as printed).
#[rustfmt::skip]
pub const PAPER_TABLE3: [PaperTable3Row; 32] = [
    PaperTable3Row { env: 1, alpha: Some([6.0, 20.0, 15.0]), all: [249, 614, 365], last: [13, 73, 60], best: [7, 93, 86] },
    PaperTable3Row { env: 1, alpha: Some([10.0, 20.0, 15.0]), all: [253, 672, 419], last: [17, 75, 58], best: [2, 94, 92] },
    PaperTable3Row { env: 1, alpha: Some([8.0, 15.0, 15.0]), all: [244, 591, 347], last: [2, 88, 86], best: [2, 94, 92] },
    PaperTable3Row { env: 1, alpha: Some([8.0, 25.0, 15.0]), all: [327, 406, 79], last: [10, 81, 71], best: [7, 88, 81] },
    PaperTable3Row { env: 1, alpha: Some([8.0, 20.0, 12.0]), all: [183, 682, 499], last: [10, 89, 79], best: [7, 92, 85] },
    PaperTable3Row { env: 1, alpha: Some([8.0, 20.0, 18.0]), all: [198, 717, 519], last: [11, 89, 78], best: [2, 94, 92] },
    PaperTable3Row { env: 1, alpha: Some([8.0, 20.0, 15.0]), all: [214, 658, 444], last: [14, 80, 66], best: [5, 92, 87] },
    PaperTable3Row { env: 1, alpha: None, all: [110, 748, 638], last: [1, 99, 98], best: [0, 100, 100] },
    PaperTable3Row { env: 2, alpha: Some([6.0, 20.0, 15.0]), all: [466, 378, -88], last: [37, 48, 11], best: [29, 61, 32] },
    PaperTable3Row { env: 2, alpha: Some([10.0, 20.0, 15.0]), all: [440, 384, -56], last: [33, 58, 25], best: [18, 79, 61] },
    PaperTable3Row { env: 2, alpha: Some([8.0, 15.0, 15.0]), all: [462, 411, -51], last: [16, 80, 64], best: [16, 80, 64] },
    PaperTable3Row { env: 2, alpha: Some([8.0, 25.0, 15.0]), all: [500, 354, -146], last: [44, 53, 9], best: [44, 54, 10] },
    PaperTable3Row { env: 2, alpha: Some([8.0, 20.0, 12.0]), all: [395, 467, 72], last: [30, 54, 24], best: [20, 78, 58] },
    PaperTable3Row { env: 2, alpha: Some([8.0, 20.0, 18.0]), all: [478, 430, -48], last: [30, 67, 37], best: [24, 75, 51] },
    PaperTable3Row { env: 2, alpha: Some([8.0, 20.0, 15.0]), all: [278, 604, 326], last: [30, 62, 32], best: [10, 87, 77] },
    PaperTable3Row { env: 2, alpha: None, all: [109, 773, 644], last: [3, 96, 93], best: [0, 100, 100] },
    PaperTable3Row { env: 3, alpha: Some([6.0, 20.0, 15.0]), all: [243, 667, 424], last: [13, 82, 69], best: [4, 91, 87] },
    PaperTable3Row { env: 3, alpha: Some([10.0, 20.0, 15.0]), all: [222, 651, 429], last: [10, 83, 73], best: [9, 89, 80] },
    PaperTable3Row { env: 3, alpha: Some([8.0, 15.0, 15.0]), all: [445, 399, -46], last: [16, 77, 61], best: [16, 78, 62] },
    PaperTable3Row { env: 3, alpha: Some([8.0, 25.0, 15.0]), all: [737, 246, -491], last: [8, 87, 79], best: [8, 88, 80] },
    PaperTable3Row { env: 3, alpha: Some([8.0, 20.0, 12.0]), all: [288, 584, 296], last: [24, 64, 40], best: [11, 87, 76] },
    PaperTable3Row { env: 3, alpha: Some([8.0, 20.0, 18.0]), all: [435, 488, 53], last: [43, 54, 11], best: [25, 73, 48] },
    PaperTable3Row { env: 3, alpha: Some([8.0, 20.0, 15.0]), all: [273, 581, 308], last: [10, 86, 76], best: [9, 88, 79] },
    PaperTable3Row { env: 3, alpha: None, all: [112, 849, 737], last: [2, 98, 96], best: [0, 100, 100] },
    PaperTable3Row { env: 4, alpha: Some([6.0, 20.0, 15.0]), all: [522, 386, -136], last: [38, 59, 21], best: [29, 67, 38] },
    PaperTable3Row { env: 4, alpha: Some([10.0, 20.0, 15.0]), all: [494, 419, -75], last: [42, 54, 12], best: [31, 63, 32] },
    PaperTable3Row { env: 4, alpha: Some([8.0, 15.0, 15.0]), all: [576, 348, -228], last: [49, 46, -3], best: [36, 63, 27] },
    PaperTable3Row { env: 4, alpha: Some([8.0, 25.0, 15.0]), all: [444, 484, 40], last: [38, 59, 21], best: [22, 73, 51] },
    PaperTable3Row { env: 4, alpha: Some([8.0, 20.0, 12.0]), all: [481, 432, -49], last: [42, 56, 14], best: [25, 69, 44] },
    PaperTable3Row { env: 4, alpha: Some([8.0, 20.0, 18.0]), all: [514, 407, -107], last: [33, 66, 33], best: [21, 70, 49] },
    PaperTable3Row { env: 4, alpha: Some([8.0, 20.0, 15.0]), all: [470, 444, -26], last: [51, 40, -11], best: [15, 79, 64] },
    PaperTable3Row { env: 4, alpha: None, all: [299, 598, 299], last: [14, 83, 69], best: [15, 84, 69] },
];

/// The paper's Table 3 row for `reward` in `env`: the fuzzy row for any fuzzy spec, the
/// classic row with the same α; None for α sets the paper did not train.
pub fn paper_table3(env: u8, reward: &sim_core::RewardConfig) -> Option<&'static PaperTable3Row> {
    let alpha = match reward.kind {
        sim_core::RewardKind::Fuzzy => None,
        sim_core::RewardKind::Classic => Some(reward.alpha),
    };
    PAPER_TABLE3
        .iter()
        .find(|r| r.env == env && r.alpha == alpha)
}

/// A sweep's trials grouped by environment and setting, in that order.
fn by_env_and_setting(
    results: &[crate::sweep::TrialResult],
) -> std::collections::BTreeMap<(u8, &str), Vec<&crate::sweep::TrialResult>> {
    let mut groups: std::collections::BTreeMap<_, Vec<_>> = Default::default();
    for r in results {
        groups
            .entry((r.env, r.setting.as_str()))
            .or_default()
            .push(r);
    }
    groups
}

/// Table 3 of a sweep beside the paper's: for each environment and setting, C, A and S over
/// all training episodes (mean ± SD over seeds), over the last 100 and in the best
/// 100-episode window (means), and the paper's row for the same reward, found through
/// `reward_of` (a trial's reward config; None leaves the paper's cells empty), as Markdown.
pub fn table3_markdown(
    results: &[crate::sweep::TrialResult],
    reward_of: impl Fn(&crate::sweep::TrialResult) -> Option<sim_core::RewardConfig>,
) -> String {
    let groups = by_env_and_setting(results);
    let mut out = String::from(
        "| Env | setting | seeds | C ALL | A ALL | S ALL | C / A / S L100 | S Best | paper C / A / S ALL | paper C / A / S L100 | paper S Best |\n\
         |---|---|---|---|---|---|---|---|---|---|---|\n",
    );
    for ((env, setting), trials) in groups {
        // Mean and SD over the seeds of one Table 3 figure.
        let stat = |f: &dyn Fn(&sim_core::Table3) -> f64| {
            crate::sweep::mean_sd(&trials.iter().map(|t| f(&t.table3)).collect::<Vec<_>>())
        };
        let pm = |(m, sd): (f64, f64)| format!("{m:.0} ± {sd:.0}");
        let paper = reward_of(trials[0]).and_then(|r| paper_table3(env, &r));
        let triple = |c: [i32; 3]| format!("{} / {} / {}", c[0], c[1], c[2]);
        let (p_all, p_last, p_best) = paper
            .map_or(("—".into(), "—".into(), "—".into()), |p| {
                (triple(p.all), triple(p.last), p.best[2].to_string())
            });
        out.push_str(&format!(
            "| {env} | {setting} | {} | {} | {} | {} | {:.0} / {:.0} / {:.0} | {:.0} | {p_all} | {p_last} | {p_best} |\n",
            trials.len(),
            pm(stat(&|t| f64::from(t.all.crashes))),
            pm(stat(&|t| f64::from(t.all.arrivals))),
            pm(stat(&|t| t.all.score as f64)),
            stat(&|t| f64::from(t.last.crashes)).0,
            stat(&|t| f64::from(t.last.arrivals)).0,
            stat(&|t| t.last.score as f64).0,
            stat(&|t| t.best.score as f64).0,
        ));
    }
    out
}

fn table4_counts(path: &Path) -> Result<Option<(f64, f64)>, ReportError> {
    let Some(v) = read_eval(path)? else {
        return Ok(None);
    };
    let parse = |reason: String| ReportError::Parse {
        path: path.to_path_buf(),
        line: 1,
        reason,
    };
    let t = &v["table4"];
    let share = |key: &str| {
        let count = t[key].as_f64();
        let n = t["episodes"].as_f64().filter(|n| *n > 0.0);
        match (count, n) {
            (Some(c), Some(n)) => Ok(100.0 * c / n),
            _ => Err(parse(format!("no table4.{key} / table4.episodes"))),
        }
    };
    Ok(Some((share("arrived")?, share("crashed")?)))
}

/// The JSON of an `eval --json` file; None when there is no such file.
fn read_eval(path: &Path) -> Result<Option<serde_json::Value>, ReportError> {
    let text = match std::fs::read_to_string(path) {
        Ok(t) => t,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
        Err(source) => {
            return Err(ReportError::Io {
                path: path.to_path_buf(),
                source,
            });
        }
    };
    let parse = |reason: String| ReportError::Parse {
        path: path.to_path_buf(),
        line: 1,
        reason,
    };
    serde_json::from_str(&text)
        .map(Some)
        .map_err(|e| parse(e.to_string()))
}

/// Test layouts of one setting in one environment that no seed's policy and not the
/// baseline controller arrives in.
#[derive(Clone, Debug, PartialEq)]
pub struct Unsolved {
    /// The setting.
    pub setting: String,
    /// Environment 1–4.
    pub env: u8,
    /// Test episodes (indices of `learner eval` with the sweep's test seed).
    pub episodes: Vec<usize>,
    /// The trial of the setting's first seed, whose policy draws them.
    pub trial: String,
    /// The test episodes' seed, where the results record it.
    pub test_seed: Option<u64>,
}

/// For each setting and environment whose trials and baseline (`baseline-env{E}.json` in
/// `baselines`) carry their test episodes' outcomes: the test layouts that none of them
/// arrives in. Settings without a baseline file, or with results written before outcomes
/// were recorded, are left out.
pub fn unsolved(
    results: &[crate::sweep::TrialResult],
    baselines: &Path,
) -> Result<Vec<Unsolved>, ReportError> {
    let groups = by_env_and_setting(results);
    let mut out = Vec::new();
    for ((env, setting), mut trials) in groups {
        let path = baselines.join(format!("baseline-env{env}.json"));
        let Some(v) = read_eval(&path)? else { continue };
        let Some(baseline) = v["table4"]["outcomes"].as_str().filter(|o| !o.is_empty()) else {
            continue;
        };
        trials.sort_by_key(|t| t.seed);
        let n = baseline.len();
        if trials.iter().any(|t| t.test.outcomes.len() != n) {
            continue;
        }
        let arrived = |o: &str, i: usize| o.as_bytes()[i] == b'A';
        let episodes = (0..n)
            .filter(|&i| {
                !arrived(baseline, i) && !trials.iter().any(|t| arrived(&t.test.outcomes, i))
            })
            .collect();
        out.push(Unsolved {
            setting: setting.to_string(),
            env,
            episodes,
            trial: trials[0].id.clone(),
            test_seed: trials[0].test_seed,
        });
    }
    Ok(out)
}

/// The unsolved layouts as Markdown lines, one per setting and environment.
pub fn unsolved_markdown(unsolved: &[Unsolved]) -> String {
    let mut out = String::new();
    for u in unsolved {
        let list = if u.episodes.is_empty() {
            "none".to_string()
        } else {
            u.episodes
                .iter()
                .map(usize::to_string)
                .collect::<Vec<_>>()
                .join(", ")
        };
        out.push_str(&format!(
            "- Env {}, {}: {} of the test layouts ({list})\n",
            u.env,
            u.setting,
            u.episodes.len()
        ));
    }
    out
}

/// The results table of a sweep: for each environment and setting, Table 4's arrived,
/// crashed and timeout % (mean ± SD over seeds), the worst seed, the median arrival time
/// and distance, beside the paper's Table 4 and the baseline controller's
/// `baseline-env{E}.json` in `baselines` (written by `navsim eval --json`), as Markdown.
pub fn study_table(
    summaries: &[crate::sweep::SettingSummary],
    baselines: &Path,
) -> Result<String, ReportError> {
    let mut out = String::from(
        "| Env | setting | seeds | arrived % | crashed % | timeout % | worst seed (A/C) | median time s / distance m | paper A / C % | baseline A / C % |\n\
         |---|---|---|---|---|---|---|---|---|---|\n",
    );
    let mut rows: Vec<&crate::sweep::SettingSummary> = summaries.iter().collect();
    rows.sort_by_key(|s| s.env);
    for s in rows {
        let baseline = table4_counts(&baselines.join(format!("baseline-env{}.json", s.env)))?
            .map_or("—".into(), |(a, c)| format!("{a:.0} / {c:.0}"));
        let i = (s.env.clamp(1, 4) - 1) as usize;
        out.push_str(&format!(
            "| {} | {} | {} / {} | {baseline} |\n",
            s.env,
            s.test_cells(),
            PAPER_ARRIVAL[i],
            PAPER_CRASH[i]
        ));
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::progress::WINDOW;

    fn row(outcome: &str, r: f64) -> EpisodeRow {
        EpisodeRow {
            outcome: outcome.into(),
            episode_return: r,
        }
    }

    #[test]
    fn curves_are_over_the_last_window_episodes() {
        let eps = [
            row("crashed", -10.0),
            row("arrived", 20.0),
            row("timeout", 2.0),
            row("arrived", 30.0),
        ];
        let c = Curves::of(&eps, 2);
        assert_eq!(c.returns, vec![-10.0, 20.0, 2.0, 30.0]);
        assert_eq!(c.average_return, vec![-10.0, 5.0, 11.0, 16.0]);
        assert_eq!(c.arrival_rate, vec![0.0, 50.0, 50.0, 50.0]);
        assert_eq!(c.crash_rate, vec![100.0, 50.0, 0.0, 0.0]);
        assert_eq!(c.score, vec![-100.0, 0.0, 50.0, 50.0]);
    }

    #[test]
    fn a_damaged_csv_names_the_line() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("episodes.csv");
        std::fs::write(
            &p,
            "episode,env,outcome,crash_cause,return,length,arrival_time,distance\n\
             1,1,arrived,,12.5,100,12.8,3.1\n\
             2,1,exploded,,1,1,,0\n",
        )
        .unwrap();
        let err = read_episodes(&p).unwrap_err().to_string();
        assert!(err.contains("line 3") && err.contains("exploded"), "{err}");
        std::fs::write(&p, "episode,outcome\n").unwrap();
        let err = read_episodes(&p).unwrap_err().to_string();
        assert!(err.contains("`return`"), "{err}");
    }

    #[test]
    fn unsolved_layouts_are_those_no_seed_and_not_the_baseline_arrive_in() {
        let dir = tempfile::tempdir().unwrap();
        std::fs::write(
            dir.path().join("baseline-env2.json"),
            r#"{"table4":{"episodes":5,"arrived":2,"crashed":2,"outcomes":"ACCTA"}}"#,
        )
        .unwrap();
        let trial = |seed: u64, env: u8, outcomes: &str| crate::sweep::TrialResult {
            id: format!("t{seed}"),
            setting: "defaults".into(),
            variant: None,
            values: Default::default(),
            seed,
            env,
            test: sim_core::Table4 {
                outcomes: outcomes.into(),
                ..sim_core::table4(&[])
            },
            test_seed: Some(7),
            table3: sim_core::table3(&[], 100),
            env_steps: 0,
            seconds: 1.0,
        };
        let results = [
            trial(2, 2, "TAATC"),
            trial(1, 2, "TTCTA"),
            // No baseline for Env 3: left out.
            trial(1, 3, "TTTTT"),
        ];
        let u = unsolved(&results, dir.path()).unwrap();
        assert_eq!(
            u,
            [Unsolved {
                setting: "defaults".into(),
                env: 2,
                episodes: vec![3],
                trial: "t1".into(),
                test_seed: Some(7),
            }]
        );
        assert_eq!(
            unsolved_markdown(&u),
            "- Env 2, defaults: 1 of the test layouts (3)\n"
        );
        // A result with another number of test episodes is not compared.
        let short = [trial(1, 2, "TT")];
        assert!(unsolved(&short, dir.path()).unwrap().is_empty());
    }

    #[test]
    fn table3_sits_beside_the_papers_row_for_the_same_reward() {
        let classic = sim_core::RewardConfig {
            kind: sim_core::RewardKind::Classic,
            alpha: [8.0, 25.0, 15.0],
            ..Default::default()
        };
        let row = paper_table3(3, &classic).unwrap();
        assert_eq!(
            (row.all, row.last, row.best),
            ([737, 246, -491], [8, 87, 79], [8, 88, 80])
        );
        let fuzzy = sim_core::RewardConfig::default();
        assert_eq!(paper_table3(1, &fuzzy).unwrap().all, [110, 748, 638]);
        let untrained = sim_core::RewardConfig {
            alpha: [1.0, 2.0, 3.0],
            ..classic.clone()
        };
        assert!(paper_table3(1, &untrained).is_none());
        // Every printed row's S is A − C but the one the paper misprints.
        for r in PAPER_TABLE3 {
            for c in [r.all, r.last, r.best] {
                assert!(
                    c[2] == c[1] - c[0] || (r.env, r.alpha) == (2, None),
                    "{r:?}"
                );
            }
        }

        let outcomes = |arrivals: usize, crashes: usize| {
            let mut o = vec![sim_core::Outcome::Timeout; 200];
            o[..arrivals].fill(sim_core::Outcome::Arrived);
            o[arrivals..arrivals + crashes].fill(sim_core::Outcome::Crashed);
            o
        };
        let trial = |seed: u64, arrivals, crashes| crate::sweep::TrialResult {
            id: format!("t{seed}"),
            setting: "classic".into(),
            variant: None,
            values: Default::default(),
            seed,
            env: 3,
            test: sim_core::table4(&[]),
            test_seed: None,
            table3: sim_core::table3(&outcomes(arrivals, crashes), 100),
            env_steps: 0,
            seconds: 1.0,
        };
        let md = table3_markdown(&[trial(1, 100, 20), trial(2, 120, 40)], |_| {
            Some(classic.clone())
        });
        let line = md.lines().nth(2).unwrap();
        assert_eq!(
            line,
            "| 3 | classic | 2 | 30 ± 14 | 110 ± 14 | 80 ± 0 | 30 / 10 / -20 | 100 | 737 / 246 / -491 | 8 / 87 / 79 | 80 |"
        );
        let without = table3_markdown(&[trial(1, 100, 20)], |_| None);
        assert!(
            without.lines().nth(2).unwrap().ends_with("| — | — | — |"),
            "{without}"
        );
    }

    #[test]
    fn the_study_table_sits_beside_paper_and_baseline() {
        let dir = tempfile::tempdir().unwrap();
        let eval = |a: u32, c: u32| {
            format!(r#"{{"table4":{{"episodes":100,"arrived":{a},"crashed":{c}}}}}"#)
        };
        std::fs::write(dir.path().join("baseline-env4.json"), eval(58, 41)).unwrap();
        let s = crate::sweep::SettingSummary {
            setting: "defaults".into(),
            env: 4,
            seeds: 2,
            arrived: (85.0, 7.07),
            crashed: (8.0, 2.83),
            timeouts: 7.0,
            score: (77.0, 9.9),
            worst: (1, 80.0, 10.0),
            median_time: Some(30.25),
            median_distance: Some(5.5),
            train_arrivals: 700.0,
            train_crashes: 100.0,
            best_score: 90.0,
            seconds: 60.0,
        };
        let t = study_table(std::slice::from_ref(&s), dir.path()).unwrap();
        let row = t.lines().find(|l| l.starts_with("| 4 |")).expect(&t);
        assert_eq!(
            row,
            "| 4 | defaults | 2 | 85.0 ± 7.1 | 8.0 ± 2.8 | 7.0 | s1: 80/10 | 30.2 / 5.50 | 91 / 7 | 58 / 41 |"
        );
        let no_baseline =
            study_table(&[crate::sweep::SettingSummary { env: 1, ..s }], dir.path()).unwrap();
        assert!(no_baseline.contains("| 100 / 0 | — |"), "{no_baseline}");
    }

    #[test]
    fn the_four_figures_are_written() {
        let eps: Vec<EpisodeRow> = (0..250)
            .map(|i| row(if i % 3 == 0 { "arrived" } else { "crashed" }, i as f64))
            .collect();
        let dir = tempfile::tempdir().unwrap();
        let paths = plot(&Curves::of(&eps, WINDOW), dir.path(), "test").unwrap();
        assert_eq!(paths.len(), 4);
        for p in paths {
            let bytes = std::fs::read(&p).unwrap();
            assert!(bytes.starts_with(b"\x89PNG"), "{}", p.display());
        }
    }
}
