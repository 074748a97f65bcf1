//! MLPs on the GPU: a dense layer's forward (matmul, bias, activation) and
//! backward (to the input, and to the weights and biases), chained over an
//! `mlp::MlpLayout` exactly as `Mlp::forward` / `Mlp::backward` do. The
//! parameters stay in one buffer per network in the CPU's layout (per
//! layer `W` row-major `outputs × inputs`, then the bias).
//!
//! These are the straightforward kernels (one invocation per output value,
//! no tiling): right first, fast later. The generated per-shape kernels
//! are in `fused.rs` (and, fused with the encoding for rendering,
//! `fused_encoding.rs`).
//! The parameter gradient is a two-stage fixed-order reduction over chunks
//! of samples ([`MlpKernels::chunk`]); one chunk reproduces the CPU's
//! summation order.

use newton_field::{reference::Activation, reference::Linear, reference::MlpLayout};

use crate::context::{Gpu, Kernel, WG};
use crate::params::{count, ActivationBackward, LinearBackwardDw, LinearBackwardDx, LinearForward, ReducePartials};
use crate::shaders::compose;
use crate::GpuError;

/// The shaders' code for an activation.
pub fn act_code(a: Activation) -> u32 {
    match a {
        Activation::None => 0,
        Activation::Relu => 1,
        Activation::Sigmoid => 2,
    }
}

/// `linear_backward_dx.wgsl`'s parameters for `n` rows through layer `l`
/// (its weights at `offset`), the input's activation `act`.
fn dx_params(n: usize, l: Linear, offset: usize, act: u32) -> Result<LinearBackwardDx, GpuError> {
    Ok(LinearBackwardDx {
        n: count(n)?,
        inputs: count(l.inputs)?,
        outputs: count(l.outputs)?,
        offset: count(offset)?,
        act,
    })
}

/// The layer kernels.
pub struct MlpKernels {
    forward: Kernel,
    dx: Kernel,
    dw: Kernel,
    reduce: Kernel,
    act_back: Kernel,
    /// Samples per chunk of the parameter-gradient reduction (0: the
    /// whole batch in one chunk, the CPU's order).
    pub chunk: usize,
}

/// A network's activations on the device (each layer's activated output)
/// and the backward's scratch, for up to `capacity` samples.
pub struct MlpBuffers {
    pub capacity: usize,
    pub outs: Vec<wgpu::Buffer>,
    grad: [wgpu::Buffer; 2],
    partial: wgpu::Buffer,
    partial_len: usize,
    /// Whether the backward's scratch is allocated.
    backward: bool,
    /// Per layer: ∂L/∂(pre-activation output), written by the fused
    /// backward (`fused.rs`) for the weight gradients.
    pub gs: Vec<wgpu::Buffer>,
}

impl MlpBuffers {
    pub fn new(gpu: &Gpu, layout: &MlpLayout, capacity: usize) -> MlpBuffers {
        let widest = layout.layers.iter().map(|l| l.inputs.max(l.outputs)).max().unwrap_or(1);
        MlpBuffers {
            capacity,
            outs: layout.layers.iter().map(|l| gpu.zeros("mlp layer out", capacity * l.outputs)).collect(),
            grad: [gpu.zeros("mlp grad a", capacity * widest), gpu.zeros("mlp grad b", capacity * widest)],
            partial: gpu.zeros("mlp partial", 1),
            partial_len: 1,
            backward: true,
            gs: layout.layers.iter().map(|l| gpu.zeros("mlp layer grad", capacity * l.outputs)).collect(),
        }
    }

    /// Activations only, for forward passes (rendering): the backward's
    /// scratch is left empty.
    pub fn forward_only(gpu: &Gpu, layout: &MlpLayout, capacity: usize) -> MlpBuffers {
        MlpBuffers {
            capacity,
            outs: layout.layers.iter().map(|l| gpu.zeros("mlp layer out", capacity * l.outputs)).collect(),
            grad: [gpu.zeros("mlp grad a", 1), gpu.zeros("mlp grad b", 1)],
            partial: gpu.zeros("mlp partial", 1),
            partial_len: 1,
            backward: false,
            gs: Vec::new(),
        }
    }

    /// The network's output (`n × outputs`).
    pub fn output(&self) -> Option<&wgpu::Buffer> {
        self.outs.last()
    }
}

impl MlpKernels {
    pub fn new(gpu: &Gpu) -> Result<MlpKernels, GpuError> {
        Ok(MlpKernels {
            forward: Kernel::new(gpu, "linear_forward", &compose("linear_forward")?, "main", WG)?,
            dx: Kernel::new(gpu, "linear_backward_dx", &compose("linear_backward_dx")?, "main", WG)?,
            dw: Kernel::new(gpu, "linear_backward_dw", &compose("linear_backward_dw")?, "main", WG)?,
            reduce: Kernel::new(gpu, "reduce_partials", &compose("reduce_partials")?, "main", WG)?,
            act_back: Kernel::new(gpu, "activation_backward", &compose("activation_backward")?, "main", WG)?,
            chunk: 256,
        })
    }

    /// `y = act(x Wᵀ + b)` for `n` samples; the layer's parameters start at
    /// `offset` in `params`.
    #[allow(clippy::too_many_arguments)]
    pub fn record_linear_forward(
        &self,
        gpu: &Gpu,
        enc: &mut wgpu::CommandEncoder,
        layer: Linear,
        offset: usize,
        act: Activation,
        params: &wgpu::Buffer,
        x: &wgpu::Buffer,
        y: &wgpu::Buffer,
        n: usize,
    ) -> Result<(), GpuError> {
        let p = LinearForward {
            n: count(n)?,
            inputs: count(layer.inputs)?,
            outputs: count(layer.outputs)?,
            act: act_code(act),
            offset: count(offset)?,
        };
        self.forward.record(gpu, enc, &p, &[params, x, y], (n * layer.outputs) as u64)
    }

    /// `Mlp::forward` over `n` samples of `x`; the output is
    /// `bufs.output()`.
    #[allow(clippy::too_many_arguments)]
    pub fn record_forward(
        &self,
        gpu: &Gpu,
        enc: &mut wgpu::CommandEncoder,
        layout: &MlpLayout,
        params: &wgpu::Buffer,
        x: &wgpu::Buffer,
        n: usize,
        bufs: &MlpBuffers,
    ) -> Result<(), GpuError> {
        check_capacity(bufs, n)?;
        let last = layout.layers.len().saturating_sub(1);
        for (k, l) in layout.layers.iter().enumerate() {
            let input = if k == 0 { x } else { &bufs.outs[k - 1] };
            let act = if k == last { layout.output } else { layout.hidden };
            self.record_linear_forward(gpu, enc, *l, layout.offset(k), act, params, input, &bufs.outs[k], n)?;
        }
        Ok(())
    }

    /// `Mlp::backward`: from `d_out` (`∂L/∂output`, after the output
    /// activation) adds the parameter gradient to `dparams` and, if given,
    /// writes `∂L/∂x` to `dx`. Needs the activations of the forward in
    /// `bufs`.
    #[allow(clippy::too_many_arguments)]
    pub fn record_backward(
        &self,
        gpu: &Gpu,
        enc: &mut wgpu::CommandEncoder,
        layout: &MlpLayout,
        params: &wgpu::Buffer,
        x: &wgpu::Buffer,
        n: usize,
        bufs: &mut MlpBuffers,
        d_out: &wgpu::Buffer,
        dx: Option<&wgpu::Buffer>,
        dparams: &wgpu::Buffer,
    ) -> Result<(), GpuError> {
        check_capacity(bufs, n)?;
        if !bufs.backward {
            return Err(GpuError::InvalidInput(
                "mlp buffers made by MlpBuffers::forward_only have no backward scratch".into(),
            ));
        }
        if layout.layers.is_empty() || n == 0 {
            return Ok(());
        }
        self.ensure_partial(gpu, layout, n, bufs);
        let last = layout.layers.len() - 1;
        let out = layout.layers[last].outputs;
        let p = ActivationBackward { n: count(n * out)?, act: act_code(layout.output) };
        self.act_back.record(gpu, enc, &p, &[d_out, &bufs.outs[last], &bufs.grad[0]], (n * out) as u64)?;
        let mut cur = 0;
        for k in (0..=last).rev() {
            let l = layout.layers[k];
            let off = layout.offset(k);
            let input = if k == 0 { x } else { &bufs.outs[k - 1] };
            let g = &bufs.grad[cur];
            self.record_param_grad(gpu, enc, l, off, g, input, n, bufs, dparams)?;
            if k > 0 {
                let p = dx_params(n, l, off, act_code(layout.hidden))?;
                self.dx.record(gpu, enc, &p, &[params, g, input, &bufs.grad[1 - cur]], (n * l.inputs) as u64)?;
                cur = 1 - cur;
            } else if let Some(dx) = dx {
                let p = dx_params(n, l, off, 0)?;
                self.dx.record(gpu, enc, &p, &[params, g, x, dx], (n * l.inputs) as u64)?;
            }
        }
        Ok(())
    }
}

impl MlpKernels {
    /// Chunks of the parameter-gradient reduction for `n` samples.
    fn chunks(&self, n: usize) -> (usize, usize) {
        let chunk = if self.chunk == 0 { n } else { self.chunk.min(n) }.max(1);
        (chunk, n.div_ceil(chunk))
    }

    /// Grows the reduction's partial sums for `n` samples of `layout`.
    pub fn ensure_partial(&self, gpu: &Gpu, layout: &MlpLayout, n: usize, bufs: &mut MlpBuffers) {
        let (_, chunks) = self.chunks(n);
        let most = layout.layers.iter().map(|l| l.param_count()).max().unwrap_or(1);
        if chunks * most > bufs.partial_len {
            bufs.partial_len = chunks * most;
            bufs.partial = gpu.zeros("mlp partial", bufs.partial_len);
        }
    }

    /// One layer's parameter gradient, added to `dparams` at `offset`: from
    /// `g` (∂L/∂ its pre-activation output, `n × outputs`) and its `input`
    /// (`n × inputs`), summed per chunk of [`MlpKernels::chunk`] samples
    /// and the chunks in order. Needs [`MlpKernels::ensure_partial`] first.
    #[allow(clippy::too_many_arguments)]
    pub fn record_param_grad(
        &self,
        gpu: &Gpu,
        enc: &mut wgpu::CommandEncoder,
        l: Linear,
        offset: usize,
        g: &wgpu::Buffer,
        input: &wgpu::Buffer,
        n: usize,
        bufs: &MlpBuffers,
        dparams: &wgpu::Buffer,
    ) -> Result<(), GpuError> {
        let (chunk, chunks) = self.chunks(n);
        if chunks * l.param_count() > bufs.partial_len {
            return Err(GpuError::InvalidInput("mlp: partial sums too small (ensure_partial first)".into()));
        }
        let p = LinearBackwardDw {
            n: count(n)?,
            inputs: count(l.inputs)?,
            outputs: count(l.outputs)?,
            chunk: count(chunk)?,
            chunks: count(chunks)?,
        };
        self.dw.record(gpu, enc, &p, &[g, input, &bufs.partial], (chunks * l.param_count()) as u64)?;
        let p = ReducePartials { count: count(l.param_count())?, chunks: count(chunks)?, offset: count(offset)? };
        self.reduce.record(gpu, enc, &p, &[&bufs.partial, dparams], l.param_count() as u64)
    }
}

fn check_capacity(bufs: &MlpBuffers, n: usize) -> Result<(), GpuError> {
    if n > bufs.capacity {
        return Err(GpuError::InvalidInput(format!("mlp buffers hold {} samples, got {n}", bufs.capacity)));
    }
    Ok(())
}
