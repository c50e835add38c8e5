//! The actor and critic: separate MLPs, ReLU as in the paper (SPEC §10) or tanh, orthogonally initialised with
//! CleanRL's gains (√2 hidden, 0.01 actor head, 1.0 critic head), and a state-independent
//! log-std starting at 0 unless told otherwise ([`Actor::with_log_std`]).

use burn::module::{Module, ModuleVisitor, Param};
use burn::nn::Linear;
use burn::tensor::activation::{relu, tanh};
use burn::tensor::{Tensor, TensorData};

use crate::Device;
use crate::init::orthogonal;
use crate::preset::{Activation, Preset};

struct Flatten(Vec<f32>);

impl ModuleVisitor for Flatten {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        let values = param.val().into_data().try_to_vec::<f32>();
        self.0.extend(values.expect("f32 parameters"));
    }
}

/// Every parameter value of `module`, in visiting order: the weights themselves, without
/// the parameter ids that make two encodings of equal weights differ byte-wise.
pub fn flat_parameters<M: Module>(module: &M) -> Vec<f32> {
    let mut v = Flatten(Vec::new());
    module.visit(&mut v);
    v.0
}

/// How a new network's weights start.
#[derive(Clone, Copy, Debug)]
enum Init {
    /// Orthogonal × gain, seeded (a fresh network).
    Orthogonal(u64),
    /// Zeros: the shape only, for weights about to be loaded. A 2048-wide orthogonal matrix
    /// takes seconds to draw (a QR decomposition); loading a policy must not pay for it.
    Zeros,
}

impl Init {
    fn offset(self, k: u64) -> Self {
        match self {
            Init::Orthogonal(seed) => Init::Orthogonal(seed.wrapping_add(k)),
            Init::Zeros => Init::Zeros,
        }
    }
}

/// A linear layer `inputs → outputs` with orthogonal weights × `gain` (or zeros) and zero bias.
fn linear(inputs: usize, outputs: usize, gain: f32, init: Init, device: &Device) -> Linear {
    let Init::Orthogonal(seed) = init else {
        return Linear {
            weight: Param::from_tensor(Tensor::zeros([inputs, outputs], device)),
            bias: Some(Param::from_tensor(Tensor::zeros([outputs], device))),
        };
    };
    // burn stores the weight as [inputs, outputs]; `orthogonal` gives [outputs, inputs].
    let w = orthogonal(outputs, inputs, gain, seed);
    let mut transposed = vec![0.0; w.len()];
    for o in 0..outputs {
        for i in 0..inputs {
            transposed[i * outputs + o] = w[o * inputs + i];
        }
    }
    Linear {
        weight: Param::from_tensor(Tensor::from_data(
            TensorData::new(transposed, [inputs, outputs]),
            device,
        )),
        bias: Some(Param::from_tensor(Tensor::zeros([outputs], device))),
    }
}

/// Hidden layers with the preset's activation after each.
#[derive(Module, Debug)]
pub struct Mlp {
    layers: Vec<Linear>,
    #[module(skip)]
    activation: Activation,
}

impl Mlp {
    fn new(inputs: usize, preset: &Preset, init: Init, device: &Device) -> Self {
        let mut layers = Vec::with_capacity(preset.hidden.len());
        let mut width = inputs;
        for (i, &h) in preset.hidden.iter().enumerate() {
            layers.push(linear(
                width,
                h,
                std::f32::consts::SQRT_2,
                init.offset(i as u64),
                device,
            ));
            width = h;
        }
        Self {
            layers,
            activation: preset.activation,
        }
    }

    /// [N, inputs] → [N, last hidden width].
    pub fn forward(&self, mut x: Tensor<2>) -> Tensor<2> {
        for layer in &self.layers {
            x = layer.forward(x);
            x = match self.activation {
                Activation::Relu => relu(x),
                Activation::Tanh => tanh(x),
            };
        }
        x
    }
}

/// The policy network: observation → action mean; log-std is a free parameter.
#[derive(Module, Debug)]
pub struct Actor {
    body: Mlp,
    mean: Linear,
    log_std: Param<Tensor<1>>,
}

impl Actor {
    /// A freshly initialised actor for `preset`, seeded.
    pub fn new(
        preset: &Preset,
        obs_dim: usize,
        action_dim: usize,
        seed: u64,
        device: &Device,
    ) -> Self {
        Self::build(preset, obs_dim, action_dim, Init::Orthogonal(seed), device)
    }

    /// An actor of `preset`'s shape with zero weights, to load weights into.
    pub fn zeroed(preset: &Preset, obs_dim: usize, action_dim: usize, device: &Device) -> Self {
        Self::build(preset, obs_dim, action_dim, Init::Zeros, device)
    }

    fn build(
        preset: &Preset,
        obs_dim: usize,
        action_dim: usize,
        init: Init,
        device: &Device,
    ) -> Self {
        let last = *preset.hidden.last().unwrap_or(&obs_dim);
        Self {
            body: Mlp::new(obs_dim, preset, init, device),
            mean: linear(last, action_dim, 0.01, init.offset(1_000), device),
            log_std: Param::from_tensor(Tensor::zeros([action_dim], device)),
        }
    }

    /// Action means [N, action_dim] for normalised observations [N, obs_dim].
    pub fn forward(&self, obs: Tensor<2>) -> Tensor<2> {
        self.mean.forward(self.body.forward(obs))
    }

    /// The hidden layers, the mean head and the nonlinearity (for [`crate::host::HostActor`]).
    pub(crate) fn layers(&self) -> (&[Linear], &Linear, Activation) {
        (&self.body.layers, &self.mean, self.body.activation)
    }

    /// The state-independent log standard deviation [action_dim].
    pub fn log_std(&self) -> Tensor<1> {
        self.log_std.val()
    }

    /// The same actor with every log-std set to `log_std` (a fresh actor starts at 0: σ = 1
    /// in action units).
    pub fn with_log_std(mut self, log_std: f32) -> Self {
        let old = self.log_std.val();
        let [n] = old.dims();
        // From data, not `Tensor::full`: with a `full` log-std, `learner train` drifted from
        // its actors' policy (approx-KL 0.22 on the first batch instead of 0.005).
        let values = Tensor::from_data(TensorData::new(vec![log_std; n], [n]), &old.device());
        self.log_std = Param::from_tensor(values);
        self
    }
}

/// The value network: observation → V(s).
#[derive(Module, Debug)]
pub struct Critic {
    body: Mlp,
    value: Linear,
}

impl Critic {
    /// A freshly initialised critic for `preset`, seeded.
    pub fn new(preset: &Preset, obs_dim: usize, seed: u64, device: &Device) -> Self {
        Self::build(preset, obs_dim, Init::Orthogonal(seed), device)
    }

    fn build(preset: &Preset, obs_dim: usize, init: Init, device: &Device) -> Self {
        let last = *preset.hidden.last().unwrap_or(&obs_dim);
        Self {
            body: Mlp::new(obs_dim, preset, init.offset(2_000), device),
            value: linear(last, 1, 1.0, init.offset(3_000), device),
        }
    }

    /// V(s) [N] for normalised observations [N, obs_dim].
    pub fn forward(&self, obs: Tensor<2>) -> Tensor<1> {
        let v: Tensor<2> = self.value.forward(self.body.forward(obs));
        v.flatten(0, 1)
    }
}

/// Actor and critic together: what the learner trains and checkpoints.
#[derive(Module, Debug)]
pub struct ActorCritic {
    /// The policy.
    pub actor: Actor,
    /// The value function.
    pub critic: Critic,
}

impl ActorCritic {
    /// Both networks for `preset`, seeded.
    pub fn new(
        preset: &Preset,
        obs_dim: usize,
        action_dim: usize,
        seed: u64,
        device: &Device,
    ) -> Self {
        Self {
            actor: Actor::new(preset, obs_dim, action_dim, seed, device),
            critic: Critic::new(preset, obs_dim, seed, device),
        }
    }

    /// Both networks of `preset`'s shape with zero weights, to load a checkpoint into.
    pub fn zeroed(preset: &Preset, obs_dim: usize, action_dim: usize, device: &Device) -> Self {
        Self {
            actor: Actor::zeroed(preset, obs_dim, action_dim, device),
            critic: Critic::build(preset, obs_dim, Init::Zeros, device),
        }
    }

    /// V(s) [N].
    pub fn value(&self, obs: Tensor<2>) -> Tensor<1> {
        self.critic.forward(obs)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::optim::{AdamConfig, GradientsParams, ModuleOptimizer};

    #[test]
    fn each_action_dimension_has_its_own_log_std() {
        let device = Device::default().autodiff();
        let actor = Actor::new(&Preset::cpu(), 11, 2, 1, &device).with_log_std(-0.5);
        let start: Vec<f32> = actor.log_std().into_data().try_to_vec().unwrap();
        assert_eq!(start, vec![-0.5, -0.5]);
        // A loss on the first dimension moves the first dimension only.
        let loss = actor.log_std().narrow(0, 0, 1).sum();
        let grads = GradientsParams::from_grads(loss.backward(), &actor);
        let mut optim: ModuleOptimizer = AdamConfig::new().init();
        let actor = optim.step(0.1, actor, grads);
        let after: Vec<f32> = actor.log_std().into_data().try_to_vec().unwrap();
        assert!(after[0] < -0.55, "{after:?}");
        assert_eq!(after[1], -0.5, "{after:?}");
    }
}
