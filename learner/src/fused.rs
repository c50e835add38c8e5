//! The PPO update of the actor and critic MLPs without a graph: forward, backward and Adam
//! written out over one contiguous parameter buffer.
//!
//! At the CPU preset's shapes (two 64-wide layers, minibatches of 128 rows) a burn update is
//! dominated by per-operation overhead, not arithmetic: every minibatch step records and
//! replays a graph of a few hundred small operations, walks the optimiser over each
//! parameter tensor and reads the diagnostics back. Here one minibatch step is a forward
//! and a backward pass of each network on the host ([`policy::host`]: eight matrix products
//! for two hidden layers), a few loops over the rows and one pass of Adam over every
//! parameter at once. The actor's terms and the critic's touch disjoint parameters, so the
//! two networks' halves of each step — pass, share of the gradient norm, Adam — run on two
//! threads where there are two cores and that is faster ([`FusedPpo::choose_threads`]
//! times both; the critic's thread lives for a whole update and spins between steps,
//! [`FusedPpo::run_steps`]), each computing what it would alone: the result does not depend
//! on the thread count. The mathematics is the
//! same as
//! [`crate::ppo`]'s burn path — the same losses, gradient-norm clip and Adam (burn's: the
//! bias-corrected ε) — and the tests below check its gradients and its Adam steps against
//! burn's on random networks.
//!
//! Adam's moments are kept in burn's own optimiser-record layout ([`FusedPpo::adam_record`],
//! [`FusedPpo::from_model`]), so a checkpoint's `optimizer.bpk` is the same file whichever
//! path wrote it, and a run resumes on either.
//!
//! It covers what [`policy::ActorCritic`] is: MLPs of [`Activation::Relu`] or
//! [`Activation::Tanh`] layers, a linear head, a state-independent log-std. With
//! `ppo.engine = "auto"` burn stays the path on every other backend (`--device blas`,
//! `cuda`, `wgpu`).

use std::collections::BTreeMap;
use std::sync::atomic::{AtomicBool, AtomicU64, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use burn::module::{Module, ModuleMapper, ModuleVisitor, Param, ParamId};
use burn::tensor::{Bytes, Tensor, TensorData};
use policy::host::{Dense, HostNet, Trace};
use policy::{Activation, ActorCritic, Preset, gaussian::HALF_LN_2PI};
use rand::{RngExt, SeedableRng};
use rand_pcg::Pcg64Mcg;

use crate::ppo::{Batch, PpoConfig, StepStats};

/// Threads an update may use, set once per process ([`set_threads`]); 0: the machine's
/// cores.
static THREADS: AtomicUsize = AtomicUsize::new(0);

/// Caps the threads every fused update of this process uses at `threads` (`learner
/// --threads`): 1 runs the two networks' passes in turn. Results do not depend on it.
pub fn set_threads(threads: usize) {
    THREADS.store(threads, Ordering::Relaxed);
}

/// Whether an update runs the two networks side by side: more than one thread allowed.
fn side_by_side() -> bool {
    match THREADS.load(Ordering::Relaxed) {
        0 => std::thread::available_parallelism().is_ok_and(|n| n.get() > 1),
        n => n > 1,
    }
}

/// Adam's β₁ and β₂: burn's defaults, which [`crate::ppo::adam`] keeps.
const BETA_1: f32 = 0.9;
const BETA_2: f32 = 0.999;

/// One parameter tensor's place in the flat buffer.
#[derive(Clone, Debug)]
struct Slot {
    id: ParamId,
    shape: Vec<usize>,
    offset: usize,
    len: usize,
}

/// Why a model or an optimiser record does not fit the fused path.
#[derive(Debug, thiserror::Error)]
pub enum FusedError {
    /// The model's parameters are not the MLP shapes its preset describes.
    #[error("the model's parameters do not match its preset: {0}")]
    Shape(String),
    /// `optimizer.bpk` is not a readable Adam record for this model.
    #[error("optimizer record: {0}")]
    Record(String),
}

/// The actor and critic's parameters and Adam state in flat buffers, and the minibatch step.
pub struct FusedPpo {
    slots: Vec<Slot>,
    actor: HostNet,
    log_std: usize,
    action_dim: usize,
    /// The critic, its offsets counted from `critic_start`: the critic's parameters are the
    /// buffers' tail, so the two networks' gradients are disjoint slices.
    critic: HostNet,
    critic_start: usize,
    /// Whether the two networks' passes run on two threads ([`set_threads`]).
    parallel: bool,
    params: Vec<f32>,
    grads: Vec<f32>,
    moment_1: Vec<f32>,
    moment_2: Vec<f32>,
    /// Adam steps taken per slot (burn counts per parameter; 0: no state yet).
    time: Vec<usize>,
    scratch: Scratch,
}

struct Collect(Vec<(ParamId, Vec<usize>, Vec<f32>)>);

impl ModuleVisitor for Collect {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        let t = param.val();
        let shape = t.dims().to_vec();
        let values = t.into_data().try_to_vec::<f32>().expect("f32 parameters");
        self.0.push((param.id, shape, values));
    }
}

struct WriteBack<'a> {
    params: &'a [f32],
    slots: std::slice::Iter<'a, Slot>,
}

impl ModuleMapper for WriteBack<'_> {
    fn map_float<const D: usize>(&mut self, param: Param<Tensor<D>>) -> Param<Tensor<D>> {
        let slot = self.slots.next().expect("one slot per parameter");
        let values = self.params[slot.offset..slot.offset + slot.len].to_vec();
        // Untracked: an autodiff leaf registered per tensor per update and never consumed by
        // a backward pass stayed in burn's graph, ≈ 18 KB of resident memory per update.
        param.map(|t| Tensor::from_data(TensorData::new(values, t.shape()), &t.device()))
    }
}

/// Walks the visited parameters in order, checking each against the shape the preset says
/// comes next.
struct Layout<'a> {
    params: &'a [(ParamId, Vec<usize>, Vec<f32>)],
    next: usize,
    offsets: Vec<usize>,
}

impl Layout<'_> {
    fn take(&mut self, shape: &[usize], what: &str) -> Result<usize, FusedError> {
        let (_, got, _) = self.params.get(self.next).ok_or_else(|| {
            FusedError::Shape(format!("{what}: missing (only {} tensors)", self.next))
        })?;
        if got != shape {
            return Err(FusedError::Shape(format!(
                "{what}: expected {shape:?}, found {got:?}"
            )));
        }
        let offset = self.offsets[self.next];
        self.next += 1;
        Ok(offset)
    }

    fn net(
        &mut self,
        inputs: usize,
        widths: &[usize],
        outputs: usize,
        activation: Activation,
        name: &str,
    ) -> Result<HostNet, FusedError> {
        let mut hidden = Vec::with_capacity(widths.len());
        let mut width = inputs;
        for (i, &h) in widths.iter().enumerate() {
            hidden.push(self.dense(width, h, &format!("{name} layer {i}"))?);
            width = h;
        }
        let head = self.dense(width, outputs, &format!("{name} head"))?;
        Ok(HostNet {
            hidden,
            head,
            activation,
        })
    }

    fn dense(&mut self, inputs: usize, outputs: usize, what: &str) -> Result<Dense, FusedError> {
        Ok(Dense {
            inputs,
            outputs,
            weight: self.take(&[inputs, outputs], &format!("{what} weight"))?,
            bias: self.take(&[outputs], &format!("{what} bias"))?,
        })
    }
}

/// The scratch buffers of a minibatch step, kept between steps.
#[derive(Default)]
struct Scratch {
    actor: Trace,
    critic: Trace,
}

impl FusedPpo {
    /// The parameters of `model` (a `preset` network over `obs_dim` inputs) and, when given,
    /// the Adam state of a burn optimiser record (`ModuleOptimizer::into_bytes`) keyed by the
    /// model's parameter ids.
    pub fn from_model(
        model: &ActorCritic,
        preset: &Preset,
        obs_dim: usize,
        action_dim: usize,
        adam: Option<&[u8]>,
    ) -> Result<Self, FusedError> {
        let mut collect = Collect(Vec::new());
        model.visit(&mut collect);
        let tensors = collect.0;
        let mut offsets = Vec::with_capacity(tensors.len());
        let mut total = 0;
        for (_, _, values) in &tensors {
            offsets.push(total);
            total += values.len();
        }
        let mut layout = Layout {
            params: &tensors,
            next: 0,
            offsets,
        };
        let actor = layout.net(
            obs_dim,
            &preset.hidden,
            action_dim,
            preset.activation,
            "actor",
        )?;
        let log_std = layout.take(&[action_dim], "actor log-std")?;
        let critic_start = layout.offsets.get(layout.next).copied().unwrap_or(total);
        let critic = rebase(
            layout.net(obs_dim, &preset.hidden, 1, preset.activation, "critic")?,
            critic_start,
        );
        if layout.next != tensors.len() {
            return Err(FusedError::Shape(format!(
                "{} tensors where the preset has {}",
                tensors.len(),
                layout.next
            )));
        }
        let offsets = layout.offsets;
        let mut params = Vec::with_capacity(total);
        let mut slots = Vec::with_capacity(tensors.len());
        for ((id, shape, values), offset) in tensors.into_iter().zip(offsets) {
            slots.push(Slot {
                id,
                shape,
                offset,
                len: values.len(),
            });
            params.extend(values);
        }
        let mut fused = Self {
            time: vec![0; slots.len()],
            slots,
            actor,
            log_std,
            action_dim,
            critic,
            critic_start,
            parallel: side_by_side(),
            grads: vec![0.0; total],
            moment_1: vec![0.0; total],
            moment_2: vec![0.0; total],
            params,
            scratch: Scratch::default(),
        };
        if let Some(bytes) = adam {
            fused.load_adam(bytes)?;
        }
        Ok(fused)
    }

    /// Number of scalar parameters.
    pub fn len(&self) -> usize {
        self.params.len()
    }

    /// True for a model without parameters.
    pub fn is_empty(&self) -> bool {
        self.params.is_empty()
    }

    /// V(s) `[rows]` for normalised observations `obs` (`[rows, obs_dim]`).
    pub fn values(&mut self, obs: &[f32], rows: usize) -> Vec<f32> {
        let mut s = std::mem::take(&mut self.scratch);
        let critic_params = &self.params[self.critic_start..];
        self.critic.forward(critic_params, obs, rows, &mut s.critic);
        let values = s.critic.out.clone();
        self.scratch = s;
        values
    }

    /// The actor's action means `[rows, action_dim]` for normalised observations `obs`.
    pub fn means(&mut self, obs: &[f32], rows: usize) -> Vec<f32> {
        let mut s = std::mem::take(&mut self.scratch);
        self.actor.forward(&self.params, obs, rows, &mut s.actor);
        let means = s.actor.out.clone();
        self.scratch = s;
        means
    }

    /// The actor's log-std, one per action component.
    pub fn log_std(&self) -> &[f32] {
        &self.params[self.log_std..self.log_std + self.action_dim]
    }

    /// A forward and a backward pass of both networks over `rows` rows of `obs` from the
    /// gradient of Σ outputs, side by side as in a step: the arithmetic of an update with
    /// none of its per-step work (the benchmark's bound).
    pub fn forward_backward(&mut self, obs: &[f32], rows: usize) {
        let mut s = std::mem::take(&mut self.scratch);
        self.grads.iter_mut().for_each(|g| *g = 0.0);
        let (actor_params, critic_params) = self.params.split_at(self.critic_start);
        let (actor_grads, critic_grads) = self.grads.split_at_mut(self.critic_start);
        let pass = |net: &HostNet, params: &[f32], grads: &mut [f32], trace: &mut Trace| {
            net.forward(params, obs, rows, trace);
            trace.grad.clear();
            trace.grad.resize(trace.out.len(), 1.0);
            net.backward(params, obs, rows, trace, grads);
        };
        both(
            self.parallel,
            || pass(&self.actor, actor_params, actor_grads, &mut s.actor),
            || pass(&self.critic, critic_params, critic_grads, &mut s.critic),
        );
        self.scratch = s;
    }

    /// `model` with this path's current weights (ids, shapes and devices kept), for
    /// reading — publishing, checkpoints, inference. Its tensors are not tracked by autodiff:
    /// [`Module::train`](burn::module::Module::train) makes it trainable by burn again.
    pub fn write_into(&self, model: ActorCritic) -> ActorCritic {
        model.map(&mut WriteBack {
            params: &self.params,
            slots: self.slots.iter(),
        })
    }

    /// Adam's state as a burn optimiser record, the bytes `ModuleOptimizer::from_bytes` reads.
    pub fn adam_record(&self) -> Result<Vec<u8>, FusedError> {
        let mut tensors = Vec::new();
        let mut writer_scalars = Vec::new();
        for (slot, &time) in self.slots.iter().zip(&self.time) {
            if time == 0 {
                continue;
            }
            let id = slot.id.val();
            for (field, buf) in [("moment_1", &self.moment_1), ("moment_2", &self.moment_2)] {
                let data = TensorData::new(
                    buf[slot.offset..slot.offset + slot.len].to_vec(),
                    slot.shape.clone(),
                );
                let (bytes, shape, dtype) = data.into_parts();
                tensors.push(burn_pack::Tensor::new(
                    format!("{id}.momentum.{field}"),
                    dtype,
                    shape,
                    Some(id),
                    bytes,
                ));
            }
            writer_scalars.push((format!("{id}.momentum.time"), burn_pack::Scalar::from(time)));
            writer_scalars.push((
                format!("{id}.__rank"),
                burn_pack::Scalar::from(slot.shape.len()),
            ));
        }
        let mut writer = burn_pack::Writer::new(tensors);
        for (key, value) in &writer_scalars {
            writer = writer.with_scalar(key, *value);
        }
        writer
            .into_bytes()
            .map(|b| b.to_vec())
            .map_err(|e| FusedError::Record(e.to_string()))
    }

    fn load_adam(&mut self, bytes: &[u8]) -> Result<(), FusedError> {
        let reader = burn_pack::Reader::from_bytes(Bytes::from_bytes_vec(bytes.to_vec()))
            .map_err(|e| FusedError::Record(e.to_string()))?;
        let scalars: BTreeMap<String, burn_pack::Scalar> = reader.scalars().clone();
        let mut tensors = BTreeMap::new();
        for t in reader
            .into_tensors()
            .map_err(|e| FusedError::Record(e.to_string()))?
        {
            let (name, dtype, shape, _, bytes) = t
                .into_parts()
                .map_err(|e| FusedError::Record(e.to_string()))?;
            let values = TensorData::from_bytes(bytes, shape, dtype)
                .try_into_vec::<f32>()
                .map_err(|e| FusedError::Record(format!("{name}: {e:?}")))?;
            tensors.insert(name, values);
        }
        for (i, slot) in self.slots.iter().enumerate() {
            let id = slot.id.val();
            let Some(time) = scalars.get(&format!("{id}.momentum.time")) else {
                // No state yet for this parameter: burn starts it at the next step, as here.
                continue;
            };
            let time = usize::try_from(*time)
                .map_err(|_| FusedError::Record(format!("{id}.momentum.time is not a count")))?;
            for (field, buf) in [
                ("moment_1", &mut self.moment_1),
                ("moment_2", &mut self.moment_2),
            ] {
                let name = format!("{id}.momentum.{field}");
                let values = tensors
                    .get(&name)
                    .ok_or_else(|| FusedError::Record(format!("{name} is missing")))?;
                if values.len() != slot.len {
                    return Err(FusedError::Record(format!(
                        "{name} holds {} values for a parameter of {}",
                        values.len(),
                        slot.len
                    )));
                }
                buf[slot.offset..slot.offset + slot.len].copy_from_slice(values);
            }
            self.time[i] = time;
        }
        Ok(())
    }

    /// Where no thread count was set ([`set_threads`]), keeps the two networks' passes side
    /// by side only if that is faster on this machine: times minibatch steps of `rows`
    /// random rows both ways, then puts the weights and Adam's state back as they were.
    /// The results are the same either way; the speed is not: on some machines handing the
    /// critic to the other core every step costs more than its pass (docs/learner.md).
    pub fn choose_threads(&mut self, rows: usize, cfg: &PpoConfig) {
        if !self.parallel || THREADS.load(Ordering::Relaxed) != 0 || rows == 0 {
            return;
        }
        let obs_dim = self
            .actor
            .hidden
            .first()
            .map_or(self.actor.head.inputs, |d| d.inputs);
        let mb = calibration_batch(rows, obs_dim, self.action_dim);
        let kept = (
            self.params.clone(),
            self.moment_1.clone(),
            self.moment_2.clone(),
            self.time.clone(),
        );
        let mut time = |parallel: bool| {
            self.parallel = parallel;
            let start = Instant::now();
            self.run_steps(cfg, 0.0, true, |step| {
                for _ in 0..CALIBRATION_STEPS {
                    step(&mb);
                }
            });
            start.elapsed()
        };
        time(true);
        time(false);
        let (mut two, mut one) = (Duration::MAX, Duration::MAX);
        for _ in 0..5 {
            two = two.min(time(true));
            one = one.min(time(false));
        }
        (self.params, self.moment_1, self.moment_2, self.time) = kept;
        self.parallel = two < one;
        tracing::debug!(
            ?one,
            ?two,
            side_by_side = self.parallel,
            "fused update threads"
        );
    }

    /// One PPO minibatch step: losses, gradients, the global norm clip and, when every value
    /// is finite, Adam at `learning_rate`; `None`, and the weights left as they were, when
    /// one is not.
    pub fn step(&mut self, mb: &Batch, cfg: &PpoConfig, learning_rate: f64) -> Option<StepStats> {
        self.run_steps(cfg, learning_rate, true, |step| step(mb))
    }

    /// Runs `drive`, which makes its minibatch steps through the function it is given (see
    /// [`Self::step`]). When the passes run side by side ([`Self::choose_threads`]), the critic's half of every step — its
    /// pass, its share of the gradient norm and its Adam step — runs on a second thread kept
    /// for the whole of `drive`, which waits for the next minibatch by spinning: the critic's
    /// weights, gradients and moments stay in that core's cache, and no thread is put to
    /// sleep and woken between steps (a wake-up costs about as much as the critic's pass on
    /// fast cores). Either way each step computes the same numbers.
    pub fn run_steps<R>(
        &mut self,
        cfg: &PpoConfig,
        learning_rate: f64,
        actor_learns: bool,
        drive: impl FnOnce(&mut dyn FnMut(&Batch) -> Option<StepStats>) -> R,
    ) -> R {
        let parallel = self.parallel;
        let mut scratch = std::mem::take(&mut self.scratch);
        let (mut actor, mut critic) = self.sides();
        let result = if parallel {
            side_by_side_steps(
                &mut actor,
                &mut critic,
                &mut scratch,
                cfg,
                learning_rate,
                actor_learns,
                drive,
            )
        } else {
            drive(&mut |mb: &Batch| {
                let stats = gradients_in_turn(&mut actor, &mut critic, mb, cfg, &mut scratch);
                if !stats.finite() {
                    return None;
                }
                if actor_learns {
                    actor
                        .side
                        .clip_and_adam(stats.grad_norm, cfg, learning_rate);
                }
                critic
                    .side
                    .clip_and_adam(stats.grad_norm, cfg, learning_rate);
                Some(stats)
            })
        };
        self.scratch = scratch;
        result
    }

    /// The actor's and the critic's halves of the buffers and slots.
    fn sides(&mut self) -> (ActorHalf<'_>, CriticHalf<'_>) {
        let start = self.critic_start;
        let split = self
            .slots
            .iter()
            .position(|slot| slot.offset >= start)
            .unwrap_or(self.slots.len());
        let (actor_slots, critic_slots) = self.slots.split_at(split);
        let (actor_time, critic_time) = self.time.split_at_mut(split);
        let (actor_params, critic_params) = self.params.split_at_mut(start);
        let (actor_grads, critic_grads) = self.grads.split_at_mut(start);
        let (actor_m1, critic_m1) = self.moment_1.split_at_mut(start);
        let (actor_m2, critic_m2) = self.moment_2.split_at_mut(start);
        let actor = ActorHalf {
            terms: ActorTerms {
                net: &self.actor,
                log_std: self.log_std,
                action_dim: self.action_dim,
            },
            side: Side {
                params: actor_params,
                grads: actor_grads,
                moment_1: actor_m1,
                moment_2: actor_m2,
                slots: actor_slots,
                time: actor_time,
                start: 0,
            },
        };
        let critic = CriticHalf {
            net: &self.critic,
            side: Side {
                params: critic_params,
                grads: critic_grads,
                moment_1: critic_m1,
                moment_2: critic_m2,
                slots: critic_slots,
                time: critic_time,
                start,
            },
        };
        (actor, critic)
    }

    /// The minibatch's losses and diagnostics, with the gradient of
    /// L = L^CLIP + c_v·L^V − c_e·H in `self.grads` (PPO Eq. 9, as a loss to minimise).
    #[cfg(test)]
    fn gradients(&mut self, mb: &Batch, cfg: &PpoConfig, s: &mut Scratch) -> StepStats {
        let (mut actor, mut critic) = self.sides();
        gradients_in_turn(&mut actor, &mut critic, mb, cfg, s)
    }
}

/// One step's losses and gradients on one thread, the actor's half and then the critic's.
fn gradients_in_turn(
    actor: &mut ActorHalf<'_>,
    critic: &mut CriticHalf<'_>,
    mb: &Batch,
    cfg: &PpoConfig,
    s: &mut Scratch,
) -> StepStats {
    let sums = actor.gradients(mb, cfg, &mut s.actor);
    let (value_loss, critic_sq) = critic.gradients(mb, cfg, &mut s.critic);
    sums.stats(value_loss, critic_sq, mb.len())
}

/// One network's slices of the flat buffers: parameters, gradient and Adam's state.
struct Side<'a> {
    params: &'a mut [f32],
    grads: &'a mut [f32],
    moment_1: &'a mut [f32],
    moment_2: &'a mut [f32],
    /// Its tensors' slots, offsets counted in the whole buffer, and their Adam step counts.
    slots: &'a [Slot],
    time: &'a mut [usize],
    /// Where its slices start in the whole buffer.
    start: usize,
}

impl Side<'_> {
    /// Σ g² over its gradient.
    fn squared_norm(&self) -> f64 {
        self.grads
            .iter()
            .map(|g| f64::from(*g) * f64::from(*g))
            .sum()
    }

    /// Scales the gradient to `max_grad_norm` when the global `norm` is above (torch's
    /// `clip_grad_norm_`), then one Adam step over its parameters (burn's Adam: moments,
    /// bias correction, ε scaled by √(1 − β₂ᵗ)).
    fn clip_and_adam(&mut self, norm: f64, cfg: &PpoConfig, learning_rate: f64) {
        if norm > cfg.max_grad_norm {
            let factor = (cfg.max_grad_norm / (norm + 1e-6)) as f32;
            self.grads.iter_mut().for_each(|g| *g *= factor);
        }
        let lr = learning_rate as f32;
        for (slot, time) in self.slots.iter().zip(self.time.iter_mut()) {
            *time += 1;
            let t = *time as i32;
            let bc2_sqrt = (1.0 - BETA_2.powi(t)).sqrt();
            let combined = bc2_sqrt / (1.0 - BETA_1.powi(t));
            let eps = cfg.adam_eps * bc2_sqrt;
            let range = slot.offset - self.start..slot.offset - self.start + slot.len;
            let it = self.params[range.clone()]
                .iter_mut()
                .zip(&self.grads[range.clone()])
                .zip(&mut self.moment_1[range.clone()])
                .zip(&mut self.moment_2[range]);
            for (((p, g), m), v) in it {
                *m = *m * BETA_1 + g * (1.0 - BETA_1);
                *v = *v * BETA_2 + g * g * (1.0 - BETA_2);
                *p -= (*m * combined / (v.sqrt() + eps)) * lr;
            }
        }
    }
}

/// The actor's half of a step: the policy's terms and its slices.
struct ActorHalf<'a> {
    terms: ActorTerms<'a>,
    side: Side<'a>,
}

impl ActorHalf<'_> {
    fn gradients(&mut self, mb: &Batch, cfg: &PpoConfig, trace: &mut Trace) -> ActorSums {
        self.side.grads.iter_mut().for_each(|g| *g = 0.0);
        let mut sums = self
            .terms
            .loss(self.side.params, self.side.grads, mb, cfg, trace);
        sums.squared_norm = self.side.squared_norm();
        sums
    }
}

/// The critic's half of a step: its network and its slices.
struct CriticHalf<'a> {
    net: &'a HostNet,
    side: Side<'a>,
}

impl CriticHalf<'_> {
    /// Σ of the value loss over the minibatch and Σ g² of the critic's gradient.
    fn gradients(&mut self, mb: &Batch, cfg: &PpoConfig, trace: &mut Trace) -> (f64, f64) {
        self.side.grads.iter_mut().for_each(|g| *g = 0.0);
        let loss = value_loss(self.net, self.side.params, self.side.grads, mb, cfg, trace);
        (loss, self.side.squared_norm())
    }
}

/// What the two threads of [`side_by_side_steps`] pass each other, step by step: each
/// generation counter is stored after the values it announces (release) and read before
/// them (acquire).
#[derive(Default)]
struct Handoff {
    minibatch: Mutex<Option<Arc<Batch>>>,
    /// The step whose minibatch is posted.
    posted: AtomicU64,
    /// The step whose critic gradient is done, with its value loss and Σ g².
    graded: AtomicU64,
    value_loss: AtomicU64,
    critic_sq: AtomicU64,
    /// The step whose outcome is decided: Adam with `norm`, or nothing when not `finite`.
    decided: AtomicU64,
    finite: AtomicBool,
    norm: AtomicU64,
    /// No more steps.
    done: AtomicBool,
}

/// Sets its flag when dropped.
struct Stop<'a>(&'a AtomicBool);

impl Drop for Stop<'_> {
    fn drop(&mut self) {
        self.0.store(true, Ordering::Release);
    }
}

/// Spins until `ready`; false when `gone` first.
fn spin_until(ready: impl Fn() -> bool, gone: impl Fn() -> bool) -> bool {
    let mut spins = 0u32;
    while !ready() {
        if gone() {
            return false;
        }
        spins = spins.wrapping_add(1);
        if spins.is_multiple_of(4096) {
            std::thread::yield_now();
        } else {
            std::hint::spin_loop();
        }
    }
    true
}

/// [`FusedPpo::run_steps`] with the critic's half of every step on a second thread.
fn side_by_side_steps<R>(
    actor: &mut ActorHalf<'_>,
    critic: &mut CriticHalf<'_>,
    scratch: &mut Scratch,
    cfg: &PpoConfig,
    learning_rate: f64,
    actor_learns: bool,
    drive: impl FnOnce(&mut dyn FnMut(&Batch) -> Option<StepStats>) -> R,
) -> R {
    let handoff = Handoff::default();
    let Scratch {
        actor: actor_trace,
        critic: critic_trace,
    } = scratch;
    std::thread::scope(|scope| {
        let h = &handoff;
        let worker = scope.spawn(move || {
            let mut step = 0;
            loop {
                step += 1;
                let posted = || h.posted.load(Ordering::Acquire) >= step;
                if !spin_until(posted, || h.done.load(Ordering::Acquire)) {
                    return;
                }
                let mb = h.minibatch.lock().expect("minibatch").clone();
                let mb = mb.expect("a posted minibatch");
                let (loss, sq) = critic.gradients(&mb, cfg, critic_trace);
                h.value_loss.store(loss.to_bits(), Ordering::Relaxed);
                h.critic_sq.store(sq.to_bits(), Ordering::Relaxed);
                h.graded.store(step, Ordering::Release);
                let decided = || h.decided.load(Ordering::Acquire) >= step;
                if !spin_until(decided, || h.done.load(Ordering::Acquire)) {
                    return;
                }
                if h.finite.load(Ordering::Relaxed) {
                    let norm = f64::from_bits(h.norm.load(Ordering::Relaxed));
                    critic.side.clip_and_adam(norm, cfg, learning_rate);
                }
            }
        });
        let mut step = 0;
        // Set on the way out, a panic's included: the scope waits for the critic's thread.
        let stop = Stop(&h.done);
        let result = drive(&mut |mb: &Batch| {
            step += 1;
            *h.minibatch.lock().expect("minibatch") = Some(Arc::new(mb.clone()));
            h.posted.store(step, Ordering::Release);
            let sums = actor.gradients(mb, cfg, actor_trace);
            let graded = || h.graded.load(Ordering::Acquire) >= step;
            // A critic thread that has ended has panicked: its join below says so.
            if !spin_until(graded, || worker.is_finished()) {
                return None;
            }
            let value_loss = f64::from_bits(h.value_loss.load(Ordering::Relaxed));
            let critic_sq = f64::from_bits(h.critic_sq.load(Ordering::Relaxed));
            let stats = sums.stats(value_loss, critic_sq, mb.len());
            let finite = stats.finite();
            h.finite.store(finite, Ordering::Relaxed);
            h.norm.store(stats.grad_norm.to_bits(), Ordering::Relaxed);
            h.decided.store(step, Ordering::Release);
            if !finite {
                return None;
            }
            if actor_learns {
                actor
                    .side
                    .clip_and_adam(stats.grad_norm, cfg, learning_rate);
            }
            Some(stats)
        });
        drop(stop);
        if let Err(panic) = worker.join() {
            std::panic::resume_unwind(panic);
        }
        result
    })
}

/// Minibatch steps per timing of [`FusedPpo::choose_threads`].
const CALIBRATION_STEPS: usize = 16;

/// `rows` rows of seeded random inputs, actions and targets.
fn calibration_batch(rows: usize, obs_dim: usize, action_dim: usize) -> Batch {
    let mut rng = Pcg64Mcg::seed_from_u64(rows as u64);
    let mut random =
        |n: usize| -> Vec<f32> { (0..n).map(|_| rng.random_range(-1.0..1.0)).collect() };
    Batch {
        obs_dim,
        action_dim,
        observations: random(rows * obs_dim),
        actions: random(rows * action_dim),
        log_probs: random(rows),
        advantages: random(rows),
        returns: random(rows),
        values: random(rows),
    }
}

/// Runs `a` and `b`, on two threads when `parallel`, and returns both results: the
/// bound's single passes ([`FusedPpo::forward_backward`]), where a step's hand-off is
/// small beside 2 048 rows.
fn both<A: Send, B: Send>(
    parallel: bool,
    a: impl FnOnce() -> A + Send,
    b: impl FnOnce() -> B + Send,
) -> (A, B) {
    if !parallel {
        return (a(), b());
    }
    // rayon's pool keeps its threads between passes: starting one costs ≈ 0.1 ms here.
    rayon::join(a, b)
}

/// `net` with every offset counted from `start` instead of from 0.
fn rebase(net: HostNet, start: usize) -> HostNet {
    let shift = |d: Dense| Dense {
        weight: d.weight - start,
        bias: d.bias - start,
        ..d
    };
    HostNet {
        hidden: net.hidden.into_iter().map(shift).collect(),
        head: shift(net.head),
        activation: net.activation,
    }
}

/// The policy's side of a minibatch step: the actor MLP and the log-std after it.
struct ActorTerms<'a> {
    net: &'a HostNet,
    log_std: usize,
    action_dim: usize,
}

/// The actor's sums over a minibatch (divided by its rows by the caller).
struct ActorSums {
    policy_loss: f64,
    approx_kl: f64,
    clipped: usize,
    entropy: f64,
    /// Σ g² of the actor's gradient.
    squared_norm: f64,
}

impl ActorSums {
    /// The step's statistics, with the critic's Σ value loss and Σ g²: the gradient norm is
    /// global, over both networks.
    fn stats(&self, value_loss: f64, critic_sq: f64, rows: usize) -> StepStats {
        let n64 = rows as f64;
        let grad_norm = (self.squared_norm + critic_sq).sqrt();
        StepStats {
            policy_loss: self.policy_loss / n64,
            value_loss: 0.5 * value_loss / n64,
            entropy: self.entropy,
            approx_kl: self.approx_kl / n64,
            clip_fraction: self.clipped as f64 / n64,
            grad_norm,
        }
    }
}

impl ActorTerms<'_> {
    /// log π(a|s) of a diagonal Gaussian, ρ = π/π_old and the clipped surrogate (Eq. 7)
    /// minus c_e·H, with their gradient added into `grads` (the actor's parameters).
    fn loss(
        &self,
        params: &[f32],
        grads: &mut [f32],
        mb: &Batch,
        cfg: &PpoConfig,
        trace: &mut Trace,
    ) -> ActorSums {
        let n = mb.len();
        let a_dim = self.action_dim;
        let inv_n = 1.0 / n as f32;
        self.net.forward(params, &mb.observations, n, trace);
        let log_std = &params[self.log_std..self.log_std + a_dim];
        let inv_sigma: Vec<f32> = log_std.iter().map(|l| (-l).exp()).collect();
        let ls_sum: f32 = log_std.iter().sum();
        let (lo, hi) = (1.0 - cfg.clip_eps, 1.0 + cfg.clip_eps);
        let (mut pg, mut kl, mut clipped) = (0.0f64, 0.0f64, 0usize);
        let mut d_log_std = vec![0.0f32; a_dim];
        trace.grad.clear();
        trace.grad.resize(n * a_dim, 0.0);
        for i in 0..n {
            let mean = &trace.out[i * a_dim..(i + 1) * a_dim];
            let act = &mb.actions[i * a_dim..(i + 1) * a_dim];
            let mut sq = 0.0f32;
            for j in 0..a_dim {
                let z = (act[j] - mean[j]) * inv_sigma[j];
                sq += z * z;
            }
            let logp = -0.5 * sq - ls_sum - a_dim as f32 * HALF_LN_2PI;
            let log_ratio = logp - mb.log_probs[i];
            let ratio = log_ratio.exp();
            let adv = mb.advantages[i];
            let unclipped = -adv * ratio;
            let clip = -adv * ratio.clamp(lo, hi);
            pg += f64::from(unclipped.max(clip));
            kl += f64::from((ratio - 1.0) - log_ratio);
            clipped += usize::from((ratio - 1.0).abs() > cfg.clip_eps);
            // ∂/∂ρ of max(−Âρ, −Â·clip(ρ)): −Â where the unclipped term is the one taken
            // or the clip is inactive, else 0; then ∂ρ/∂log π = ρ.
            let d_ratio = if (lo..=hi).contains(&ratio) || unclipped > clip {
                -adv * inv_n
            } else {
                0.0
            };
            let d_logp = d_ratio * ratio;
            for j in 0..a_dim {
                let z = (act[j] - mean[j]) * inv_sigma[j];
                trace.grad[i * a_dim + j] = d_logp * z * inv_sigma[j];
                d_log_std[j] += d_logp * (z * z - 1.0);
            }
        }
        let entropy = ls_sum + a_dim as f32 * (0.5 + HALF_LN_2PI);
        for (j, d) in d_log_std.iter().enumerate() {
            grads[self.log_std + j] = d - cfg.ent_coef;
        }
        self.net.backward(params, &mb.observations, n, trace, grads);
        ActorSums {
            policy_loss: pg,
            approx_kl: kl,
            clipped,
            entropy: f64::from(entropy),
            squared_norm: 0.0,
        }
    }
}

/// Σ (V − R)² over the minibatch, or CleanRL's clipped form, with the gradient of
/// c_v·½·mean(·) added into `grads` (the critic's parameters).
fn value_loss(
    critic: &HostNet,
    params: &[f32],
    grads: &mut [f32],
    mb: &Batch,
    cfg: &PpoConfig,
    trace: &mut Trace,
) -> f64 {
    let n = mb.len();
    let inv_n = 1.0 / n as f32;
    critic.forward(params, &mb.observations, n, trace);
    let mut value_loss = 0.0f64;
    trace.grad.clear();
    trace.grad.resize(n, 0.0);
    for i in 0..n {
        let (v, ret) = (trace.out[i], mb.returns[i]);
        let err = v - ret;
        let (loss, d) = if cfg.clip_value_loss {
            let old = mb.values[i];
            let inside = (v - old).abs() <= cfg.clip_eps;
            let v_clipped = old + (v - old).clamp(-cfg.clip_eps, cfg.clip_eps);
            let err_clipped = v_clipped - ret;
            if err * err >= err_clipped * err_clipped {
                (err * err, err)
            } else {
                (
                    err_clipped * err_clipped,
                    if inside { err_clipped } else { 0.0 },
                )
            }
        } else {
            (err * err, err)
        };
        value_loss += f64::from(loss);
        trace.grad[i] = cfg.vf_coef * d * inv_n;
    }
    critic.backward(params, &mb.observations, n, trace, grads);
    value_loss
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ppo::{self, Batch, adam, burn_loss, burn_step, shuffle_rng};
    use burn::optim::GradientsParams;
    use policy::{Device, flat_parameters};

    const OBS: usize = 5;
    const ACT: usize = 2;

    fn preset(activation: Activation) -> Preset {
        Preset {
            name: "t".into(),
            hidden: vec![8, 6],
            activation,
        }
    }

    fn model(activation: Activation, seed: u64) -> ActorCritic {
        let mut m = ActorCritic::new(
            &preset(activation),
            OBS,
            ACT,
            seed,
            &Device::default().autodiff(),
        );
        m.actor = m.actor.with_log_std(-0.3);
        m
    }

    /// A pseudo-random value in [−1, 1) for index `i` of stream `k`.
    fn noise(k: usize, i: usize) -> f32 {
        let x = ((i * 7919 + k * 104_729) as f32 * 0.618_034).fract();
        2.0 * x - 1.0
    }

    /// A batch whose ratios, once the policy has moved a little, fall on both sides of the
    /// clip and whose value errors fall on both sides of the value clip.
    fn batch(rows: usize) -> Batch {
        Batch {
            obs_dim: OBS,
            action_dim: ACT,
            observations: (0..rows * OBS).map(|i| 1.5 * noise(1, i)).collect(),
            actions: (0..rows * ACT).map(|i| noise(2, i)).collect(),
            log_probs: (0..rows).map(|i| -1.4 + 0.5 * noise(3, i)).collect(),
            advantages: (0..rows).map(|i| 2.0 * noise(4, i)).collect(),
            returns: (0..rows).map(|i| noise(5, i)).collect(),
            values: (0..rows).map(|i| 0.3 * noise(6, i)).collect(),
        }
    }

    fn configs() -> Vec<PpoConfig> {
        let base = PpoConfig {
            ent_coef: 0.01,
            max_grad_norm: 0.05,
            learning_rate: 3e-3,
            ..PpoConfig::default()
        };
        vec![
            base.clone(),
            PpoConfig {
                clip_value_loss: true,
                ..base.clone()
            },
            PpoConfig {
                max_grad_norm: 100.0,
                norm_adv: false,
                ..base
            },
        ]
    }

    struct Grads<'a>(&'a GradientsParams, Vec<f32>);

    impl ModuleVisitor for Grads<'_> {
        fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
            let g = self
                .0
                .get::<D>(param.id)
                .expect("a gradient for every parameter");
            self.1.extend(g.into_data().try_to_vec::<f32>().unwrap());
        }
    }

    fn assert_close(got: &[f32], want: &[f32], tol: f32, what: &str) {
        assert_eq!(got.len(), want.len(), "{what}: lengths");
        for (i, (g, w)) in got.iter().zip(want).enumerate() {
            assert!(
                (g - w).abs() <= tol * w.abs().max(1.0),
                "{what}[{i}]: fused {g} vs burn {w}"
            );
        }
    }

    #[test]
    fn gradients_and_losses_match_burns() {
        let device = Device::default().autodiff();
        for activation in [Activation::Relu, Activation::Tanh] {
            for (k, cfg) in configs().iter().enumerate() {
                let m = model(activation, 11 + k as u64);
                let mb = batch(24).rows(&(0..24).collect::<Vec<_>>(), cfg.norm_adv);
                let (loss, want) = burn_loss(&m, &mb, cfg, &device);
                let grads = GradientsParams::from_grads(loss.backward(), &m);
                let mut burn_grads = Grads(&grads, Vec::new());
                m.visit(&mut burn_grads);
                let want_norm = ppo::global_grad_norm(&m, &grads);

                let mut fused =
                    FusedPpo::from_model(&m, &preset(activation), OBS, ACT, None).unwrap();
                let mut scratch = Scratch::default();
                let got = fused.gradients(&mb, cfg, &mut scratch);
                let what = format!("{activation:?}, config {k}");
                assert_close(
                    &fused.grads,
                    &burn_grads.1,
                    1e-5,
                    &format!("gradient ({what})"),
                );
                for (g, w, name) in [
                    (got.policy_loss, want.policy_loss, "policy loss"),
                    (got.value_loss, want.value_loss, "value loss"),
                    (got.entropy, want.entropy, "entropy"),
                    (got.approx_kl, want.approx_kl, "approx-KL"),
                    (got.clip_fraction, want.clip_fraction, "clip fraction"),
                    (got.grad_norm, want_norm, "gradient norm"),
                ] {
                    assert!(
                        (g - w).abs() <= 1e-5 * w.abs().max(1.0),
                        "{name} ({what}): {g} vs {w}"
                    );
                }
            }
        }
    }

    #[test]
    fn two_threads_compute_what_one_does_bit_for_bit() {
        for (k, cfg) in configs().iter().enumerate() {
            let m = model(Activation::Relu, 31 + k as u64);
            let run = |parallel: bool| {
                let mut fused =
                    FusedPpo::from_model(&m, &preset(Activation::Relu), OBS, ACT, None).unwrap();
                fused.parallel = parallel;
                let mut stats = Vec::new();
                for step in 0..4 {
                    let rows: Vec<usize> = (0..24).map(|i| (i * 5 + step) % 32).collect();
                    let mb = batch(32).rows(&rows, cfg.norm_adv);
                    let s = fused.step(&mb, cfg, cfg.learning_rate).unwrap();
                    stats.push([s.policy_loss, s.value_loss, s.approx_kl, s.grad_norm]);
                }
                let values = fused.values(&batch(8).observations, 8);
                fused.forward_backward(&batch(16).observations, 16);
                (fused.params, fused.grads, stats, values)
            };
            let (one, two) = (run(false), run(true));
            assert_eq!(one.0, two.0, "weights after four steps (config {k})");
            assert_eq!(one.1, two.1, "gradients of the bound's pass (config {k})");
            assert_eq!(one.2, two.2, "step statistics (config {k})");
            assert_eq!(one.3, two.3, "values (config {k})");
        }
    }

    #[test]
    fn choosing_the_threads_leaves_the_weights_and_adams_state() {
        let cfg = &configs()[0];
        let m = model(Activation::Relu, 41);
        let run = |choose: bool| {
            let mut fused =
                FusedPpo::from_model(&m, &preset(Activation::Relu), OBS, ACT, None).unwrap();
            for step in 0..4 {
                if choose && step == 2 {
                    fused.parallel = true;
                    fused.choose_threads(24, cfg);
                }
                let rows: Vec<usize> = (0..24).map(|i| (i * 7 + step) % 32).collect();
                fused.step(&batch(32).rows(&rows, cfg.norm_adv), cfg, cfg.learning_rate);
            }
            (fused.params, fused.moment_1, fused.moment_2, fused.time)
        };
        assert_eq!(run(false), run(true));
    }

    #[test]
    fn a_panic_between_steps_ends_the_critics_thread_too() {
        let cfg = &configs()[0];
        let m = model(Activation::Relu, 43);
        let mut fused =
            FusedPpo::from_model(&m, &preset(Activation::Relu), OBS, ACT, None).unwrap();
        fused.parallel = true;
        let mb = batch(32).rows(&(0..24).collect::<Vec<_>>(), cfg.norm_adv);
        // Without the stop flag set on unwinding, the scope would wait for the spinning
        // thread for ever.
        let caught = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
            fused.run_steps(cfg, cfg.learning_rate, true, |step| {
                step(&mb).unwrap();
                panic!("the trainer's heartbeat failed");
            })
        }));
        assert!(caught.is_err());
    }

    #[test]
    fn clipped_adam_steps_match_burns() {
        // Five steps with the norm clip binding (max 0.05): moments, bias correction and
        // the clip all enter the weights.
        let device = Device::default().autodiff();
        let cfg = &configs()[1];
        let mut m = model(Activation::Relu, 5);
        let mut fused =
            FusedPpo::from_model(&m, &preset(Activation::Relu), OBS, ACT, None).unwrap();
        let mut optim = adam(cfg);
        let b = batch(32);
        for step in 0..5 {
            let idx: Vec<usize> = (0..16).map(|i| (i * 3 + step * 5) % 32).collect();
            let mb = b.rows(&idx, cfg.norm_adv);
            let (next, want) = burn_step(m, &mut optim, &mb, cfg, true, &device);
            m = next;
            let got = fused.step(&mb, cfg, cfg.learning_rate).unwrap();
            let want = want.unwrap();
            assert!(want.grad_norm > cfg.max_grad_norm, "the clip binds");
            assert!((got.grad_norm - want.grad_norm).abs() <= 1e-5 * want.grad_norm.max(1.0));
            assert_close(
                &fused.params,
                &flat_parameters(&m),
                1e-5,
                &format!("weights after step {step}"),
            );
        }
        // The weights written back are the fused path's own.
        let written = fused.write_into(m.clone());
        assert_eq!(flat_parameters(&written), fused.params);
    }

    #[test]
    fn adam_state_moves_between_burns_record_and_the_fused_path() {
        let device = Device::default().autodiff();
        let cfg = &configs()[0];
        let p = preset(Activation::Tanh);
        let b = batch(32);
        let mb = |s: usize| {
            let idx: Vec<usize> = (0..16).map(|i| (i * 5 + s) % 32).collect();
            b.rows(&idx, cfg.norm_adv)
        };

        // burn → fused: two burn steps, its record loaded, the third step on both.
        let mut m = model(Activation::Tanh, 9);
        let mut optim = adam(cfg);
        for s in 0..2 {
            m = burn_step(m, &mut optim, &mb(s), cfg, true, &device).0;
        }
        let record = optim.into_bytes().unwrap().to_vec();
        let mut fused = FusedPpo::from_model(&m, &p, OBS, ACT, Some(&record)).unwrap();
        assert!(fused.time.iter().all(|&t| t == 2));
        let m = burn_step(m, &mut optim, &mb(2), cfg, true, &device).0;
        fused.step(&mb(2), cfg, cfg.learning_rate).unwrap();
        assert_close(&fused.params, &flat_parameters(&m), 1e-5, "burn → fused");

        // fused → burn: the fused record loaded into a fresh burn optimiser.
        fused.step(&mb(3), cfg, cfg.learning_rate).unwrap();
        let m = fused.write_into(m).train();
        let mut optim = adam(cfg)
            .from_bytes(Bytes::from_bytes_vec(fused.adam_record().unwrap()))
            .unwrap();
        let m = burn_step(m, &mut optim, &mb(4), cfg, true, &device).0;
        fused.step(&mb(4), cfg, cfg.learning_rate).unwrap();
        assert_close(&fused.params, &flat_parameters(&m), 1e-5, "fused → burn");
    }

    #[test]
    fn a_whole_update_matches_burns_with_and_without_the_actor() {
        // 10 epochs × 4 minibatches, the same shuffles: the two paths agree to rounding,
        // and an update of the critic alone (its warm-up) leaves the actor as it was.
        let device = Device::default().autodiff();
        let cfg = PpoConfig {
            minibatches: 4,
            ..PpoConfig::default()
        };
        let b = batch(64);
        for actor_learns in [true, false] {
            let m = model(Activation::Relu, 3);
            let before = flat_parameters(&m);
            let mut fused =
                FusedPpo::from_model(&m, &preset(Activation::Relu), OBS, ACT, None).unwrap();
            let mut optim = adam(&cfg);
            let (m, want) = ppo::update(
                m,
                &mut optim,
                &b,
                &cfg,
                actor_learns,
                &mut shuffle_rng(1),
                &device,
                &mut || {},
            );
            let mut beats = 0;
            let got = ppo::update_fused(
                &mut fused,
                &b,
                &cfg,
                actor_learns,
                &mut shuffle_rng(1),
                &mut || beats += 1,
            );
            assert_eq!(
                (got.steps, got.epochs, beats),
                (want.steps, want.epochs, 40)
            );
            let after = flat_parameters(&m);
            assert_close(&fused.params, &after, 1e-4, "weights after the update");
            assert!((got.approx_kl - want.approx_kl).abs() < 1e-5);
            assert!((got.value_loss - want.value_loss).abs() < 1e-4 * want.value_loss.max(1.0));
            let split = fused.critic_start;
            let moved = |range: std::ops::Range<usize>| {
                before[range.clone()] != after[range.clone()]
                    && before[range.clone()] != fused.params[range]
            };
            assert_eq!(
                moved(0..split),
                actor_learns,
                "the actor moved: {actor_learns}"
            );
            assert!(moved(split..before.len()), "the critic learns");
        }
    }

    #[test]
    fn a_non_finite_step_leaves_the_weights() {
        let cfg = PpoConfig::default();
        let m = model(Activation::Relu, 4);
        let mut fused =
            FusedPpo::from_model(&m, &preset(Activation::Relu), OBS, ACT, None).unwrap();
        let before = fused.params.clone();
        let mut b = batch(8);
        b.log_probs = vec![-1e30; 8];
        let mb = b.rows(&(0..8).collect::<Vec<_>>(), true);
        assert!(fused.step(&mb, &cfg, 1e-3).is_none());
        assert_eq!(fused.params, before);
        assert!(fused.time.iter().all(|&t| t == 0), "no Adam step counted");
    }

    #[test]
    fn a_model_or_record_that_does_not_fit_is_refused_by_name() {
        let m = model(Activation::Relu, 2);
        let wider = Preset {
            hidden: vec![8, 7],
            ..preset(Activation::Relu)
        };
        let err = FusedPpo::from_model(&m, &wider, OBS, ACT, None)
            .err()
            .unwrap();
        assert!(err.to_string().contains("actor layer 1 weight"), "{err}");
        let err = FusedPpo::from_model(
            &m,
            &preset(Activation::Relu),
            OBS,
            ACT,
            Some(b"not a record"),
        )
        .err()
        .unwrap();
        assert!(matches!(err, FusedError::Record(_)), "{err}");
        // A record for another model's parameter ids is no state for this one: Adam starts
        // afresh for it, as burn's `load_record` does.
        let other = model(Activation::Relu, 2);
        let mut f =
            FusedPpo::from_model(&other, &preset(Activation::Relu), OBS, ACT, None).unwrap();
        let mb = batch(8).rows(&(0..8).collect::<Vec<_>>(), true);
        f.step(&mb, &PpoConfig::default(), 1e-3).unwrap();
        let record = f.adam_record().unwrap();
        let g =
            FusedPpo::from_model(&m, &preset(Activation::Relu), OBS, ACT, Some(&record)).unwrap();
        assert!(g.time.iter().all(|&t| t == 0));
    }
}
