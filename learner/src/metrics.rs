//! The learner's Prometheus metrics: names, HELP text, buckets, and what each update records.
//!
//! Metrics go through the `metrics` facade: without an installed recorder (the library, the
//! tests) recording costs nothing. `learner train --metrics ADDR` installs the Prometheus
//! exporter ([`install`]), which serves `/metrics` on ADDR.

use std::collections::{BTreeMap, VecDeque};
use std::net::SocketAddr;

use metrics::{
    Unit, counter, describe_counter, describe_gauge, describe_histogram, gauge, histogram,
};
use metrics_exporter_prometheus::{BuildError, Matcher, PrometheusBuilder};

use proto::{EpisodeOutcome, EpisodeReport};

use crate::train::Progress;

/// Episodes in the rate windows (the paper's L100).
pub const WINDOW: usize = 100;

/// Serves the metrics at `addr/metrics` for the rest of the process.
pub fn install(addr: SocketAddr) -> Result<(), BuildError> {
    let seconds = [
        1e-3, 3e-3, 0.01, 0.03, 0.1, 0.3, 1.0, 3.0, 10.0, 30.0, 100.0, 300.0,
    ];
    PrometheusBuilder::new()
        .with_http_listener(addr)
        .set_buckets_for_metric(
            Matcher::Full("fuzzynav_policy_lag".into()),
            &[0.0, 1.0, 2.0, 4.0, 8.0, 16.0, 32.0],
        )?
        .set_buckets_for_metric(Matcher::Full("fuzzynav_update_seconds".into()), &seconds)?
        .set_buckets_for_metric(
            Matcher::Full("fuzzynav_episode_return".into()),
            &[
                -200.0, -100.0, -50.0, -20.0, -10.0, -5.0, 0.0, 5.0, 10.0, 20.0, 50.0, 100.0, 200.0,
            ],
        )?
        .set_buckets(&seconds)?
        .install()?;
    describe();
    // Series that exist from the start read as 0 rather than as missing.
    for reason in crate::grpc::REJECT_REASONS {
        counter!("fuzzynav_rollouts_rejected_total", "reason" => reason).increment(0);
    }
    for transport in ["grpc", "shm"] {
        counter!("fuzzynav_rollouts_received_total", "transport" => transport).increment(0);
        gauge!("fuzzynav_actors_connected", "transport" => transport).set(0.0);
    }
    counter!("fuzzynav_actor_restarts_total").increment(0);
    counter!("fuzzynav_env_steps_total").increment(0);
    gauge!("fuzzynav_policy_version").set(0.0);
    Ok(())
}

/// Registers the HELP text and units of every learner metric.
pub fn describe() {
    describe_counter!(
        "fuzzynav_episodes_total",
        "Training episodes finished, by environment and outcome (arrived, crashed, timeout)."
    );
    describe_gauge!(
        "fuzzynav_arrival_rate",
        "Fraction of the last 100 training episodes of the environment that arrived."
    );
    describe_gauge!(
        "fuzzynav_crash_rate",
        "Fraction of the last 100 training episodes of the environment that crashed."
    );
    describe_gauge!(
        "fuzzynav_score_last100",
        "S = arrivals - crashes over the last 100 training episodes of the environment."
    );
    describe_counter!(
        "fuzzynav_env_steps_total",
        "Environment steps trained on (transitions in accepted chunks)."
    );
    describe_gauge!(
        "fuzzynav_env_steps_per_second",
        "Environment steps trained on per second over the run."
    );
    describe_gauge!(
        "fuzzynav_policy_version",
        "Version of the newest policy (updates so far)."
    );
    describe_histogram!(
        "fuzzynav_policy_lag",
        "Versions between the learner's policy and the one a chunk was collected with, at arrival."
    );
    describe_counter!(
        "fuzzynav_rollouts_received_total",
        "Rollout chunks accepted, by transport (grpc, shm)."
    );
    describe_counter!(
        "fuzzynav_rollouts_rejected_total",
        "Rollout chunks refused or dropped, by reason (version, shape, non_finite, flag, malformed, unknown_actor, future_version, stale, learner_stopped)."
    );
    describe_gauge!(
        "fuzzynav_actors_connected",
        "Actors heard from in the last 10 s, by transport."
    );
    describe_counter!(
        "fuzzynav_actor_restarts_total",
        "Local actor processes the supervisor restarted."
    );
    describe_gauge!(
        "fuzzynav_actor_policy_version",
        "Policy version of the last chunk accepted from each actor."
    );
    describe_gauge!(
        "fuzzynav_ppo_policy_loss",
        "Clipped surrogate loss of the last update (mean over minibatches)."
    );
    describe_gauge!(
        "fuzzynav_ppo_value_loss",
        "Value loss of the last update (mean over minibatches)."
    );
    describe_gauge!(
        "fuzzynav_ppo_entropy",
        "Policy entropy of the last update (nats, mean over minibatches)."
    );
    describe_gauge!(
        "fuzzynav_ppo_approx_kl",
        "Approximate KL divergence between the old and new policy in the last update."
    );
    describe_gauge!(
        "fuzzynav_ppo_clip_fraction",
        "Fraction of samples whose probability ratio was clipped in the last update."
    );
    describe_histogram!(
        "fuzzynav_update_seconds",
        Unit::Seconds,
        "Wall time of one PPO update (all epochs)."
    );
    describe_histogram!(
        "fuzzynav_episode_return",
        "Undiscounted training-reward return of finished episodes."
    );
    describe_counter!(
        "fuzzynav_policy_requests_total",
        "Policy queries answered, by method (act, act_batch)."
    );
    describe_histogram!(
        "fuzzynav_policy_batch_rows",
        "States answered per inference forward pass of the policy service."
    );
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
            counter!("fuzzynav_episodes_total", "env" => env, "outcome" => outcome).increment(1);
            histogram!("fuzzynav_episode_return").record(e.episode_return as f64);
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
            gauge!("fuzzynav_arrival_rate", "env" => env.clone()).set(arrived as f64 / n);
            gauge!("fuzzynav_crash_rate", "env" => env.clone()).set(crashed as f64 / n);
            gauge!("fuzzynav_score_last100", "env" => env).set(arrived as f64 - crashed as f64);
        }
        counter!("fuzzynav_env_steps_total").increment(new_steps);
        gauge!("fuzzynav_env_steps_per_second").set(p.steps_per_second);
        gauge!("fuzzynav_policy_version").set(p.version as f64);
        let u = &p.update;
        gauge!("fuzzynav_ppo_policy_loss").set(u.policy_loss);
        gauge!("fuzzynav_ppo_value_loss").set(u.value_loss);
        gauge!("fuzzynav_ppo_entropy").set(u.entropy);
        gauge!("fuzzynav_ppo_approx_kl").set(u.approx_kl);
        gauge!("fuzzynav_ppo_clip_fraction").set(u.clip_fraction);
        histogram!("fuzzynav_update_seconds").record(p.update_seconds);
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
            describe();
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
