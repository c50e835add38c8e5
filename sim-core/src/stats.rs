//! The paper's episode statistics: Table 3 (training) and Table 4 (test), as plain
//! functions over episode outcomes and summaries (SPEC §9).

use serde::{Deserialize, Serialize};

use crate::vec_env::EpisodeSummary;
use crate::world::Outcome;

/// Crashes C, arrivals A and score S = A − C over a set of episodes.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct Counts {
    /// C.
    pub crashes: u32,
    /// A.
    pub arrivals: u32,
    /// S = A − C.
    pub score: i64,
}

impl Counts {
    /// Counts over `outcomes`.
    pub fn of(outcomes: &[Outcome]) -> Self {
        let crashes = outcomes.iter().filter(|o| **o == Outcome::Crashed).count() as u32;
        let arrivals = outcomes.iter().filter(|o| **o == Outcome::Arrived).count() as u32;
        Self {
            crashes,
            arrivals,
            score: arrivals as i64 - crashes as i64,
        }
    }
}

/// Mean and standard deviation (population, numpy's default ddof = 0).
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct MeanSd {
    /// Mean.
    pub mean: f64,
    /// Standard deviation.
    pub sd: f64,
}

impl MeanSd {
    /// Of `xs`; zeros when empty.
    pub fn of(xs: &[f64]) -> Self {
        if xs.is_empty() {
            return Self::default();
        }
        let n = xs.len() as f64;
        let mean = xs.iter().sum::<f64>() / n;
        let var = xs.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / n;
        Self {
            mean,
            sd: var.sqrt(),
        }
    }
}

/// Table 3 for one training run.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Table3 {
    /// Episodes in the run (E).
    pub episodes: usize,
    /// Over all episodes.
    pub all: Counts,
    /// Over the last `window` episodes (all of them when fewer).
    pub last: Counts,
    /// The sliding window of `window` episodes with the highest S (the earliest on ties).
    pub best: Counts,
    /// First episode (0-based) of the best window.
    pub best_start: usize,
    /// Number of disjoint windows after the first (9 for 1000 episodes).
    pub windows: usize,
    /// Mean ± SD of C over the disjoint windows of episodes window+1 … E.
    pub window_crashes: MeanSd,
    /// Mean ± SD of A over those windows.
    pub window_arrivals: MeanSd,
    /// Mean ± SD of S over those windows.
    pub window_score: MeanSd,
}

/// Table 3 from the run's outcomes in episode order, with windows of `window` (paper: 100).
pub fn table3(outcomes: &[Outcome], window: usize) -> Table3 {
    assert!(window > 0, "window must be positive");
    let e = outcomes.len();
    let w = window.min(e);
    let last = Counts::of(&outcomes[e - w..]);
    let (mut best, mut best_start) = (Counts::of(&outcomes[..w]), 0);
    if e > w {
        // Slide with running counts: O(E).
        let (mut a, mut c) = (best.arrivals as i64, best.crashes as i64);
        for start in 1..=e - w {
            for (o, d) in [(outcomes[start - 1], -1), (outcomes[start + w - 1], 1)] {
                match o {
                    Outcome::Arrived => a += d,
                    Outcome::Crashed => c += d,
                    _ => {}
                }
            }
            if a - c > best.score {
                best = Counts {
                    crashes: c as u32,
                    arrivals: a as u32,
                    score: a - c,
                };
                best_start = start;
            }
        }
    }
    let disjoint: Vec<Counts> = outcomes
        .get(window..)
        .unwrap_or(&[])
        .chunks_exact(window)
        .map(Counts::of)
        .collect();
    let stat = |f: fn(&Counts) -> f64| MeanSd::of(&disjoint.iter().map(f).collect::<Vec<_>>());
    Table3 {
        episodes: e,
        all: Counts::of(outcomes),
        last,
        best,
        best_start,
        windows: disjoint.len(),
        window_crashes: stat(|c| c.crashes as f64),
        window_arrivals: stat(|c| c.arrivals as f64),
        window_score: stat(|c| c.score as f64),
    }
}

/// Minimum, maximum and median.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct MinMaxMedian {
    /// Minimum.
    pub min: f64,
    /// Maximum.
    pub max: f64,
    /// Median (mean of the two middle values for an even count).
    pub median: f64,
}

impl MinMaxMedian {
    /// Of `xs`; None when empty.
    pub fn of(xs: &[f64]) -> Option<Self> {
        if xs.is_empty() {
            return None;
        }
        let mut v = xs.to_vec();
        v.sort_by(f64::total_cmp);
        let n = v.len();
        let median = if n % 2 == 1 {
            v[n / 2]
        } else {
            0.5 * (v[n / 2 - 1] + v[n / 2])
        };
        Some(Self {
            min: v[0],
            max: v[n - 1],
            median,
        })
    }
}

/// Table 4 for one test of N episodes.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Table4 {
    /// Episodes tested.
    pub episodes: usize,
    /// Crashed episodes.
    pub crashed: u32,
    /// Arrived episodes.
    pub arrived: u32,
    /// Timed-out episodes (neither arrived nor crashed).
    pub timeouts: u32,
    /// Arrived − crashed.
    pub score: i64,
    /// Arrival time (s) over arrived episodes.
    pub arrival_time: Option<MinMaxMedian>,
    /// Distance travelled (m) over arrived episodes.
    pub distance: Option<MinMaxMedian>,
    /// Every test episode's outcome in order, one letter each (`A` arrived, `C` crashed,
    /// `T` timeout; one per robot, episode-major), so that two tests of the same layouts
    /// can be compared episode by episode. Empty in results written before it existed.
    #[serde(default)]
    pub outcomes: String,
}

impl std::fmt::Display for Table4 {
    /// The figures as indented lines: counts, then arrival time and distance.
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        writeln!(f, "  crashed  {:>4}", self.crashed)?;
        writeln!(f, "  arrived  {:>4}", self.arrived)?;
        writeln!(f, "  timeout  {:>4}", self.timeouts)?;
        writeln!(f, "  score    {:>4}", self.score)?;
        for (name, m) in [
            ("arrival time (s)", self.arrival_time),
            ("distance (m)", self.distance),
        ] {
            match m {
                Some(m) => writeln!(
                    f,
                    "  {name:<17} min {:.2}  max {:.2}  median {:.2}",
                    m.min, m.max, m.median
                )?,
                None => writeln!(f, "  {name:<17} — (no arrivals)")?,
            }
        }
        Ok(())
    }
}

/// Table 4 from test episodes.
pub fn table4(episodes: &[EpisodeSummary]) -> Table4 {
    let outcomes: Vec<Outcome> = episodes.iter().map(|e| e.outcome).collect();
    let c = Counts::of(&outcomes);
    let arrived: Vec<&EpisodeSummary> = episodes
        .iter()
        .filter(|e| e.outcome == Outcome::Arrived)
        .collect();
    let times: Vec<f64> = arrived
        .iter()
        .filter_map(|e| e.arrival_time.map(f64::from))
        .collect();
    let dists: Vec<f64> = arrived
        .iter()
        .map(|e| e.distance_travelled as f64)
        .collect();
    Table4 {
        episodes: episodes.len(),
        crashed: c.crashes,
        arrived: c.arrivals,
        timeouts: outcomes.iter().filter(|o| **o == Outcome::Timeout).count() as u32,
        score: c.score,
        arrival_time: MinMaxMedian::of(&times),
        distance: MinMaxMedian::of(&dists),
        outcomes: outcomes.iter().map(|o| o.letter()).collect(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::world::EnvKind;
    use Outcome::{Arrived as A, Crashed as C, Timeout as T};

    #[test]
    fn table3_on_a_hand_made_run() {
        // 10 episodes, window 4: windows after the first are [4..8) only (8..10 is partial).
        let run = [C, C, T, A, A, A, C, A, A, T];
        let t = table3(&run, 4);
        assert_eq!(
            t.all,
            Counts {
                crashes: 3,
                arrivals: 5,
                score: 2
            }
        );
        assert_eq!(
            t.last,
            Counts {
                crashes: 1,
                arrivals: 2,
                score: 1
            }
        ); // C A A T
        // Sliding windows' S: −1, 0, 2, 2, 2, 2, 1 → first best at start 2 (T A A A).
        assert_eq!(
            (t.best, t.best_start),
            (
                Counts {
                    crashes: 0,
                    arrivals: 3,
                    score: 3
                },
                2
            )
        );
        assert_eq!(t.windows, 1);
        assert_eq!(t.window_arrivals, MeanSd { mean: 3.0, sd: 0.0 });
        assert_eq!(t.window_score, MeanSd { mean: 2.0, sd: 0.0 });
    }

    #[test]
    fn table3_nine_windows_for_a_thousand_episodes() {
        let run: Vec<Outcome> = (0..1000)
            .map(|i| if i % 10 < i / 100 { A } else { C })
            .collect();
        let t = table3(&run, 100);
        assert_eq!(t.windows, 9);
        // Window w (1…9) has 10·w arrivals and 100 − 10·w crashes.
        assert!((t.window_arrivals.mean - 50.0).abs() < 1e-9);
        // Population variance of 10·{1…9} is 100 · (9² − 1)/12.
        assert!((t.window_arrivals.sd - (100.0 * 80.0 / 12.0f64).sqrt()).abs() < 1e-9);
        assert_eq!(t.last.arrivals, 90);
        assert_eq!(t.best.score, 80);
        // Shorter than one window: every figure is over the whole run.
        let t = table3(&[A, C, A], 100);
        assert_eq!((t.last, t.best, t.windows), (t.all, t.all, 0));
    }

    fn ep(outcome: Outcome, length: u32, dist: f32) -> EpisodeSummary {
        EpisodeSummary {
            env_index: 0,
            robot: 0,
            env: EnvKind::Env1,
            outcome,
            crash_cause: None,
            episode_return: 0.0,
            length,
            arrival_time: (outcome == A).then_some(length as f32 * 0.128),
            distance_travelled: dist,
        }
    }

    #[test]
    fn table4_on_hand_made_episodes() {
        let eps = [
            ep(A, 100, 4.0),
            ep(C, 30, 1.0),
            ep(A, 300, 6.0),
            ep(T, 512, 2.0),
            ep(A, 200, 5.0),
            ep(A, 150, 4.5),
        ];
        let t = table4(&eps);
        assert_eq!(
            (t.episodes, t.crashed, t.arrived, t.timeouts, t.score),
            (6, 1, 4, 1, 3)
        );
        assert_eq!(t.outcomes, "ACATAA");
        let at = t.arrival_time.unwrap();
        assert!(
            (at.min - 12.8).abs() < 1e-4
                && (at.max - 38.4).abs() < 1e-4
                && (at.median - 22.4).abs() < 1e-4
        );
        assert_eq!(
            t.distance.unwrap(),
            MinMaxMedian {
                min: 4.0,
                max: 6.0,
                median: 4.75
            }
        );
        assert!(table4(&[ep(C, 1, 0.0)]).arrival_time.is_none());
    }
}
