//! Every Prometheus metric fuzzynav's processes serve — the learner's and the actor's — in
//! one list with its type and HELP text. Code records metrics through these names only;
//! dashboards and alerts read them, so they are part of the contract.
//!
//! No metric carries a label whose values grow with the run (an actor id, say): labels are
//! environments, outcomes, transports, reject reasons and RPC methods.

/// What kind of series a metric is.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Kind {
    /// Only goes up.
    Counter,
    /// A value that goes up and down.
    Gauge,
    /// Observations in buckets.
    Histogram,
}

/// One metric: its name, kind, and HELP text.
#[derive(Clone, Copy, Debug)]
pub struct Metric {
    /// The Prometheus name.
    pub name: &'static str,
    /// Counter, gauge or histogram.
    pub kind: Kind,
    /// The HELP text.
    pub help: &'static str,
}

macro_rules! metrics {
    ($($(#[$doc:meta])* $id:ident = $name:literal, $kind:ident, $help:literal;)*) => {
        $(#[doc = $help] $(#[$doc])* pub const $id: &str = $name;)*

        /// Every metric, learner's then actor's.
        pub const ALL: &[Metric] = &[
            $(Metric { name: $name, kind: Kind::$kind, help: $help },)*
        ];
    };
}

metrics! {
    /// Labels: env, outcome.
    EPISODES = "fuzzynav_episodes_total", Counter,
        "Training episodes finished, by environment and outcome (arrived, crashed, timeout).";
    /// Label: env.
    ARRIVAL_RATE = "fuzzynav_arrival_rate", Gauge,
        "Fraction of the last 100 training episodes of the environment that arrived.";
    /// Label: env.
    CRASH_RATE = "fuzzynav_crash_rate", Gauge,
        "Fraction of the last 100 training episodes of the environment that crashed.";
    /// Label: env.
    SCORE_LAST100 = "fuzzynav_score_last100", Gauge,
        "S = arrivals - crashes over the last 100 training episodes of the environment.";
    ENV_STEPS = "fuzzynav_env_steps_total", Counter,
        "Environment steps trained on (transitions in accepted chunks).";
    ENV_STEPS_PER_SECOND = "fuzzynav_env_steps_per_second", Gauge,
        "Environment steps trained on per second over the run.";
    POLICY_VERSION = "fuzzynav_policy_version", Gauge,
        "Version of the newest policy (updates so far).";
    POLICY_LAG = "fuzzynav_policy_lag", Histogram,
        "Versions between the learner's policy and the one a chunk was collected with, at arrival.";
    /// Label: transport.
    ROLLOUTS_RECEIVED = "fuzzynav_rollouts_received_total", Counter,
        "Rollout chunks accepted, by transport (grpc, shm, inproc).";
    /// Label: reason.
    ROLLOUTS_REJECTED = "fuzzynav_rollouts_rejected_total", Counter,
        "Rollout chunks refused or dropped, by reason (version, malformed, shape, non_finite, flag, episodes, implausible, unknown_actor, duplicate, another_learner, future_version, stale, learner_stopped).";
    /// Label: transport.
    ACTORS_CONNECTED = "fuzzynav_actors_connected", Gauge,
        "Actors heard from in the last 10 s, by transport.";
    /// Label: transport.
    ACTORS_LAG_MAX = "fuzzynav_actors_policy_lag_max", Gauge,
        "Versions the furthest-behind registered actor of the transport is behind the newest policy.";
    SKIPPED_STEPS = "fuzzynav_ppo_skipped_steps_total", Counter,
        "PPO minibatch steps skipped because their loss or gradient was not finite.";
    CHECKPOINT_FAILURES = "fuzzynav_checkpoint_failures_total", Counter,
        "Periodic checkpoints that could not be written (the run goes on from the last good one).";
    /// Label: transport.
    POLICY_BROADCAST_FAILURES = "fuzzynav_policy_broadcast_failures_total", Counter,
        "Policies that could not be broadcast at the first try, by transport (shm: tried again until they go out).";
    GRPC_CONNECTIONS = "fuzzynav_grpc_connections", Gauge,
        "Connections the process's gRPC server holds open.";
    /// Label: reason.
    GRPC_CONNECTIONS_CLOSED = "fuzzynav_grpc_connections_closed_total", Counter,
        "Connections the gRPC server closed unserved, by reason (over_limit: it held its maximum; silent: no HTTP/2 preface in time).";
    /// Label: service.
    HEALTH_SERVING = "fuzzynav_health_serving", Gauge,
        "1 while the gRPC health service reports the service SERVING, 0 while NOT_SERVING (server: all of them).";
    ACTOR_RESTARTS = "fuzzynav_actor_restarts_total", Counter,
        "Local actor processes the supervisor restarted.";
    PPO_POLICY_LOSS = "fuzzynav_ppo_policy_loss", Gauge,
        "Clipped surrogate loss of the last update (mean over minibatches).";
    PPO_VALUE_LOSS = "fuzzynav_ppo_value_loss", Gauge,
        "Value loss of the last update (mean over minibatches).";
    PPO_ENTROPY = "fuzzynav_ppo_entropy", Gauge,
        "Policy entropy of the last update (nats, mean over minibatches).";
    PPO_APPROX_KL = "fuzzynav_ppo_approx_kl", Gauge,
        "Approximate KL divergence between the old and new policy in the last update.";
    PPO_CLIP_FRACTION = "fuzzynav_ppo_clip_fraction", Gauge,
        "Fraction of samples whose probability ratio was clipped in the last update.";
    UPDATE_SECONDS = "fuzzynav_update_seconds", Histogram,
        "Wall time of one PPO update (all epochs), seconds.";
    EPISODE_RETURN = "fuzzynav_episode_return", Histogram,
        "Undiscounted training-reward return of finished episodes.";
    /// Label: method.
    POLICY_REQUESTS = "fuzzynav_policy_requests_total", Counter,
        "Policy queries answered, by method (act, act_batch).";
    POLICY_BATCH_ROWS = "fuzzynav_policy_batch_rows", Histogram,
        "States answered per inference forward pass of the policy service.";
    ACTOR_ENV_STEPS = "fuzzynav_actor_env_steps_total", Counter,
        "Environment steps this actor has taken.";
    ACTOR_ENV_STEPS_PER_SECOND = "fuzzynav_actor_env_steps_per_second", Gauge,
        "Environment steps per second over the last chunk.";
    ACTOR_INFERENCE_PER_STEP = "fuzzynav_actor_inference_seconds_per_step", Gauge,
        "Forward pass and sampling time per environment step, seconds, since the start.";
    ACTOR_SIMULATION_PER_STEP = "fuzzynav_actor_simulation_seconds_per_step", Gauge,
        "Simulation time per environment step, seconds, since the start.";
    ACTOR_SEND_SECONDS = "fuzzynav_actor_send_seconds", Histogram,
        "Time to hand one chunk to the transport, seconds (includes backpressure).";
    ACTOR_POLICY_WAIT_SECONDS = "fuzzynav_actor_policy_wait_seconds", Histogram,
        "Time between sending a chunk and having the policy for the next, seconds.";
    ACTOR_POLICY_VERSION = "fuzzynav_actor_policy_version", Gauge,
        "Version of the policy this actor collects with.";
    ACTOR_RECONNECTS = "fuzzynav_actor_reconnects_total", Counter,
        "Times this actor lost its learner and registered again.";
    /// Label: reason.
    ACTOR_CHUNKS_REJECTED = "fuzzynav_actor_chunks_rejected_total", Counter,
        "Chunks the learner refused, by reason (another_learner: dropped by the actor, queued for a learner process that is gone).";
    ACTOR_CHUNKS_RESENT = "fuzzynav_actor_chunks_resent_total", Counter,
        "Chunks sent again after a broken connection lost them or their acks.";
}

/// Registers the HELP text of every metric with the installed recorder.
pub fn describe() {
    for m in ALL {
        match m.kind {
            Kind::Counter => ::metrics::describe_counter!(m.name, m.help),
            Kind::Gauge => ::metrics::describe_gauge!(m.name, m.help),
            Kind::Histogram => ::metrics::describe_histogram!(m.name, m.help),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_are_unique_prometheus_names_with_help() {
        let mut names: Vec<&str> = ALL.iter().map(|m| m.name).collect();
        names.sort_unstable();
        names.dedup();
        assert_eq!(names.len(), ALL.len(), "a name is listed twice");
        for m in ALL {
            assert!(m.name.starts_with("fuzzynav_"), "{}", m.name);
            assert!(
                m.name
                    .chars()
                    .all(|c| c.is_ascii_lowercase() || c.is_ascii_digit() || c == '_'),
                "{}",
                m.name
            );
            assert_eq!(
                m.name.ends_with("_total"),
                m.kind == Kind::Counter,
                "{}: counters and only counters end in _total",
                m.name
            );
            assert!(!m.help.is_empty(), "{}", m.name);
        }
    }
}
