//! A controller under the network: residual policy learning (Silver et al. 2018,
//! Johannink et al. 2019). With a prior the policy's action mean is the controller's action
//! plus the network's output, so a fresh network (its head initialised near zero) acts as
//! the controller does and PPO learns the correction. The prior reads the same 11-value
//! state (SPEC §5) and is part of the policy: the blob's header names it, so actors,
//! `learner eval`, `learner serve` and its clients add the same controller's action.
//!
//! PPO needs nothing else: N(a; b(s) + μθ(s), σ) = N(a − b(s); μθ(s), σ), so the learner
//! trains the network on a − b(s) and every log-probability, ratio and entropy is unchanged.
//!
//! The prior is added with a gain per action component, b(s) = g ⊙ controller(s): the
//! controller's whole action (g = 1) makes the policy start by driving into the moving
//! obstacles it cannot see coming, and half of it (the learner's default, 0.5) starts it
//! turning round the static obstacle at half the controller's push, which the network
//! learns to correct (docs/learner.md).

use serde::{Deserialize, Serialize};
use std::fmt;
use std::str::FromStr;

use sim_core::{Baseline, Controller, Detour, DetourConfig, STATE_DIM};

use crate::error::PolicyError;

/// The controller whose action the network's output is added to.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Prior {
    /// None: the network's output is the action mean. Blobs written before priors existed
    /// have none.
    #[default]
    None,
    /// `sim_core::Baseline` with its default tuning (the reactive go-to-goal controller of
    /// docs/baseline.md), for the SPEC's action scale (0.05) and speed limits (0.2 m/s,
    /// 0.2 rad/s).
    Baseline,
    /// `sim_core::Detour` with its default tuning (an arc round the start–goal midpoint,
    /// then the baseline near the goal and by obstacles; docs/baseline.md), for the same
    /// action scale and limits.
    Detour,
}

/// The newest revision of the controllers: the one a fresh run trains on unless its config
/// names another (`prior_revision`), and the one a policy without a prior is given.
///
/// A trained network is a correction to one controller, so a blob keeps the controller it
/// was trained with. The detour's revisions (docs/baseline.md):
/// - 1, until 2026-12-22: it does not run from what its arc's inner side shows
///   ([`DetourConfig::flee_at`] 0) and backs off near the goal at 0.4 m
///   ([`DetourConfig::goal_danger_distance`]);
/// - 2, until 2026-12-23: it runs, and still backs off at 0.4 m;
/// - 3, until 2026-12-24: it backs off at 0.45 m, and goes on towards the wall its arc
///   meets ([`DetourConfig::turn_back_at`] 0);
/// - 4, until 2026-12-24: early on its arc it turns back from that wall and goes round the
///   other side;
/// - 5: it turns back only when its arc would bring the wall within 0.3 m
///   ([`DetourConfig::turn_back_within`]), not from a wall it would pass.
///
/// The baseline is the same in all. A blob without a revision (written before revisions
/// existed) is revision 1.
pub const PRIOR_REVISION: u32 = 5;

/// The revision of a blob that names none.
pub const FIRST_REVISION: u32 = 1;

/// Whether `revision` is one this build can act with ([`PRIOR_REVISION`]).
pub fn check_revision(revision: u32) -> Result<(), PolicyError> {
    if (FIRST_REVISION..=PRIOR_REVISION).contains(&revision) {
        Ok(())
    } else {
        Err(PolicyError::Shape(format!(
            "prior revision {revision}: this build knows revisions {FIRST_REVISION} to \
             {PRIOR_REVISION}"
        )))
    }
}

/// Whether `revision` is the first (the header leaves it out then).
pub fn is_first_revision(revision: &u32) -> bool {
    *revision == FIRST_REVISION
}

/// The gain a blob without one was written with: the controller's whole action.
pub const FULL_GAIN: [f32; 2] = [1.0, 1.0];

/// Whether `gain` is the full gain (the header leaves it out then).
pub fn is_full_gain(gain: &[f32; 2]) -> bool {
    *gain == FULL_GAIN
}

/// What a prior gain must be, for the errors that refuse one.
pub const GAIN_RANGE: &str = "each component must be within [0, 1] (the share of the controller's ΔVx and ΔWz that is added)";

/// Whether each component of a prior gain is within [0, 1] ([`GAIN_RANGE`]).
pub fn gain_in_range(gain: [f32; 2]) -> bool {
    gain.iter().all(|g| (0.0..=1.0).contains(g))
}

/// [`gain_in_range`] as a header check.
pub fn check_gain(gain: [f32; 2]) -> Result<(), PolicyError> {
    if gain_in_range(gain) {
        Ok(())
    } else {
        Err(PolicyError::Shape(format!(
            "prior gain {gain:?}: {GAIN_RANGE}"
        )))
    }
}

impl Prior {
    /// Every prior, in the order the CLI lists them.
    pub const ALL: [Prior; 3] = [Prior::None, Prior::Baseline, Prior::Detour];

    /// The prior's name in configs and blob headers.
    pub fn name(self) -> &'static str {
        match self {
            Prior::None => "none",
            Prior::Baseline => "baseline",
            Prior::Detour => "detour",
        }
    }

    /// Whether there is no prior (the header leaves the field out then).
    pub fn is_none(&self) -> bool {
        *self == Prior::None
    }

    /// Whether the prior can read states of `state_dim` values and act in `action_dim`.
    pub fn check(self, state_dim: usize, action_dim: usize) -> Result<(), PolicyError> {
        match self {
            Prior::None => Ok(()),
            _ if state_dim == STATE_DIM && action_dim == 2 => Ok(()),
            _ => Err(PolicyError::Shape(format!(
                "the `{self}` prior reads states of {STATE_DIM} values and acts in 2, not \
                 {state_dim} and {action_dim}"
            ))),
        }
    }

    /// The prior's controller at `revision` ([`PRIOR_REVISION`] at most); none for
    /// [`Prior::None`].
    fn controller(self, revision: u32) -> Option<Box<dyn Controller>> {
        match self {
            Prior::None => None,
            Prior::Baseline => Some(Box::new(Baseline::default())),
            Prior::Detour => Some(Box::new(Detour::new(detour_at(revision)))),
        }
    }

    /// Adds the prior's action at `revision` times `gain` (per component) for each row of
    /// `states` (rows of `state_dim` values) to the matching row of `actions` (rows of
    /// `action_dim` values); `sign` −1 takes it away.
    pub fn add(
        self,
        revision: u32,
        gain: [f32; 2],
        states: &[f32],
        state_dim: usize,
        actions: &mut [f32],
        sign: f32,
    ) {
        let Some(controller) = self.controller(revision) else {
            return;
        };
        for (s, a) in states
            .chunks_exact(state_dim)
            .zip(actions.chunks_exact_mut(2))
        {
            let s: &[f32; STATE_DIM] = s.try_into().expect("checked state width");
            let b = controller.act(s);
            a[0] += sign * gain[0] * b[0];
            a[1] += sign * gain[1] * b[1];
        }
    }
}

/// The detour's tuning at `revision` ([`PRIOR_REVISION`] at most).
fn detour_at(revision: u32) -> DetourConfig {
    let now = DetourConfig::default();
    match revision {
        FIRST_REVISION => DetourConfig {
            flee_at: 0.0,
            goal_danger_distance: 0.4,
            turn_back_at: 0.0,
            ..now
        },
        2 => DetourConfig {
            goal_danger_distance: 0.4,
            turn_back_at: 0.0,
            ..now
        },
        3 => DetourConfig {
            turn_back_at: 0.0,
            ..now
        },
        4 => DetourConfig {
            turn_back_within: now.turn_back_at,
            ..now
        },
        _ => now,
    }
}

impl fmt::Display for Prior {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for Prior {
    type Err = PolicyError;

    fn from_str(s: &str) -> Result<Self, PolicyError> {
        Self::ALL
            .into_iter()
            .find(|p| p.name() == s)
            .ok_or_else(|| {
                let known: Vec<String> = Self::ALL.iter().map(|p| format!("`{p}`")).collect();
                PolicyError::Shape(format!("unknown prior `{s}` (known: {})", known.join(", ")))
            })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_baseline_prior_adds_and_takes_away_the_controllers_action() {
        let mut s = [0.5f32; STATE_DIM];
        s[3] = 0.4; // the goal 0.4 rad to the left, nothing near
        s[5] = 0.0;
        let want = Baseline::default().act(&s);
        assert!(want[0] != 0.0 && want[1] != 0.0, "{want:?}");
        let mut a = [0.25f32, -0.5];
        Prior::Baseline.add(PRIOR_REVISION, FULL_GAIN, &s, STATE_DIM, &mut a, 1.0);
        assert_eq!(a, [0.25 + want[0], -0.5 + want[1]]);
        Prior::Baseline.add(PRIOR_REVISION, FULL_GAIN, &s, STATE_DIM, &mut a, -1.0);
        assert_eq!(a, [0.25, -0.5]);
        Prior::None.add(PRIOR_REVISION, FULL_GAIN, &s, STATE_DIM, &mut a, 1.0);
        assert_eq!(a, [0.25, -0.5]);
        // The gain scales each component on its own: here half the push, none of the turn.
        Prior::Baseline.add(PRIOR_REVISION, [0.5, 0.0], &s, STATE_DIM, &mut a, 1.0);
        assert_eq!(a, [0.25 + 0.5 * want[0], -0.5]);
    }

    #[test]
    fn a_gain_outside_zero_to_one_is_refused_by_value() {
        assert!(check_gain([0.5, 0.5]).is_ok() && check_gain([0.0, 1.0]).is_ok());
        for bad in [[1.5, 0.5], [0.5, -0.1], [f32::NAN, 0.5]] {
            let e = check_gain(bad).unwrap_err().to_string();
            assert!(e.contains("prior gain") && e.contains("[0, 1]"), "{e}");
        }
    }

    #[test]
    fn names_round_trip_and_bad_ones_are_refused() {
        for p in Prior::ALL {
            assert_eq!(p.name().parse::<Prior>().unwrap(), p);
        }
        let e = "bug".parse::<Prior>().unwrap_err().to_string();
        assert!(
            e.contains("unknown prior `bug`") && e.contains("`detour`"),
            "{e}"
        );
        assert!(Prior::Baseline.check(11, 2).is_ok());
        assert!(Prior::Baseline.check(12, 2).is_err());
        let e = Prior::Detour.check(12, 2).unwrap_err().to_string();
        assert!(e.contains("`detour` prior"), "{e}");
    }

    #[test]
    fn the_detour_prior_adds_the_detour_controllers_action() {
        let mut s = [0.5f32; STATE_DIM];
        s[2] = 4.0;
        s[3] = 0.05; // standing 4 m from the goal, nearly facing it: it turns to its arc
        s[5] = 0.0;
        let want = Detour::default().act(&s);
        assert_ne!(want, Baseline::default().act(&s));
        let mut a = [0.0f32; 2];
        Prior::Detour.add(PRIOR_REVISION, [0.5, 0.5], &s, STATE_DIM, &mut a, 1.0);
        assert_eq!(a, [0.5 * want[0], 0.5 * want[1]]);
    }

    #[test]
    fn a_blob_keeps_the_detour_it_was_trained_with() {
        let act = |revision, s: &[f32; STATE_DIM]| {
            let mut a = [0.0f32; 2];
            Prior::Detour.add(revision, FULL_GAIN, s, STATE_DIM, &mut a, 1.0);
            a
        };
        // On its arc (the goal 0.6 rad to the left, moving) with something behind on the
        // left, the arc's inner side: revision 2 runs from it, revision 1 lets the baseline
        // turn for the goal, as the detour did before revisions existed.
        // Every sector clear (0.5 m) unless set: (index, value) pairs of the 11-value state.
        let state = |set: &[(usize, f32)]| {
            let mut s = [0.5f32; STATE_DIM];
            for &(i, v) in set {
                s[i] = v;
            }
            s
        };
        let arc = state(&[(2, 4.0), (3, 0.6), (4, 0.0), (5, 0.1), (7, 0.25)]);
        assert_eq!(act(FIRST_REVISION, &arc), Baseline::default().act(&arc));
        assert_ne!(act(FIRST_REVISION, &arc), act(2, &arc));
        // Near the goal, something ahead at 0.42 m: revisions 3 to 5 back off, 1 and 2 creep on.
        let near = state(&[(2, 1.0), (3, 0.0), (4, 0.0), (5, 0.1), (6, 0.0), (9, 0.42)]);
        let (back, on) = (act(PRIOR_REVISION, &near), act(2, &near));
        assert!(back[0] < 0.0 && on[0] > 0.0, "{back:?} {on:?}");
        assert_eq!(act(FIRST_REVISION, &near), on);
        // Early on its arc, driving, with something ahead on the outer side at 0.42 m:
        // revisions 4 and 5 stop to go round the other way, 3 drives on.
        let wall = state(&[(2, 4.0), (3, 0.8), (4, 0.0), (5, 0.2), (6, 0.0), (9, 0.42)]);
        let (stop, on) = (act(PRIOR_REVISION, &wall), act(3, &wall));
        assert!(stop[0] < 0.0 && on[0] == 0.0, "{stop:?} {on:?}");
        assert_eq!(act(2, &wall), on);
        assert_eq!(act(4, &wall), stop);
        // The same wall at a shallow angle, its rear reading 0.45 m, which the arc passes:
        // revision 4 stops for it, 5 drives on.
        let shallow = state(&[
            (2, 4.0),
            (3, 0.8),
            (4, 0.0),
            (5, 0.2),
            (6, 0.0),
            (9, 0.44),
            (10, 0.45),
        ]);
        let (stop, on) = (act(4, &shallow), act(PRIOR_REVISION, &shallow));
        assert!(stop[0] < 0.0 && on[0] == 0.0, "{stop:?} {on:?}");
        assert_eq!(act(3, &arc), act(PRIOR_REVISION, &arc));
        assert_eq!(act(PRIOR_REVISION, &arc), Detour::default().act(&arc));
        assert_eq!(act(PRIOR_REVISION, &near), Detour::default().act(&near));
        assert_eq!(act(PRIOR_REVISION, &wall), Detour::default().act(&wall));
        for revision in FIRST_REVISION..=PRIOR_REVISION {
            assert!(check_revision(revision).is_ok());
        }
        for bad in [0, PRIOR_REVISION + 1] {
            let e = check_revision(bad).unwrap_err().to_string();
            assert!(e.contains(&format!("prior revision {bad}")), "{e}");
        }
    }
}
