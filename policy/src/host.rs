//! MLP arithmetic on the host, without burn: a forward pass and its backward pass over
//! weights in one flat buffer, the matrix products in the `gemm` crate's sgemm (the kernels
//! burn's CPU backend uses, picked for the CPU at run time) and every other loop written
//! out.
//!
//! At the CPU preset's shapes — two 64-wide layers, 16 to 128 rows — a burn forward pass
//! costs its per-operation overhead, not its arithmetic. [`HostActor`] is what
//! [`crate::LoadedPolicy`] acts with on the CPU backend; the learner's fused PPO update is
//! built on [`HostNet`]. Both compute what [`crate::Actor::forward`] and
//! [`crate::Critic::forward`] compute, to float rounding (tested here and in the learner).

use burn::tensor::Tensor;

use crate::Device;
use crate::net::Actor;
use crate::preset::Activation;

/// Whether `device` is burn's CPU backend (flex), where the host path is the faster one.
pub fn on_cpu_backend(device: &Device) -> bool {
    let base = device.clone().inner();
    matches!(base.as_dispatch(), burn_dispatch::DispatchDevice::Flex(_))
}

/// A linear layer `inputs → outputs` in a flat buffer: weight `[inputs, outputs]` row-major (burn's layout),
/// then bias `[outputs]`, as offsets into the flat buffer.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Dense {
    /// Input width.
    pub inputs: usize,
    /// Output width.
    pub outputs: usize,
    /// Offset of the weight.
    pub weight: usize,
    /// Offset of the bias.
    pub bias: usize,
}

/// An MLP: hidden layers with the activation after each, then a linear head.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct HostNet {
    /// The hidden layers, input first.
    pub hidden: Vec<Dense>,
    /// The linear head.
    pub head: Dense,
    /// The hidden layers' nonlinearity.
    pub activation: Activation,
}

/// The activations one forward pass keeps for its backward pass.
#[derive(Debug, Default)]
pub struct Trace {
    /// Post-activation outputs of each hidden layer, `[rows, width]`.
    pub hidden: Vec<Vec<f32>>,
    /// The head's output, `[rows, outputs]`.
    pub out: Vec<f32>,
    /// Where [`HostNet::backward`] starts: ∂L/∂out, `[rows, outputs]`, written by the
    /// caller (overwritten by the pass).
    pub grad: Vec<f32>,
    back: Vec<f32>,
}

/// `c = a · b` (`beta` 0) or `c += a · b` (`beta` 1) for row-major `a` `[m, k]` and `b`
/// `[k, n]`, either read transposed from its stored layout.
#[allow(clippy::too_many_arguments)]
pub fn gemm(
    m: usize,
    k: usize,
    n: usize,
    a: &[f32],
    a_transposed: bool,
    b: &[f32],
    b_transposed: bool,
    c: &mut [f32],
    beta: f32,
) {
    debug_assert!(a.len() >= m * k && b.len() >= k * n && c.len() >= m * n);
    // Row and column strides of the logical matrices in their stored buffers.
    let (rsa, csa) = if a_transposed { (1, m) } else { (k, 1) };
    let (rsb, csb) = if b_transposed { (1, k) } else { (n, 1) };
    // SAFETY: the strides describe matrices inside the slices, checked above.
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            c.as_mut_ptr(),
            1,
            n as isize,
            beta != 0.0,
            a.as_ptr(),
            csa as isize,
            rsa as isize,
            b.as_ptr(),
            csb as isize,
            rsb as isize,
            beta,
            1.0,
            false,
            false,
            false,
            gemm::Parallelism::None,
        );
    }
}

impl HostNet {
    /// Forward pass over `rows` rows of `x` (`[rows, inputs]`), keeping what backward needs;
    /// the output is `trace.out` (`[rows, outputs]`).
    pub fn forward(&self, params: &[f32], x: &[f32], rows: usize, trace: &mut Trace) {
        let activation = self.activation;
        trace.hidden.resize_with(self.hidden.len(), Vec::new);
        let mut input = x;
        for (layer, out) in self.hidden.iter().zip(trace.hidden.iter_mut()) {
            layer.forward(params, input, rows, out);
            match activation {
                Activation::Relu => out.iter_mut().for_each(|z| *z = z.max(0.0)),
                Activation::Tanh => out.iter_mut().for_each(|z| *z = z.tanh()),
            }
            input = out;
        }
        self.head.forward(params, input, rows, &mut trace.out);
    }

    /// Backward pass of the last [`HostNet::forward`] over `x` from `trace.grad`, adding
    /// each parameter's gradient into `grads` (laid out as `params`).
    pub fn backward(
        &self,
        params: &[f32],
        x: &[f32],
        rows: usize,
        trace: &mut Trace,
        grads: &mut [f32],
    ) {
        let activation = self.activation;
        let Trace {
            hidden,
            grad: d_out,
            back: scratch,
            ..
        } = trace;
        let layers: Vec<&Dense> = self
            .hidden
            .iter()
            .chain(std::iter::once(&self.head))
            .collect();
        for l in (0..layers.len()).rev() {
            let layer = layers[l];
            let input: &[f32] = if l == 0 { x } else { &hidden[l - 1] };
            // dW += inputᵀ · dz; db += Σ_rows dz.
            gemm(
                layer.inputs,
                rows,
                layer.outputs,
                input,
                true,
                d_out,
                false,
                &mut grads[layer.weight..layer.weight + layer.inputs * layer.outputs],
                1.0,
            );
            let db = &mut grads[layer.bias..layer.bias + layer.outputs];
            for row in d_out.chunks_exact(layer.outputs) {
                db.iter_mut().zip(row).for_each(|(g, d)| *g += d);
            }
            if l == 0 {
                break;
            }
            // d(input) = dz · Wᵀ, then through the activation that produced the input.
            scratch.resize(rows * layer.inputs, 0.0);
            gemm(
                rows,
                layer.outputs,
                layer.inputs,
                d_out,
                false,
                &params[layer.weight..layer.weight + layer.inputs * layer.outputs],
                true,
                scratch,
                0.0,
            );
            match activation {
                Activation::Relu => scratch
                    .iter_mut()
                    .zip(input)
                    .for_each(|(d, h)| *d = if *h > 0.0 { *d } else { 0.0 }),
                Activation::Tanh => scratch
                    .iter_mut()
                    .zip(input)
                    .for_each(|(d, h)| *d *= 1.0 - h * h),
            }
            std::mem::swap(d_out, scratch);
        }
    }
}

impl Dense {
    /// `out = x · W + b` for `rows` rows of `x`.
    pub fn forward(&self, params: &[f32], x: &[f32], rows: usize, out: &mut Vec<f32>) {
        let bias = &params[self.bias..self.bias + self.outputs];
        out.clear();
        for _ in 0..rows {
            out.extend_from_slice(bias);
        }
        gemm(
            rows,
            self.inputs,
            self.outputs,
            x,
            false,
            &params[self.weight..self.weight + self.inputs * self.outputs],
            false,
            out,
            1.0,
        );
    }
}

/// An actor's mean network on the host: its weights copied out of burn once, at load.
#[derive(Clone, Debug)]
pub struct HostActor {
    net: HostNet,
    params: Vec<f32>,
}

impl HostActor {
    /// The weights of `actor`'s body and mean head.
    pub fn new(actor: &Actor) -> Self {
        let mut params = Vec::new();
        let mut dense = |w: &Tensor<2>, b: Option<&Tensor<1>>| {
            let [inputs, outputs] = w.dims();
            let weight = params.len();
            params.extend(w.clone().into_data().iter::<f32>());
            let bias = params.len();
            match b {
                Some(b) => params.extend(b.clone().into_data().iter::<f32>()),
                None => params.extend(std::iter::repeat_n(0.0, outputs)),
            }
            Dense {
                inputs,
                outputs,
                weight,
                bias,
            }
        };
        let (layers, head, activation) = actor.layers();
        let hidden = layers
            .iter()
            .map(|l| dense(&l.weight.val(), l.bias.as_ref().map(|b| b.val()).as_ref()))
            .collect();
        let head = dense(
            &head.weight.val(),
            head.bias.as_ref().map(|b| b.val()).as_ref(),
        );
        Self {
            net: HostNet {
                hidden,
                head,
                activation,
            },
            params,
        }
    }

    /// Action means `[rows, action_dim]` for normalised features `x` (`[rows, inputs]`).
    pub fn means(&self, x: &[f32], rows: usize) -> Vec<f32> {
        let mut trace = Trace::default();
        self.net.forward(&self.params, x, rows, &mut trace);
        trace.out
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::preset::Preset;
    use burn::tensor::TensorData;

    #[test]
    fn the_host_actor_computes_burns_means() {
        let device = Device::default();
        for activation in [Activation::Relu, Activation::Tanh] {
            let preset = Preset {
                name: "t".into(),
                hidden: vec![16, 8],
                activation,
            };
            let actor = Actor::new(&preset, 7, 3, 4, &device);
            let rows = 5;
            let x: Vec<f32> = (0..rows * 7)
                .map(|i| (i as f32 * 0.37).sin() * 2.0)
                .collect();
            let want: Vec<f32> = actor
                .forward(Tensor::from_data(
                    TensorData::new(x.clone(), [rows, 7]),
                    &device,
                ))
                .into_data()
                .try_to_vec()
                .unwrap();
            let got = HostActor::new(&actor).means(&x, rows);
            assert_eq!(got.len(), want.len());
            for (g, w) in got.iter().zip(&want) {
                assert!(
                    (g - w).abs() <= 1e-6 * w.abs().max(1.0),
                    "{activation:?}: {g} vs {w}"
                );
            }
        }
        assert!(on_cpu_backend(&device) && on_cpu_backend(&device.clone().autodiff()));
    }
}
