//! Inference with a trained policy: a blob loaded onto a non-autodiff device, its action
//! means for raw states, and sampling from its Gaussian.
//!
//! Everything that acts with a policy goes through [`LoadedPolicy`] — the actors, the
//! policy-query service and `learner eval`/`render` — so each feeds the network the features
//! the blob names and draws its samples the same way.

use burn::tensor::{Tensor, TensorData};
use rand::Rng;
use rand_distr::{Distribution, StandardNormal};

use crate::host::{HostActor, on_cpu_backend};
use crate::{Actor, Device, Encoding, ObsNormalizer, PolicyBlob, PolicyError, Prior, gaussian};

/// A policy ready for inference: the actor network, its input encoding and its normaliser.
pub struct LoadedPolicy {
    /// The network.
    actor: Actor,
    /// The features it reads, computed from the state.
    pub encoding: Encoding,
    /// The controller whose action its means include.
    pub prior: Prior,
    /// The share of the controller's action (ΔVx, ΔWz) its means include.
    pub prior_gain: [f32; 2],
    /// The revision of the prior's controller ([`crate::prior::PRIOR_REVISION`]).
    pub prior_revision: u32,
    /// The normaliser of those features.
    pub normalizer: ObsNormalizer,
    /// Its version.
    pub version: u64,
    state_dim: usize,
    action_dim: usize,
    log_std: Vec<f32>,
    /// The mean network on the host, when the device is the CPU backend.
    host: Option<HostActor>,
}

impl LoadedPolicy {
    /// Decodes an encoded blob and loads it onto `device`; refuses a policy that does not
    /// read states of `state_dim` values or act in `action_dim`.
    pub fn from_blob(
        bytes: &[u8],
        state_dim: usize,
        action_dim: usize,
        device: &Device,
    ) -> Result<Self, PolicyError> {
        let blob = PolicyBlob::decode(bytes)?;
        if blob.header.obs_dim != state_dim || blob.header.action_dim != action_dim {
            return Err(PolicyError::Shape(format!(
                "the policy reads {} values and acts in {}; this world's state has {state_dim} \
                 and its action {action_dim}",
                blob.header.obs_dim, blob.header.action_dim
            )));
        }
        let actor = blob.actor(device)?;
        let h = blob.header;
        Ok(Self::from_parts(
            actor,
            h.encoding,
            h.normalizer,
            h.version,
            state_dim,
            action_dim,
        )?
        .with_prior(h.prior, h.prior_gain, h.prior_revision))
    }

    /// A policy of an actor in memory (a trainer's own), without encoding it into a blob:
    /// `actor` reads `encoding`'s features of `state_dim` values, normalised by `normalizer`.
    pub fn from_parts(
        actor: Actor,
        encoding: Encoding,
        normalizer: ObsNormalizer,
        version: u64,
        state_dim: usize,
        action_dim: usize,
    ) -> Result<Self, PolicyError> {
        let log_std = actor
            .log_std()
            .into_data()
            .try_to_vec::<f32>()
            .map_err(|e| PolicyError::Record(format!("{e:?}")))?;
        let device = actor.log_std().device();
        let host = on_cpu_backend(&device).then(|| HostActor::new(&actor));
        Ok(Self {
            host,
            actor,
            encoding,
            prior: Prior::None,
            prior_gain: crate::prior::FULL_GAIN,
            prior_revision: crate::prior::PRIOR_REVISION,
            normalizer,
            version,
            state_dim,
            action_dim,
            log_std,
        })
    }

    /// The same policy with `prior`'s action at `revision` times `gain` (per component)
    /// added to its means.
    pub fn with_prior(mut self, prior: Prior, gain: [f32; 2], revision: u32) -> Self {
        self.prior = prior;
        self.prior_gain = gain;
        self.prior_revision = revision;
        self
    }

    /// Values per state.
    pub fn state_dim(&self) -> usize {
        self.state_dim
    }

    /// Values per action.
    pub fn action_dim(&self) -> usize {
        self.action_dim
    }

    /// Action means for raw states (rows of [`LoadedPolicy::state_dim`] values, encoded and
    /// normalised here), one row of [`LoadedPolicy::action_dim`] values per state: the
    /// network's output plus the prior's action.
    pub fn means(&self, raw: &[f32], device: &Device) -> Vec<f32> {
        let mut means = self.network_means(raw, device);
        self.prior.add(
            self.prior_revision,
            self.prior_gain,
            raw,
            self.state_dim,
            &mut means,
            1.0,
        );
        means
    }

    fn network_means(&self, raw: &[f32], device: &Device) -> Vec<f32> {
        let n = raw.len() / self.state_dim;
        let features = self.encoding.encode(raw, self.state_dim);
        let mut norm = vec![0.0; features.len()];
        self.normalizer.normalize(&features, &mut norm);
        if let Some(host) = &self.host {
            return host.means(&norm, n);
        }
        let width = self.encoding.width(self.state_dim);
        let obs = Tensor::<2>::from_data(TensorData::new(norm, [n, width]), device);
        self.actor
            .forward(obs)
            .into_data()
            .try_to_vec::<f32>()
            .expect("f32 means")
    }

    /// The state-independent log-std, one per action dimension.
    pub fn log_std(&self) -> &[f32] {
        &self.log_std
    }

    /// Draws an action a ~ N(mean, σ²) into `action` (one standard normal per dimension, in
    /// order) and returns log π(a | s).
    pub fn sample<R: Rng + ?Sized>(&self, mean: &[f32], rng: &mut R, action: &mut [f32]) -> f32 {
        for ((slot, m), ls) in action.iter_mut().zip(mean).zip(&self.log_std) {
            let eps: f32 = StandardNormal.sample(rng);
            *slot = m + ls.exp() * eps;
        }
        gaussian::log_prob_f32(mean, &self.log_std, action)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::{ActorCritic, PolicyHeader, Preset};
    use rand::SeedableRng;

    fn blob(encoding: Encoding) -> Vec<u8> {
        blob_with(encoding, Prior::None, crate::prior::FULL_GAIN)
    }

    fn blob_with(encoding: Encoding, prior: Prior, prior_gain: [f32; 2]) -> Vec<u8> {
        let device = Device::default();
        let width = encoding.width(11);
        let model = ActorCritic::new(&Preset::cpu(), width, 2, 3, &device);
        let mut normalizer = ObsNormalizer::new(width);
        normalizer.stats.update(&vec![0.5; 4 * width]);
        let header = PolicyHeader {
            preset: Preset::cpu(),
            encoding,
            prior,
            prior_gain,
            prior_revision: crate::prior::PRIOR_REVISION,
            obs_dim: 11,
            action_dim: 2,
            version: 7,
            normalizer,
        };
        PolicyBlob::new(&model.actor, header).unwrap().encode()
    }

    #[test]
    fn a_blob_loads_with_its_version_and_encoding_and_acts_per_state() {
        let p = LoadedPolicy::from_blob(&blob(Encoding::Egocentric), 11, 2, &Device::default())
            .unwrap();
        assert_eq!((p.version, p.encoding), (7, Encoding::Egocentric));
        let means = p.means(&[0.1; 3 * 11], &Device::default());
        assert_eq!(means.len(), 6);
        assert!(means.iter().all(|m| m.is_finite()));
    }

    #[test]
    fn a_blob_with_the_baseline_prior_adds_its_share_of_the_controllers_action() {
        let device = Device::default();
        let mut states = vec![0.5f32; 2 * 11];
        states[3] = 1.0; // the first state's goal 1 rad to the left
        states[11 + 5] = 0.2; // the second already at full speed
        let plain = LoadedPolicy::from_blob(&blob(Encoding::Egocentric), 11, 2, &device).unwrap();
        let gain = [0.5, 0.25];
        let with = blob_with(Encoding::Egocentric, Prior::Baseline, gain);
        let p = LoadedPolicy::from_blob(&with, 11, 2, &device).unwrap();
        assert_eq!((p.prior, p.prior_gain), (Prior::Baseline, gain));
        let (a, b) = (plain.means(&states, &device), p.means(&states, &device));
        let controller = sim_core::Baseline::default();
        for (i, s) in states.chunks_exact(11).enumerate() {
            let want = controller.act(s.try_into().unwrap());
            for d in 0..2 {
                assert!((b[2 * i + d] - a[2 * i + d] - gain[d] * want[d]).abs() < 1e-6);
            }
        }
        assert_ne!(a, b);
    }

    #[test]
    fn a_policy_for_another_state_or_action_is_refused() {
        let bytes = blob(Encoding::Raw);
        let e = LoadedPolicy::from_blob(&bytes, 12, 2, &Device::default())
            .err()
            .unwrap();
        assert!(e.to_string().contains("reads 11 values"), "{e}");
        assert!(LoadedPolicy::from_blob(&bytes, 11, 3, &Device::default()).is_err());
    }

    #[test]
    fn a_sample_is_the_mean_plus_sigma_times_a_standard_normal_with_its_log_prob() {
        let p = LoadedPolicy::from_blob(&blob(Encoding::Raw), 11, 2, &Device::default()).unwrap();
        let mean = [0.3, -0.2];
        let mut rng = rand_pcg::Pcg64Mcg::seed_from_u64(5);
        let mut action = [0.0; 2];
        let lp = p.sample(&mean, &mut rng, &mut action);
        let mut again = rand_pcg::Pcg64Mcg::seed_from_u64(5);
        for (d, a) in action.iter().enumerate() {
            let eps: f32 = StandardNormal.sample(&mut again);
            assert_eq!(*a, mean[d] + p.log_std()[d].exp() * eps);
        }
        assert_eq!(lp, gaussian::log_prob_f32(&mean, p.log_std(), &action));
    }
}
