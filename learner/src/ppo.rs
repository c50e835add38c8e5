//! PPO's losses and update (Schulman et al. 2017, Algorithm 1), following CleanRL's
//! `ppo_continuous_action.py`: clipped surrogate (Eq. 7), clipped value loss, entropy bonus,
//! per-minibatch advantage normalisation, a global gradient-norm clip over all parameters,
//! Adam; approx-KL and clip fraction as diagnostics.

use burn::module::{Module, ModuleVisitor, Param};
use burn::optim::{AdamConfig, GradientsParams, ModuleOptimizer};
use burn::tensor::{Tensor, TensorData};
use rand::SeedableRng;
use rand::seq::SliceRandom;
use rand_pcg::Pcg64Mcg;
use serde::{Deserialize, Serialize};

use policy::{ActorCritic, Device, gaussian};

use crate::fused::FusedPpo;

/// PPO hyperparameters (SPEC §10). Paper: ε, γ, learning rate; the rest started from
/// CleanRL, and the CPU preset's minibatches, value clip and learning-rate anneal were
/// chosen by the search in docs/learner.md.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PpoConfig {
    /// Clip ε of the surrogate and of the value loss: 0.2 (paper).
    pub clip_eps: f32,
    /// Discount γ: 0.99 (paper).
    pub gamma: f32,
    /// GAE λ: 0.95.
    pub gae_lambda: f32,
    /// Adam learning rate: 3e-5 (the paper's 1e-4 moves the policy off the `detour` prior's
    /// action and arrives 7–12 points less often in Env 2 and 4; docs/learner.md).
    pub learning_rate: f64,
    /// Anneal the learning rate linearly to 0 over the run's budget (episodes or steps,
    /// whichever is nearer its end), as CleanRL does: true.
    pub anneal_lr: bool,
    /// Adam ε: 1e-5.
    pub adam_eps: f32,
    /// Epochs over each batch: 10.
    pub epochs: usize,
    /// Minibatches per epoch: 8 (of 128 transitions with the default 16 × 64 batch).
    pub minibatches: usize,
    /// Value-loss coefficient: 0.5.
    pub vf_coef: f32,
    /// Entropy coefficient: 0.
    pub ent_coef: f32,
    /// Global gradient-norm clip: 0.5.
    pub max_grad_norm: f64,
    /// Clip the value loss around the old values: false (ε is in scaled-reward units there,
    /// and the clip slowed the critic; measured in docs/learner.md).
    pub clip_value_loss: bool,
    /// Normalise advantages per minibatch: true.
    pub norm_adv: bool,
    /// Stop an update's epochs early when approx-KL exceeds this; none by default.
    pub target_kl: Option<f64>,
    /// Clip of the scaled rewards: 10.
    pub reward_clip: f32,
    /// Which code runs the update: `auto` (the fused path on the CPU backend, burn's graph
    /// on the others).
    pub engine: Engine,
    /// The critic's warm-up: the run's first this many updates train the critic alone and
    /// hold the actor (its weights, log-std and Adam moments) as it started, so the actor's
    /// first steps follow advantages from a critic that has fit the prior's returns rather
    /// than from a random one: 60, measured under the detour prior (docs/learner.md; on
    /// the one seed measured, the network alone learned better with 0). 0 trains both from
    /// the first update, as the paper's Algorithm 1 does.
    pub critic_warmup_updates: u64,
}

/// The code that runs a PPO update. Both compute the same losses, gradients and Adam steps
/// (the fused path's tests check it against burn's); they differ in float rounding only,
/// so a seed's run is reproducible on one engine, not across them.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum Engine {
    /// [`Engine::Fused`] when burn's device is the CPU backend (`--device cpu`), else
    /// [`Engine::Burn`].
    #[default]
    Auto,
    /// burn's autodiff graph and optimiser, on whichever backend `--device` chose.
    Burn,
    /// [`crate::fused`]: forward, backward and Adam on the host, for the MLPs of every
    /// preset; several times faster than burn at the CPU preset's shapes.
    Fused,
}

impl Engine {
    /// `Auto` resolved for burn's default device.
    pub fn resolve(self) -> Engine {
        match self {
            Engine::Auto if policy::host::on_cpu_backend(&Device::default()) => Engine::Fused,
            Engine::Auto => Engine::Burn,
            e => e,
        }
    }
}

impl PpoConfig {
    /// Whether the update that makes policy version `version + 1` trains the actor: not
    /// during the critic's warm-up.
    pub fn trains_actor(&self, version: u64) -> bool {
        version >= self.critic_warmup_updates
    }

    /// Refuses values PPO cannot train with — a NaN, a non-positive rate or clip, a
    /// discount outside (0, 1] — naming the field (`ppo.<field>`).
    pub fn validate(&self) -> Result<(), String> {
        let positive = [
            ("clip_eps", f64::from(self.clip_eps)),
            ("learning_rate", self.learning_rate),
            ("adam_eps", f64::from(self.adam_eps)),
            ("max_grad_norm", self.max_grad_norm),
            ("reward_clip", f64::from(self.reward_clip)),
            ("target_kl", self.target_kl.unwrap_or(1.0)),
        ];
        let unit = [
            ("gamma", f64::from(self.gamma), 0.0, false),
            ("gae_lambda", f64::from(self.gae_lambda), 0.0, true),
        ];
        for (name, v) in positive {
            if !(v.is_finite() && v > 0.0) {
                return Err(format!("ppo.{name} must be finite and positive, not {v}"));
            }
        }
        for (name, v, lo, lo_included) in unit {
            let above = if lo_included { v >= lo } else { v > lo };
            if !(v.is_finite() && above && v <= 1.0) {
                return Err(format!(
                    "ppo.{name} must be in {}{lo}, 1], not {v}",
                    if lo_included { "[" } else { "(" }
                ));
            }
        }
        for (name, v) in [("vf_coef", self.vf_coef), ("ent_coef", self.ent_coef)] {
            if !(v.is_finite() && v >= 0.0) {
                return Err(format!("ppo.{name} must be finite and ≥ 0, not {v}"));
            }
        }
        if self.epochs == 0 || self.minibatches == 0 {
            return Err("ppo.epochs and ppo.minibatches must be at least 1".into());
        }
        Ok(())
    }
}

impl Default for PpoConfig {
    fn default() -> Self {
        Self {
            clip_eps: 0.2,
            gamma: 0.99,
            gae_lambda: 0.95,
            learning_rate: 3e-5,
            anneal_lr: true,
            adam_eps: 1e-5,
            epochs: 10,
            minibatches: 8,
            vf_coef: 0.5,
            ent_coef: 0.0,
            max_grad_norm: 0.5,
            clip_value_loss: false,
            norm_adv: true,
            target_kl: None,
            reward_clip: 10.0,
            engine: Engine::Auto,
            critic_warmup_updates: 60,
        }
    }
}

/// L^CLIP as a loss to minimise (PPO Eq. 7, negated): mean(max(−Â·ρ, −Â·clip(ρ, 1 − ε, 1 + ε))).
pub fn clipped_surrogate(ratio: Tensor<1>, advantages: Tensor<1>, eps: f32) -> Tensor<1> {
    let unclipped = -advantages.clone() * ratio.clone();
    let clipped = -advantages * ratio.clamp(1.0 - eps, 1.0 + eps);
    unclipped.max_pair(clipped).mean()
}

/// Value loss ½·mean((V − R)²), or with clipping (CleanRL) ½·mean(max((V − R)²,
/// (V_old + clip(V − V_old, ±ε) − R)²)).
pub fn value_loss(
    values: Tensor<1>,
    old_values: Tensor<1>,
    returns: Tensor<1>,
    eps: f32,
    clip: bool,
) -> Tensor<1> {
    let unclipped = (values.clone() - returns.clone()).powf_scalar(2.0);
    if !clip {
        return unclipped.mean().mul_scalar(0.5);
    }
    let clipped = old_values.clone() + (values - old_values).clamp(-eps, eps);
    let clipped = (clipped - returns).powf_scalar(2.0);
    unclipped.max_pair(clipped).mean().mul_scalar(0.5)
}

struct SquaredNorm<'a> {
    grads: &'a GradientsParams,
    sums: Vec<Tensor<1>>,
}

impl ModuleVisitor for SquaredNorm<'_> {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        if let Some(g) = self.grads.get::<D>(param.id) {
            self.sums.push(g.powf_scalar(2.0).sum());
        }
    }
}

struct Scale<'a> {
    grads: &'a mut GradientsParams,
    factor: f32,
}

impl ModuleVisitor for Scale<'_> {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        if let Some(g) = self.grads.remove::<D>(param.id) {
            self.grads.register(param.id, g.mul_scalar(self.factor));
        }
    }
}

/// Removes every parameter of a module from `grads`, so that Adam leaves it as it is.
struct DropGrads<'a> {
    grads: &'a mut GradientsParams,
}

impl ModuleVisitor for DropGrads<'_> {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        self.grads.remove::<D>(param.id);
    }
}

/// ‖g‖₂ over every parameter of `module` together.
pub fn global_grad_norm<M: Module>(module: &M, grads: &GradientsParams) -> f64 {
    let mut v = SquaredNorm {
        grads,
        sums: Vec::new(),
    };
    module.visit(&mut v);
    if v.sums.is_empty() {
        return 0.0;
    }
    // One read of every parameter's sum, added in f64 in parameter order.
    Tensor::cat(v.sums, 0)
        .into_data()
        .iter::<f32>()
        .map(f64::from)
        .sum::<f64>()
        .sqrt()
}

/// Scales all gradients by min(1, max_norm / ‖g‖) — the global clip of
/// `torch.nn.utils.clip_grad_norm_` — and returns the norm before clipping.
pub fn clip_global_grad_norm<M: Module>(
    module: &M,
    grads: &mut GradientsParams,
    max_norm: f64,
) -> f64 {
    let norm = global_grad_norm(module, grads);
    if norm > max_norm && norm.is_finite() {
        let mut v = Scale {
            grads,
            factor: (max_norm / (norm + 1e-6)) as f32,
        };
        module.visit(&mut v);
    }
    norm
}

/// One flattened PPO batch: B transitions.
#[derive(Clone, Debug, Default)]
pub struct Batch {
    /// Observation length.
    pub obs_dim: usize,
    /// Action length.
    pub action_dim: usize,
    /// Normalised observations, [B, obs_dim].
    pub observations: Vec<f32>,
    /// Raw sampled actions, [B, action_dim].
    pub actions: Vec<f32>,
    /// Behaviour log-probabilities, [B].
    pub log_probs: Vec<f32>,
    /// GAE advantages, [B].
    pub advantages: Vec<f32>,
    /// Returns = advantages + values, [B].
    pub returns: Vec<f32>,
    /// Values at collection, [B].
    pub values: Vec<f32>,
}

impl Batch {
    /// Appends `other`'s rows (of the same widths).
    pub fn append(&mut self, mut other: Batch) {
        debug_assert!(other.obs_dim == self.obs_dim && other.action_dim == self.action_dim);
        self.observations.append(&mut other.observations);
        self.actions.append(&mut other.actions);
        self.log_probs.append(&mut other.log_probs);
        self.advantages.append(&mut other.advantages);
        self.returns.append(&mut other.returns);
        self.values.append(&mut other.values);
    }

    /// Number of transitions.
    pub fn len(&self) -> usize {
        self.log_probs.len()
    }

    /// True when empty.
    pub fn is_empty(&self) -> bool {
        self.log_probs.is_empty()
    }

    /// Rows `idx`, gathered into a minibatch, advantages standardised over it when
    /// `norm_adv`.
    pub fn rows(&self, idx: &[usize], norm_adv: bool) -> Batch {
        let n = idx.len();
        let mut advantages = gather(&self.advantages, 1, idx);
        if norm_adv && n > 1 {
            let mean = advantages.iter().sum::<f32>() / n as f32;
            let sd = (advantages.iter().map(|a| (a - mean).powi(2)).sum::<f32>() / (n - 1) as f32)
                .sqrt();
            advantages
                .iter_mut()
                .for_each(|a| *a = (*a - mean) / (sd + 1e-8));
        }
        Batch {
            obs_dim: self.obs_dim,
            action_dim: self.action_dim,
            observations: gather(&self.observations, self.obs_dim, idx),
            actions: gather(&self.actions, self.action_dim, idx),
            log_probs: gather(&self.log_probs, 1, idx),
            advantages,
            returns: gather(&self.returns, 1, idx),
            values: gather(&self.values, 1, idx),
        }
    }
}

/// What one update measured (means over the minibatches it ran).
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct UpdateStats {
    /// Clipped-surrogate loss.
    pub policy_loss: f64,
    /// Value loss.
    pub value_loss: f64,
    /// Policy entropy.
    pub entropy: f64,
    /// Approximate KL(π_old ‖ π) = mean((ρ − 1) − log ρ).
    pub approx_kl: f64,
    /// Fraction of samples with |ρ − 1| > ε.
    pub clip_fraction: f64,
    /// Gradient norm before clipping.
    pub grad_norm: f64,
    /// Epochs run (fewer than configured when the KL target stopped it).
    pub epochs: usize,
    /// Minibatch steps skipped because their loss or gradient was not finite (the weights
    /// were left as they were); the means above are over the steps taken.
    #[serde(default)]
    pub skipped_steps: usize,
    /// Minibatch steps taken.
    #[serde(default)]
    pub steps: usize,
}

fn gather(src: &[f32], width: usize, idx: &[usize]) -> Vec<f32> {
    let mut out = Vec::with_capacity(idx.len() * width);
    for &i in idx {
        out.extend_from_slice(&src[i * width..(i + 1) * width]);
    }
    out
}

/// What one minibatch step measured.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct StepStats {
    /// Clipped-surrogate loss.
    pub policy_loss: f64,
    /// Value loss.
    pub value_loss: f64,
    /// Policy entropy.
    pub entropy: f64,
    /// Approximate KL.
    pub approx_kl: f64,
    /// Fraction of rows with |ρ − 1| > ε.
    pub clip_fraction: f64,
    /// Gradient norm before clipping.
    pub grad_norm: f64,
}

impl StepStats {
    /// Whether the step may change the weights: one NaN step would poison them, every policy
    /// published after it and every chunk collected with them.
    pub fn finite(&self) -> bool {
        self.grad_norm.is_finite()
            && self.policy_loss.is_finite()
            && self.value_loss.is_finite()
            && self.approx_kl.is_finite()
    }
}

/// The epochs × shuffled minibatches of one PPO update (Algorithm 1's inner loop), with
/// `step` taking one minibatch step — `None` when it skipped it for a non-finite loss or
/// gradient. `on_step` is called before every step, taken or skipped (the trainer's
/// heartbeat). Returns the means over the steps taken.
pub fn run_epochs(
    batch: &Batch,
    cfg: &PpoConfig,
    rng: &mut Pcg64Mcg,
    on_step: &mut dyn FnMut(),
    step: &mut dyn FnMut(&Batch) -> Option<StepStats>,
) -> UpdateStats {
    let b = batch.len();
    let mb = (b / cfg.minibatches.max(1)).max(1);
    let mut order: Vec<usize> = (0..b).collect();
    let mut stats = UpdateStats::default();
    'epochs: for _ in 0..cfg.epochs {
        order.shuffle(rng);
        let mut epoch_kl = 0.0;
        let mut epoch_n = 0;
        for idx in order.chunks(mb) {
            on_step();
            let Some(s) = step(&batch.rows(idx, cfg.norm_adv)) else {
                stats.skipped_steps += 1;
                continue;
            };
            stats.policy_loss += s.policy_loss;
            stats.value_loss += s.value_loss;
            stats.entropy += s.entropy;
            stats.approx_kl += s.approx_kl;
            stats.clip_fraction += s.clip_fraction;
            stats.grad_norm += s.grad_norm;
            stats.steps += 1;
            epoch_kl += s.approx_kl;
            epoch_n += 1;
        }
        stats.epochs += 1;
        if let Some(target) = cfg.target_kl
            && epoch_kl / epoch_n as f64 > target
        {
            break 'epochs;
        }
    }
    let c = stats.steps.max(1) as f64;
    for x in [
        &mut stats.policy_loss,
        &mut stats.value_loss,
        &mut stats.entropy,
        &mut stats.approx_kl,
        &mut stats.clip_fraction,
        &mut stats.grad_norm,
    ] {
        *x /= c;
    }
    stats
}

/// The minibatch's loss on burn's autodiff graph — PPO Eq. 9 as a loss to minimise,
/// L^CLIP + c_v·L^V − c_e·H — and its diagnostics (the gradient norm left 0).
pub fn burn_loss(
    model: &ActorCritic,
    mb: &Batch,
    cfg: &PpoConfig,
    device: &Device,
) -> (Tensor<1>, StepStats) {
    let (n, obs_dim, action_dim) = (mb.len(), mb.obs_dim, mb.action_dim);
    let t1 = |v: &[f32]| Tensor::<1>::from_data(TensorData::new(v.to_vec(), [v.len()]), device);
    let obs = Tensor::<2>::from_data(
        TensorData::new(mb.observations.clone(), [n, obs_dim]),
        device,
    );
    let act = Tensor::<2>::from_data(TensorData::new(mb.actions.clone(), [n, action_dim]), device);

    let mean = model.actor.forward(obs.clone());
    let log_std = model.actor.log_std();
    let logp = gaussian::log_prob(mean, log_std.clone(), act);
    let log_ratio = logp - t1(&mb.log_probs);
    let ratio = log_ratio.clone().exp();
    let pg = clipped_surrogate(ratio.clone(), t1(&mb.advantages), cfg.clip_eps);
    let v = value_loss(
        model.value(obs),
        t1(&mb.values),
        t1(&mb.returns),
        cfg.clip_eps,
        cfg.clip_value_loss,
    );
    let ent = gaussian::entropy(log_std);
    let loss =
        pg.clone() + v.clone().mul_scalar(cfg.vf_coef) - ent.clone().mul_scalar(cfg.ent_coef);

    let kl = ((ratio.clone() - 1.0) - log_ratio).mean();
    let clipped = (ratio - 1.0)
        .abs()
        .greater_elem(cfg.clip_eps)
        .float()
        .mean();
    // The diagnostics in one read rather than one per value.
    let read = Tensor::cat(vec![pg, v, kl, clipped, ent], 0).into_data();
    let [policy_loss, value_loss, approx_kl, clip_fraction, entropy] = read
        .as_slice::<f32>()
        .expect("f32 diagnostics")
        .try_into()
        .map(|d: [f32; 5]| d.map(f64::from))
        .expect("five diagnostics");
    let stats = StepStats {
        policy_loss,
        value_loss,
        entropy,
        approx_kl,
        clip_fraction,
        grad_norm: 0.0,
    };
    (loss, stats)
}

/// One minibatch step on burn: [`burn_loss`], backward, the global gradient-norm clip and
/// Adam — of the critic alone unless `actor_learns` — or, when a value is not finite, the
/// model as it was and `None`.
pub fn burn_step(
    model: ActorCritic,
    optim: &mut ModuleOptimizer,
    mb: &Batch,
    cfg: &PpoConfig,
    actor_learns: bool,
    device: &Device,
) -> (ActorCritic, Option<StepStats>) {
    let (loss, mut stats) = burn_loss(&model, mb, cfg, device);
    let mut grads = GradientsParams::from_grads(loss.backward(), &model);
    stats.grad_norm = clip_global_grad_norm(&model, &mut grads, cfg.max_grad_norm);
    if !stats.finite() {
        return (model, None);
    }
    if !actor_learns {
        // Adam steps only the parameters that have a gradient, and keeps no moments for
        // the others.
        model.actor.visit(&mut DropGrads { grads: &mut grads });
    }
    (optim.step(cfg.learning_rate, model, grads), Some(stats))
}

/// Runs one PPO update on `model` (on an autodiff device) with burn's graph and optimiser —
/// of the critic alone unless `actor_learns` —; returns the updated model and the
/// diagnostics. `on_step` is called before every minibatch step, taken or skipped (the
/// trainer's heartbeat).
#[allow(clippy::too_many_arguments)] // the fused path's arguments, and burn's device
pub fn update(
    model: ActorCritic,
    optim: &mut ModuleOptimizer,
    batch: &Batch,
    cfg: &PpoConfig,
    actor_learns: bool,
    rng: &mut Pcg64Mcg,
    device: &Device,
    on_step: &mut dyn FnMut(),
) -> (ActorCritic, UpdateStats) {
    let mut model = Some(model);
    let stats = run_epochs(batch, cfg, rng, on_step, &mut |mb| {
        let taken = model.take().expect("model");
        let (m, stats) = burn_step(taken, optim, mb, cfg, actor_learns, device);
        model = Some(m);
        stats
    });
    (model.expect("model"), stats)
}

/// Runs one PPO update on the fused path (the same minibatches as [`update`] for the same
/// RNG state); the weights stay in `fused`.
pub fn update_fused(
    fused: &mut FusedPpo,
    batch: &Batch,
    cfg: &PpoConfig,
    actor_learns: bool,
    rng: &mut Pcg64Mcg,
    on_step: &mut dyn FnMut(),
) -> UpdateStats {
    fused.run_steps(cfg, cfg.learning_rate, actor_learns, |step| {
        run_epochs(batch, cfg, rng, on_step, step)
    })
}

/// The Adam optimiser of SPEC §10 (ε = 1e-5).
pub fn adam(cfg: &PpoConfig) -> ModuleOptimizer {
    AdamConfig::new().with_epsilon(cfg.adam_eps).init()
}

/// A seeded RNG for minibatch shuffling.
pub fn shuffle_rng(seed: u64) -> Pcg64Mcg {
    Pcg64Mcg::seed_from_u64(seed)
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::module::Module;
    use policy::Preset;

    fn dev() -> Device {
        Device::default()
    }

    fn t(v: &[f32]) -> Tensor<1> {
        Tensor::from_data(TensorData::new(v.to_vec(), [v.len()]), &dev())
    }

    fn scalar(x: Tensor<1>) -> f32 {
        x.into_scalar::<f32>()
    }

    #[test]
    fn clipped_surrogate_clips_on_both_sides() {
        // A > 0: the gain is capped at ρ = 1 + ε; A < 0: at ρ = 1 − ε; inside: plain −Aρ.
        let eps = 0.2;
        let l = |r: f32, a: f32| scalar(clipped_surrogate(t(&[r]), t(&[a]), eps));
        assert!((l(1.5, 2.0) - (-2.0 * 1.2)).abs() < 1e-6); // clipped above
        assert!((l(0.5, 2.0) - (-2.0 * 0.5)).abs() < 1e-6); // pessimistic: unclipped is worse
        assert!((l(0.5, -2.0) - (2.0 * 0.8)).abs() < 1e-6); // clipped below
        assert!((l(1.5, -2.0) - (2.0 * 1.5)).abs() < 1e-6); // pessimistic: unclipped is worse
        assert!((l(1.1, 3.0) - (-3.3)).abs() < 1e-6); // inside the trust region
        let both = scalar(clipped_surrogate(t(&[1.5, 0.5]), t(&[2.0, -2.0]), eps));
        assert!((both - (-2.4 + 1.6) / 2.0).abs() < 1e-6);
    }

    #[test]
    fn value_loss_clipped_and_unclipped() {
        let v = t(&[1.0, 3.0]);
        let old = t(&[0.0, 2.9]);
        let ret = t(&[2.0, 3.0]);
        // Unclipped: ½·mean(1², 0²) = 0.25.
        assert!(
            (scalar(value_loss(v.clone(), old.clone(), ret.clone(), 0.2, false)) - 0.25).abs()
                < 1e-6
        );
        // Clipped: sample 0's clipped value 0.2 → (0.2 − 2)² = 3.24 > 1; sample 1: 3.0 stays
        // (|3 − 2.9| < 0.2) → 0. ½·mean(3.24, 0) = 0.81.
        assert!((scalar(value_loss(v, old, ret, 0.2, true)) - 0.81).abs() < 1e-5);
    }

    #[test]
    fn global_grad_norm_covers_all_parameters_and_clips_them_together() {
        let device = dev().autodiff();
        let model = ActorCritic::new(
            &Preset {
                name: "t".into(),
                hidden: vec![4],
                activation: policy::Activation::Relu,
            },
            3,
            2,
            1,
            &device,
        );
        let obs = Tensor::<2>::from_data(
            TensorData::new(vec![0.5f32, -1.0, 2.0, 1.0, 0.0, -0.5], [2, 3]),
            &device,
        );
        let loss = model.value(obs.clone()).sum()
            + model.actor.forward(obs).sum().mul_scalar(3.0)
            + model.actor.log_std().sum();
        let mut grads = GradientsParams::from_grads(loss.backward(), &model);
        let norm = global_grad_norm(&model, &grads);
        // log-std's gradient alone is [1, 1]: the global norm includes it and the rest.
        assert!(norm > 2f64.sqrt());
        let before = clip_global_grad_norm(&model, &mut grads, 0.5);
        assert!((before - norm).abs() < 1e-9);
        assert!(
            (global_grad_norm(&model, &grads) - 0.5).abs() < 1e-4,
            "{}",
            global_grad_norm(&model, &grads)
        );
        // Below the threshold nothing changes.
        let again = clip_global_grad_norm(&model, &mut grads, 10.0);
        assert!(
            (again - 0.5).abs() < 1e-4 && (global_grad_norm(&model, &grads) - 0.5).abs() < 1e-4
        );
        let _ = model.valid();
    }

    #[test]
    fn a_step_with_a_non_finite_loss_is_skipped_and_the_weights_stay() {
        let device = dev().autodiff();
        let preset = Preset {
            name: "custom".into(),
            hidden: vec![4],
            activation: policy::Activation::Relu,
        };
        let model = ActorCritic::new(&preset, 3, 2, 1, &device);
        let before = policy::flat_parameters(&model);
        let b = 8;
        let batch = |old_log_prob: f32| Batch {
            obs_dim: 3,
            action_dim: 2,
            observations: (0..b * 3).map(|i| (i as f32 * 0.3).sin()).collect(),
            actions: vec![0.2; b * 2],
            // A log-prob of −1e30 behind a chunk: ρ = e^(1e30) = ∞ and the loss is NaN.
            log_probs: vec![old_log_prob; b],
            advantages: (0..b).map(|i| i as f32 - 3.5).collect(),
            returns: vec![1.0; b],
            values: vec![0.0; b],
        };
        let cfg = PpoConfig {
            epochs: 2,
            minibatches: 2,
            ..PpoConfig::default()
        };
        let mut optim = adam(&cfg);
        let mut rng = shuffle_rng(3);
        let mut beats = 0;
        let (model, stats) = update(
            model,
            &mut optim,
            &batch(-1e30),
            &cfg,
            true,
            &mut rng,
            &device,
            &mut || beats += 1,
        );
        assert_eq!((stats.skipped_steps, stats.steps, beats), (4, 0, 4));
        assert_eq!(policy::flat_parameters(&model), before);
        assert!(
            stats.policy_loss.is_finite(),
            "means over the steps taken only"
        );
        // A sane batch trains as before.
        let (model, stats) = update(
            model,
            &mut optim,
            &batch(-2.0),
            &cfg,
            true,
            &mut rng,
            &device,
            &mut || {},
        );
        assert_eq!((stats.skipped_steps, stats.steps), (0, 4));
        assert_ne!(policy::flat_parameters(&model), before);
    }
}
