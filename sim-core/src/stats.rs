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
    /// Adds (`by` = 1) or removes (`by` = −1) one episode's outcome.
    fn add(&mut self, o: Outcome, by: i64) {
        let step = |n: &mut u32| *n = (*n as i64 + by) as u32;
        match o {
            Outcome::Arrived => step(&mut self.arrivals),
            Outcome::Crashed => step(&mut self.crashes),
            _ => {}
        }
        self.score = self.arrivals as i64 - self.crashes as i64;
    }

    /// S = A − C.
    fn is_consistent(&self) -> bool {
        self.score == self.arrivals as i64 - self.crashes as i64
    }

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
    let mut t = RunningTable3::new(window);
    for &o in outcomes {
        t.push(o);
    }
    t.table()
}

/// Table 3 kept up to date one episode at a time in memory that does not grow with the run
/// — the last `window` outcomes and a few counters — so a checkpoint stores this instead of
/// every outcome. [`table3`] folds a slice through it; [`RunningTable3::table`] is exactly
/// what [`table3`] gives for the outcomes pushed so far.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct RunningTable3 {
    window: usize,
    episodes: usize,
    all: Counts,
    /// The last `window` outcomes (all of them while fewer), oldest first, one letter each.
    recent: String,
    last: Counts,
    best: Counts,
    best_start: usize,
    /// Disjoint windows completed after the first.
    windows: usize,
    /// Σ and Σ² over those windows of C, A and S: integers, so the mean and SD are exact up
    /// to their last rounding.
    sums: [i64; 3],
    squares: [i64; 3],
    /// The disjoint window being filled.
    current: Counts,
}

impl RunningTable3 {
    /// No episodes yet, windows of `window` (paper: 100).
    pub fn new(window: usize) -> Self {
        assert!(window > 0, "window must be positive");
        Self {
            window,
            episodes: 0,
            all: Counts::default(),
            recent: String::new(),
            last: Counts::default(),
            best: Counts::default(),
            best_start: 0,
            windows: 0,
            sums: [0; 3],
            squares: [0; 3],
            current: Counts::default(),
        }
    }

    /// The window (episodes) of the last, best and disjoint windows.
    pub fn window(&self) -> usize {
        self.window
    }

    /// Episodes pushed so far.
    pub fn episodes(&self) -> usize {
        self.episodes
    }

    /// The last `window` outcomes (all of them while fewer), oldest first.
    pub fn recent(&self) -> Vec<Outcome> {
        self.recent
            .chars()
            .filter_map(Outcome::from_letter)
            .collect()
    }

    /// Adds the next episode's outcome.
    pub fn push(&mut self, o: Outcome) {
        let i = self.episodes;
        self.episodes += 1;
        self.all.add(o, 1);
        self.recent.push(o.letter());
        self.last.add(o, 1);
        if self.recent.len() > self.window {
            let gone = Outcome::from_letter(self.recent.remove(0)).expect("letters pushed here");
            self.last.add(gone, -1);
        }
        if self.episodes <= self.window {
            self.best = self.last;
        } else if self.last.score > self.best.score {
            // The earliest window with the highest S is kept on ties.
            self.best = self.last;
            self.best_start = self.episodes - self.window;
        }
        if i >= self.window {
            self.current.add(o, 1);
            if (i + 1).is_multiple_of(self.window) {
                let c = self.current;
                for (k, x) in [c.crashes as i64, c.arrivals as i64, c.score]
                    .into_iter()
                    .enumerate()
                {
                    self.sums[k] += x;
                    self.squares[k] += x * x;
                }
                self.windows += 1;
                self.current = Counts::default();
            }
        }
    }

    /// Table 3 of the episodes pushed so far.
    pub fn table(&self) -> Table3 {
        let stat = |k: usize| {
            if self.windows == 0 {
                return MeanSd::default();
            }
            let n = self.windows as i128;
            let (sum, sq) = (self.sums[k] as i128, self.squares[k] as i128);
            MeanSd {
                mean: sum as f64 / n as f64,
                sd: ((n * sq - sum * sum) as f64 / (n * n) as f64).sqrt(),
            }
        };
        Table3 {
            episodes: self.episodes,
            all: self.all,
            last: self.last,
            best: self.best,
            best_start: self.best_start,
            windows: self.windows,
            window_crashes: stat(0),
            window_arrivals: stat(1),
            window_score: stat(2),
        }
    }

    /// Why a state read back (from a checkpoint, say) cannot be one this type made, if it
    /// cannot: the counters must agree with each other and with the recent outcomes.
    pub fn check(&self) -> Result<(), String> {
        let w = self.window;
        let recent = self.recent();
        let ok = w > 0
            && recent.len() == self.recent.len()
            && recent.len() == self.episodes.min(w)
            && Counts::of(&recent) == self.last
            && self.all.is_consistent()
            && (self.all.crashes as usize + self.all.arrivals as usize) <= self.episodes
            && self.best.is_consistent()
            && self.best.score >= self.last.score
            && (self.best_start + w.min(self.episodes)) <= self.episodes
            && self.windows == self.episodes.saturating_sub(w) / w
            && self.current.is_consistent()
            && (self.current.crashes + self.current.arrivals) as usize
                <= self.episodes.saturating_sub(w) % w
            && (0..3).all(|k| self.squares[k] >= 0 && self.sums[k].abs() <= self.squares[k].max(0));
        if ok {
            Ok(())
        } else {
            Err(format!(
                "a Table 3 state whose counters disagree ({} episodes, window {w})",
                self.episodes
            ))
        }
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

    /// Table 3 by its definition: every sliding window scanned, the disjoint windows cut
    /// from the slice — what the running version must equal.
    fn table3_by_scan(outcomes: &[Outcome], window: usize) -> Table3 {
        let e = outcomes.len();
        let w = window.min(e);
        let (mut best, mut best_start) = (Counts::of(&outcomes[..w]), 0);
        for start in 1..=e - w {
            let c = Counts::of(&outcomes[start..start + w]);
            if c.score > best.score {
                (best, best_start) = (c, start);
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
            last: Counts::of(&outcomes[e - w..]),
            best,
            best_start,
            windows: disjoint.len(),
            window_crashes: stat(|c| c.crashes as f64),
            window_arrivals: stat(|c| c.arrivals as f64),
            window_score: stat(|c| c.score as f64),
        }
    }

    fn close(a: MeanSd, b: MeanSd) -> bool {
        (a.mean - b.mean).abs() < 1e-9 && (a.sd - b.sd).abs() < 1e-9
    }

    proptest::proptest! {
        #[test]
        fn the_running_table3_equals_the_scan_after_every_episode(
            letters in proptest::collection::vec(0u8..3, 0..400),
            window in 1usize..40,
        ) {
            let run: Vec<Outcome> = letters.iter().map(|l| [A, C, T][*l as usize]).collect();
            let mut running = RunningTable3::new(window);
            for (i, &o) in run.iter().enumerate() {
                running.push(o);
                proptest::prop_assert_eq!(running.check(), Ok(()));
                let (got, want) = (running.table(), table3_by_scan(&run[..=i], window));
                proptest::prop_assert_eq!(
                    (got.episodes, got.all, got.last, got.best, got.best_start, got.windows),
                    (want.episodes, want.all, want.last, want.best, want.best_start, want.windows)
                );
                proptest::prop_assert!(close(got.window_crashes, want.window_crashes));
                proptest::prop_assert!(close(got.window_arrivals, want.window_arrivals));
                proptest::prop_assert!(close(got.window_score, want.window_score));
                let back: RunningTable3 =
                    serde_json::from_str(&serde_json::to_string(&running).unwrap()).unwrap();
                proptest::prop_assert_eq!(&back, &running);
            }
        }
    }

    #[test]
    fn a_running_table3_whose_counters_disagree_is_refused() {
        let mut t = RunningTable3::new(4);
        for o in [C, A, A, T, A, C] {
            t.push(o);
        }
        assert_eq!(t.check(), Ok(()));
        let mut json: serde_json::Value = serde_json::to_value(&t).unwrap();
        for (key, bad) in [
            ("recent", serde_json::json!("AAAA")),
            ("recent", serde_json::json!("AAXT")),
            ("episodes", serde_json::json!(60)),
            ("best_start", serde_json::json!(5)),
            ("windows", serde_json::json!(3)),
        ] {
            let good = json[key].clone();
            json[key] = bad;
            let forged: RunningTable3 = serde_json::from_value(json.clone()).unwrap();
            assert!(forged.check().is_err(), "{key}");
            json[key] = good;
        }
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
