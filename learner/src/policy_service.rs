//! The gRPC `fuzzynav.v1.Policy` service: a thin adapter from `Act` / `ActBatch` onto one
//! inference thread that batches whatever requests are waiting into one forward pass.
//!
//! Requests queue for the inference thread; it takes the first, then every request already
//! waiting (up to [`MAX_BATCH_ROWS`] states), runs one forward pass and answers each. No
//! request waits for a batch to fill: under light load a request is answered alone; under
//! load, requests that arrive during one forward pass form the next batch. Actions are the
//! Gaussian's mean unless a request asks for a sample, clipped to [-1, 1] as the simulator
//! clips them before it scales them. The policy is whatever was published
//! last — the newest during training, a pinned checkpoint for `learner serve` — and each
//! answer names its version. An action that is not finite is never sent: the request gets
//! `INTERNAL` and the service's health turns `NOT_SERVING` until a new policy loads.

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::mpsc::{Receiver, RecvTimeoutError, SyncSender, TrySendError, sync_channel};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use rand::SeedableRng;
use tokio::sync::oneshot;
use tonic::{Request, Response, Status};
use tracing::warn;

use crate::health::{Component, Heartbeat, INFERENCE_STALL, StopGuard};

use policy::Device;
use policy::LoadedPolicy;
use proto::PolicyUpdate;
use proto::pb;
use sim_core::{ACTION_DIM, STATE_DIM};

/// Most states one forward pass takes (and one `ActBatch` may send).
pub const MAX_BATCH_ROWS: usize = 4096;

/// Requests that may wait for the inference thread; more are refused with
/// `RESOURCE_EXHAUSTED` rather than queued without bound.
pub const QUEUE: usize = 4096;

type Reply = oneshot::Sender<Result<(Vec<f32>, u64), Status>>;

struct Job {
    states: Vec<f32>,
    sample: bool,
    reply: Reply,
}

/// Counters of the inference thread.
#[derive(Debug, Default)]
pub struct ServeStats {
    /// Forward passes run.
    pub batches: AtomicU64,
    /// States answered.
    pub rows: AtomicU64,
    /// The largest batch so far (states).
    pub max_rows: AtomicU64,
}

/// The service; clone it into a tonic server.
#[derive(Clone)]
pub struct PolicyService {
    jobs: SyncSender<Job>,
    newest: Arc<Mutex<Option<PolicyUpdate>>>,
    stats: Arc<ServeStats>,
    heartbeat: Arc<Heartbeat>,
}

/// How long the idle inference thread waits for a request before it looks for a newly
/// published policy and beats.
const IDLE_WAKE: Duration = Duration::from_millis(100);

impl PolicyService {
    /// Starts the inference thread; `seed` seeds sampled actions.
    pub fn start(seed: u64) -> std::io::Result<Self> {
        let (jobs, rx) = sync_channel(QUEUE);
        let newest = Arc::new(Mutex::new(None));
        let stats = Arc::new(ServeStats::default());
        let heartbeat = Heartbeat::new(Some("no policy loaded yet"));
        {
            let (newest, stats) = (newest.clone(), stats.clone());
            let guard = StopGuard(heartbeat.clone());
            std::thread::Builder::new()
                .name("fuzzynav-policy".into())
                .spawn(move || infer(rx, &newest, &stats, &guard.0, seed))?;
        }
        Ok(Self {
            jobs,
            newest,
            stats,
            heartbeat,
        })
    }

    /// Waits up to `within` for the inference thread to serve (the published policy
    /// loaded); otherwise says why it does not.
    pub fn ready(&self, within: Duration) -> Result<(), String> {
        let start = std::time::Instant::now();
        loop {
            match self.heartbeat.check(INFERENCE_STALL) {
                Ok(()) => return Ok(()),
                Err(why) if start.elapsed() >= within => return Err(why),
                Err(_) => std::thread::sleep(Duration::from_millis(5)),
            }
        }
    }

    /// What backs the health of `fuzzynav.v1.Policy`: the inference thread.
    pub fn health(&self) -> Component {
        Component {
            service: "fuzzynav.v1.Policy",
            heartbeat: self.heartbeat.clone(),
            stall: INFERENCE_STALL,
        }
    }

    /// Serves `update` from the next batch on.
    pub fn publish(&self, update: PolicyUpdate) {
        *self.newest.lock().expect("policy slot") = Some(update);
    }

    /// The inference thread's counters.
    pub fn stats(&self) -> &ServeStats {
        &self.stats
    }

    /// The tonic server of this service.
    pub fn into_server(self) -> pb::policy_server::PolicyServer<Self> {
        pb::policy_server::PolicyServer::new(self)
            .max_decoding_message_size(crate::grpc::MAX_MESSAGE_BYTES)
            .max_encoding_message_size(crate::grpc::MAX_MESSAGE_BYTES)
    }

    async fn run(&self, states: Vec<f32>, sample: bool) -> Result<(Vec<f32>, u64), Status> {
        let (reply, answer) = oneshot::channel();
        match self.jobs.try_send(Job {
            states,
            sample,
            reply,
        }) {
            Ok(()) => {}
            Err(TrySendError::Full(_)) => {
                return Err(Status::resource_exhausted(
                    "the policy server is saturated; retry with backoff",
                ));
            }
            Err(TrySendError::Disconnected(_)) => {
                return Err(Status::unavailable("the policy server has stopped"));
            }
        }
        answer
            .await
            .map_err(|_| Status::internal("the inference thread dropped the request"))?
    }
}

/// Checks `states` holds `rows` finite states of [`STATE_DIM`] values.
fn check_states(states: &[f32], rows: usize) -> Result<(), Status> {
    if states.len() != rows * STATE_DIM {
        return Err(Status::invalid_argument(format!(
            "{} values for {rows} state(s): each state is the {STATE_DIM}-value S(k)",
            states.len()
        )));
    }
    if let Some(i) = states.iter().position(|v| !v.is_finite()) {
        return Err(Status::invalid_argument(format!(
            "value {} of state {} is not finite",
            i % STATE_DIM,
            i / STATE_DIM
        )));
    }
    Ok(())
}

#[tonic::async_trait]
impl pb::policy_server::Policy for PolicyService {
    async fn act(&self, req: Request<pb::ActRequest>) -> Result<Response<pb::ActResponse>, Status> {
        let req = req.into_inner();
        check_states(&req.state, 1)?;
        metrics::counter!(proto::metrics::POLICY_REQUESTS, "method" => "act").increment(1);
        let (action, policy_version) = self.run(req.state, req.sample).await?;
        Ok(Response::new(pb::ActResponse {
            action,
            policy_version,
            robot_id: req.robot_id,
        }))
    }

    async fn act_batch(
        &self,
        req: Request<pb::ActBatchRequest>,
    ) -> Result<Response<pb::ActBatchResponse>, Status> {
        let req = req.into_inner();
        let rows = req.count as usize;
        if rows == 0 || rows > MAX_BATCH_ROWS {
            return Err(Status::invalid_argument(format!(
                "count {rows}: send 1–{MAX_BATCH_ROWS} states per ActBatch"
            )));
        }
        check_states(&req.states, rows)?;
        metrics::counter!(proto::metrics::POLICY_REQUESTS, "method" => "act_batch").increment(1);
        let (actions, policy_version) = self.run(req.states, req.sample).await?;
        Ok(Response::new(pb::ActBatchResponse {
            actions,
            policy_version,
        }))
    }
}

/// The inference thread: load the newest policy, batch waiting jobs, answer them.
fn infer(
    jobs: Receiver<Job>,
    newest: &Mutex<Option<PolicyUpdate>>,
    stats: &ServeStats,
    heartbeat: &Heartbeat,
    seed: u64,
) {
    let device = Device::default();
    let mut rng = rand_pcg::Pcg64Mcg::seed_from_u64(seed);
    let mut loaded: Option<LoadedPolicy> = None;
    loop {
        heartbeat.beat();
        let first = match jobs.recv_timeout(IDLE_WAKE) {
            Ok(job) => job,
            Err(RecvTimeoutError::Timeout) => {
                load_newest(newest, &mut loaded, heartbeat, &device);
                continue;
            }
            Err(RecvTimeoutError::Disconnected) => return,
        };
        let mut batch = vec![first];
        let mut rows = batch[0].states.len() / STATE_DIM;
        while rows < MAX_BATCH_ROWS {
            match jobs.try_recv() {
                Ok(job) => {
                    rows += job.states.len() / STATE_DIM;
                    batch.push(job);
                }
                Err(_) => break,
            }
        }
        load_newest(newest, &mut loaded, heartbeat, &device);
        let Some(policy) = &loaded else {
            for job in batch {
                let _ = job
                    .reply
                    .send(Err(Status::unavailable("no policy has been loaded yet")));
            }
            continue;
        };
        let states: Vec<f32> = batch
            .iter()
            .flat_map(|j| j.states.iter().copied())
            .collect();
        let means = policy.means(&states, &device);
        stats.batches.fetch_add(1, Ordering::Relaxed);
        stats.rows.fetch_add(rows as u64, Ordering::Relaxed);
        stats.max_rows.fetch_max(rows as u64, Ordering::Relaxed);
        metrics::histogram!(proto::metrics::POLICY_BATCH_ROWS).record(rows as f64);
        let mut at = 0;
        for job in batch {
            let n = job.states.len() / STATE_DIM * ACTION_DIM;
            let mean = &means[at..at + n];
            at += n;
            let mut actions = mean.to_vec();
            if job.sample {
                for (m, a) in mean
                    .chunks_exact(ACTION_DIM)
                    .zip(actions.chunks_exact_mut(ACTION_DIM))
                {
                    policy.sample(m, &mut rng, a);
                }
            }
            if actions.iter().all(|a| a.is_finite()) {
                // What the simulator would apply: its actions are clipped to [-1, 1]
                // (sim-core's world), and a robot must not get a larger increment.
                actions.iter_mut().for_each(|a| *a = a.clamp(-1.0, 1.0));
                let _ = job.reply.send(Ok((actions, policy.version)));
            } else {
                // A robot must never be sent NaN or an infinite velocity.
                let why = format!("policy v{} produced a non-finite action", policy.version);
                warn!(version = policy.version, "{why}; not served");
                // Health first: a client that got the error must find the service unhealthy.
                heartbeat.fail(why.clone());
                let _ = job.reply.send(Err(Status::internal(why)));
            }
        }
    }
}

/// Loads the policy published last, if it is new; a policy that cannot be loaded leaves the
/// one before it serving.
fn load_newest(
    newest: &Mutex<Option<PolicyUpdate>>,
    loaded: &mut Option<LoadedPolicy>,
    heartbeat: &Heartbeat,
    device: &Device,
) {
    let Some(update) = newest.lock().expect("policy slot").take() else {
        return;
    };
    match LoadedPolicy::from_blob(&update.blob, STATE_DIM, ACTION_DIM, device) {
        Ok(p) => {
            *loaded = Some(p);
            heartbeat.recover();
        }
        Err(e) => {
            warn!(error = %e, version = update.version, "cannot load a policy");
            if loaded.is_none() {
                heartbeat.fail(format!("cannot load policy v{}: {e}", update.version));
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A blob of the default actor with every weight × `factor`.
    fn scaled_blob(factor: f32, version: u64) -> PolicyUpdate {
        struct Scale(f32);
        impl burn::module::ModuleMapper for Scale {
            fn map_float<const D: usize>(
                &mut self,
                param: burn::module::Param<burn::tensor::Tensor<D>>,
            ) -> burn::module::Param<burn::tensor::Tensor<D>> {
                param.map(|t| t.mul_scalar(self.0))
            }
        }
        use burn::module::Module;
        let device = Device::default();
        let actor = policy::Actor::new(&policy::Preset::cpu(), STATE_DIM, ACTION_DIM, 1, &device)
            .map(&mut Scale(factor));
        let header = policy::PolicyHeader {
            preset: policy::Preset::cpu(),
            encoding: policy::Encoding::Raw,
            prior: policy::Prior::None,
            prior_gain: policy::prior::FULL_GAIN,
            prior_revision: policy::prior::PRIOR_REVISION,
            obs_dim: STATE_DIM,
            action_dim: ACTION_DIM,
            version,
            normalizer: policy::ObsNormalizer::new(STATE_DIM),
        };
        let blob = policy::PolicyBlob::new(&actor, header).unwrap().encode();
        PolicyUpdate {
            version,
            blob: Arc::new(blob),
        }
    }

    #[tokio::test]
    async fn a_non_finite_action_is_never_served_and_turns_health_off_until_a_good_policy_loads() {
        let svc = PolicyService::start(1).unwrap();
        let health = svc.health().heartbeat;
        assert!(health.check(INFERENCE_STALL).is_err(), "no policy yet");
        svc.publish(scaled_blob(1.0, 1));
        let state = vec![0.5; STATE_DIM];
        let (action, version) = svc.run(state.clone(), false).await.unwrap();
        assert!(action.iter().all(|a| a.is_finite()) && version == 1);
        assert_eq!(health.check(INFERENCE_STALL), Ok(()));

        // Finite weights of 1e30: the forward pass overflows to ±inf.
        svc.publish(scaled_blob(1e30, 2));
        let err = svc.run(state.clone(), true).await.unwrap_err();
        assert_eq!(err.code(), tonic::Code::Internal);
        assert!(err.message().contains("non-finite"), "{}", err.message());
        assert!(health.check(INFERENCE_STALL).is_err());

        svc.publish(scaled_blob(1.0, 3));
        let (_, version) = svc.run(state, false).await.unwrap();
        assert_eq!(version, 3);
        assert_eq!(health.check(INFERENCE_STALL), Ok(()));
    }

    #[test]
    fn states_of_the_wrong_length_or_not_finite_are_refused() {
        assert!(check_states(&[0.0; 11], 1).is_ok());
        assert!(check_states(&[0.0; 22], 2).is_ok());
        let short = check_states(&[0.0; 10], 1).unwrap_err();
        assert_eq!(short.code(), tonic::Code::InvalidArgument);
        let mut nan = [0.0; 22];
        nan[13] = f32::NAN;
        let err = check_states(&nan, 2).unwrap_err();
        assert!(
            err.message().contains("value 2 of state 1"),
            "{}",
            err.message()
        );
    }
}
