//! The in-process runner: the run's actors as threads of the learner's process, talking over
//! the in-process channel. Deterministic for a seeded synchronous run, and exactly
//! resumable: each actor saves its state with every chunk, and a checkpoint holds them.

use std::collections::BTreeMap;
use std::sync::Arc;
use std::sync::atomic::AtomicBool;
use std::time::{Duration, Instant};

use actor::{ActorConfig, ActorLoop, ActorResume, LearnerEnd, in_process};
use policy::Device;
use proto::{PolicyUpdate, RolloutChunk};
use sim_core::{EnvKind, RewardModel};

use super::{Source, Trainer};
use crate::hub::{Hub, HubConfig, RejectReason, Via};
use crate::ppo::UpdateStats;
use crate::progress::{Progress, RunSummary};

/// The actor threads' end of the channel, every chunk admitted by the run's hub.
struct Threads<'a> {
    end: &'a LearnerEnd,
    hub: Arc<Hub>,
    handles: &'a [std::thread::JoinHandle<anyhow::Result<()>>],
}

impl Source for Threads<'_> {
    fn publish(&mut self, update: PolicyUpdate) {
        self.hub.publish(update.clone());
        self.end.publish(update);
    }

    fn next(&mut self, timeout: Duration) -> anyhow::Result<Option<RolloutChunk>> {
        match self.end.recv_timeout(timeout) {
            Some(mut c) => {
                // The threads run this learner's policies and no other.
                c.learner_session = self.hub.session();
                let (actor, sequence) = (c.actor_id, c.sequence);
                match self.hub.admit(c, Via::InProcess) {
                    Ok(c) => Ok(Some(c)),
                    Err(RejectReason::Stale) => Ok(None),
                    // The threads run this process's own simulator, so anything else is a
                    // bug, not a hostile peer; and a synchronous actor whose chunk is dropped
                    // waits for a policy that would never come.
                    Err(reason) => anyhow::bail!(
                        "the in-process actor {actor}'s chunk {sequence} was refused: {reason} \
                         (the simulator produced what the run's checks do not accept)"
                    ),
                }
            }
            None if self.handles.iter().all(|h| h.is_finished()) => {
                anyhow::bail!("every actor has stopped")
            }
            None => Ok(None),
        }
    }

    fn hub(&self) -> &Hub {
        &self.hub
    }

    fn resume_states(&self) -> Option<BTreeMap<u32, ActorResume>> {
        Some(self.end.resume_states())
    }
}

impl Trainer {
    /// Trains until the episode or step budget is spent or `stop` is set, calling
    /// `on_update` after every update. Actors run as threads over the in-process transport;
    /// a curriculum's warm-up runs first, in its environment, and the run's environment's
    /// actors then start afresh.
    pub fn run(
        &mut self,
        stop: &AtomicBool,
        mut on_update: impl FnMut(&Progress),
    ) -> anyhow::Result<RunSummary> {
        let start = Instant::now();
        loop {
            let env = self.phase_env();
            // Actors saved in the warm-up's environment (a run stopped at the switch) start
            // afresh in the run's.
            let kind = EnvKind::from_number(env)?;
            self.actor_states
                .retain(|_, a| a.envs.worlds.iter().all(|w| w.env == kind));
            let mut summary = self.run_phase(env, stop, &mut on_update)?;
            if self.phase_env() == env || stop.load(std::sync::atomic::Ordering::Relaxed) {
                summary.seconds = start.elapsed().as_secs_f64();
                return Ok(summary);
            }
        }
    }

    /// [`Trainer::run`] in environment `env` until the budget is spent, `stop` is set or
    /// the curriculum moves on.
    fn run_phase(
        &mut self,
        env: u8,
        stop: &AtomicBool,
        on_update: impl FnMut(&Progress),
    ) -> anyhow::Result<RunSummary> {
        anyhow::ensure!(
            self.cfg.actors >= 1,
            "in-process training needs at least one actor"
        );
        if self.done() {
            // A resumed run that has spent its budget: nothing to collect, and actors
            // started only to be disconnected would fail.
            let start = Instant::now();
            let last = self.progress(start, 0.0, UpdateStats::default(), 0.0);
            return Ok(self.summary(start, last));
        }
        let world = Arc::new(self.cfg.sim.world.clone());
        let rewards = Arc::new(RewardModel::new(self.cfg.sim.reward.clone())?);
        let env = EnvKind::from_number(env)?;
        let end = in_process(self.cfg.actors * 2);
        let hub = Hub::new(HubConfig::for_run(&self.cfg, self.cfg.actors as u32)?);
        let mut handles = Vec::new();
        for id in 0..self.cfg.actors {
            let cfg = ActorConfig {
                actor_id: id as u32,
                env,
                envs: self.cfg.envs_per_actor,
                horizon: self.cfg.horizon,
                seed: sim_core::derive_seed(self.cfg.seed, 1 + id as u64),
                synchronous: self.cfg.max_policy_lag == 0,
            };
            let mut transport = end.connect();
            let (world, rewards) = (world.clone(), rewards.clone());
            let resume = self.actor_states.get(&(id as u32)).cloned();
            hub.register_in_process(id as u32);
            handles.push(std::thread::spawn(move || -> anyhow::Result<()> {
                let mut actor = match resume {
                    Some(state) => ActorLoop::resume(
                        cfg,
                        world,
                        rewards,
                        state,
                        &mut transport,
                        Device::default(),
                    )?,
                    None => ActorLoop::new(cfg, world, rewards, &mut transport, Device::default())?,
                };
                actor.run(&mut transport)?;
                Ok(())
            }));
        }
        let mut source = Threads {
            end: &end,
            hub,
            handles: &handles,
        };
        let result = self.run_on(&mut source, stop, on_update);
        end.close();
        for h in handles {
            match h.join() {
                Ok(r) => r?,
                Err(_) => anyhow::bail!("an actor thread panicked"),
            }
        }
        result
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::TrainConfig;
    use actor::Transport;

    #[test]
    fn a_chunk_of_its_own_actor_that_the_hub_refuses_ends_the_run_naming_why() {
        let hub = Hub::new(HubConfig::for_run(&TrainConfig::default(), 1).unwrap());
        hub.register_in_process(0);
        let end = in_process(4);
        let mut threads = Threads {
            end: &end,
            hub,
            handles: &[],
        };
        threads.publish(PolicyUpdate {
            version: 0,
            blob: Arc::new(vec![]),
        });
        let mut actor = end.connect();
        actor.send(super::super::tests::chunk()).unwrap();
        let good = threads.next(Duration::from_secs(5)).unwrap();
        assert!(good.is_some(), "a good chunk is admitted");

        let mut bad = super::super::tests::chunk();
        bad.sequence = 1;
        bad.rewards[0] = f32::NAN;
        actor.send(bad).unwrap();
        // Dropping it instead would leave a synchronous actor waiting for a policy forever.
        let err = threads
            .next(Duration::from_secs(5))
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("actor 0's chunk 1 was refused: a non-finite value"),
            "{err}"
        );
    }
}
