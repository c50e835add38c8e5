//! The learner's Prometheus metrics: the exporter, its buckets, and what each update records.
//! Names and HELP texts are [`proto::metrics`]'s, the one list of every process's metrics.
//!
//! Metrics go through the `metrics` facade: without an installed recorder (the library, the
//! tests) recording costs nothing. `learner train --metrics ADDR` installs the Prometheus
//! exporter ([`install`]), which serves `/metrics` on ADDR.

use std::collections::{BTreeMap, VecDeque};
use std::net::SocketAddr;

use metrics::{counter, gauge, histogram};
use metrics_exporter_prometheus::{BuildError, Matcher, PrometheusBuilder};

use proto::metrics as names;
use proto::{EpisodeOutcome, EpisodeReport};

use crate::hub::{RejectReason, Via};

use crate::progress::{Progress, WINDOW};

/// Serves the metrics at `addr/metrics` for the rest of the process, the policy version
/// reading `policy_version` from the first scrape (a resumed run's own, not 0).
pub fn install(addr: SocketAddr, policy_version: u64) -> Result<(), BuildError> {
    let seconds = [
        1e-3, 3e-3, 0.01, 0.03, 0.1, 0.3, 1.0, 3.0, 10.0, 30.0, 100.0, 300.0,
    ];
    PrometheusBuilder::new()
        .with_http_listener(addr)
        .set_buckets_for_metric(
            Matcher::Full(names::POLICY_LAG.into()),
            &[0.0, 1.0, 2.0, 4.0, 8.0, 16.0, 32.0],
        )?
        .set_buckets_for_metric(Matcher::Full(names::UPDATE_SECONDS.into()), &seconds)?
        .set_buckets_for_metric(
            Matcher::Full(names::EPISODE_RETURN.into()),
            &[
                -200.0, -100.0, -50.0, -20.0, -10.0, -5.0, 0.0, 5.0, 10.0, 20.0, 50.0, 100.0, 200.0,
            ],
        )?
        .set_buckets(&seconds)?
        .install()?;
    names::describe();
    // Series that exist from the start read as 0 rather than as missing.
    for reason in RejectReason::ALL {
        counter!(names::ROLLOUTS_REJECTED, "reason" => reason.label()).increment(0);
    }
    for via in Via::ALL {
        counter!(names::ROLLOUTS_RECEIVED, "transport" => via.label()).increment(0);
        gauge!(names::ACTORS_CONNECTED, "transport" => via.label()).set(0.0);
    }
    counter!(names::ACTOR_RESTARTS).increment(0);
    counter!(names::CHECKPOINT_FAILURES).increment(0);
    counter!(names::SKIPPED_STEPS).increment(0);
    counter!(names::ENV_STEPS).increment(0);
    gauge!(names::POLICY_VERSION).set(policy_version as f64);
    Ok(())
}

/// Per-environment windows of the last [`WINDOW`] outcomes.
#[derive(Default)]
pub struct Recorder {
    windows: BTreeMap<u8, VecDeque<EpisodeOutcome>>,
}

impl Recorder {
    /// Records one update: its progress and the episodes it finished.
    pub fn record(&mut self, p: &Progress, episodes: &[EpisodeReport], new_steps: u64) {
        for e in episodes {
            let outcome = match e.outcome {
                EpisodeOutcome::Arrived => "arrived",
                EpisodeOutcome::Crashed => "crashed",
                EpisodeOutcome::Timeout => "timeout",
            };
            let env = e.env.to_string();
            counter!(names::EPISODES, "env" => env, "outcome" => outcome).increment(1);
            histogram!(names::EPISODE_RETURN).record(e.episode_return as f64);
            let w = self.windows.entry(e.env).or_default();
            if w.len() == WINDOW {
                w.pop_front();
            }
            w.push_back(e.outcome);
        }
        for (env, w) in &self.windows {
            let n = w.len().max(1) as f64;
            let arrived = w.iter().filter(|o| **o == EpisodeOutcome::Arrived).count();
            let crashed = w.iter().filter(|o| **o == EpisodeOutcome::Crashed).count();
            let env = env.to_string();
            gauge!(names::ARRIVAL_RATE, "env" => env.clone()).set(arrived as f64 / n);
            gauge!(names::CRASH_RATE, "env" => env.clone()).set(crashed as f64 / n);
            gauge!(names::SCORE_LAST100, "env" => env).set(arrived as f64 - crashed as f64);
        }
        counter!(names::ENV_STEPS).increment(new_steps);
        gauge!(names::ENV_STEPS_PER_SECOND).set(p.steps_per_second);
        gauge!(names::POLICY_VERSION).set(p.version as f64);
        let u = &p.update;
        gauge!(names::PPO_POLICY_LOSS).set(u.policy_loss);
        gauge!(names::PPO_VALUE_LOSS).set(u.value_loss);
        gauge!(names::PPO_ENTROPY).set(u.entropy);
        gauge!(names::PPO_APPROX_KL).set(u.approx_kl);
        gauge!(names::PPO_CLIP_FRACTION).set(u.clip_fraction);
        histogram!(names::UPDATE_SECONDS).record(p.update_seconds);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_update_renders_with_help_text_and_per_env_rates() {
        let recorder = PrometheusBuilder::new().build_recorder();
        let handle = recorder.handle();
        metrics::with_local_recorder(&recorder, || {
            names::describe();
            let mut r = Recorder::default();
            let ep = |outcome| EpisodeReport {
                env: 2,
                outcome,
                crash_cause: None,
                episode_return: 1.5,
                length: 10,
                arrival_time: None,
                distance_travelled: 1.0,
            };
            let episodes = [
                ep(EpisodeOutcome::Arrived),
                ep(EpisodeOutcome::Crashed),
                ep(EpisodeOutcome::Arrived),
                ep(EpisodeOutcome::Timeout),
            ];
            r.record(&Progress::default(), &episodes, 64);
        });
        let text = handle.render();
        assert!(text.contains("# HELP fuzzynav_arrival_rate "), "{text}");
        assert!(
            text.contains("fuzzynav_arrival_rate{env=\"2\"} 0.5"),
            "{text}"
        );
        assert!(
            text.contains("fuzzynav_crash_rate{env=\"2\"} 0.25"),
            "{text}"
        );
        assert!(
            text.contains("fuzzynav_score_last100{env=\"2\"} 1"),
            "{text}"
        );
        assert!(
            text.contains("fuzzynav_episodes_total{env=\"2\",outcome=\"arrived\"} 2"),
            "{text}"
        );
        assert!(text.contains("fuzzynav_env_steps_total 64"), "{text}");
    }
}
