//! Fused MLP kernels generated for one network's shape, one invocation per
//! sample: the forward runs every layer in one kernel
//! ([`forward_source`]), the backward takes the gradient down through
//! every layer to the input in one kernel ([`backward_source`]) and leaves
//! each layer's weight gradient to the layer kernels' chunked, fixed-order
//! reduction. Each layer's input (forward) or output gradient (backward)
//! count is a constant, so those values sit in named registers rather than
//! in a private array (which GPUs and CPU drivers alike spill to memory
//! when indexed dynamically); the other loop stays a loop, uniform across
//! invocations, so the generated code is one multiply-add per weight row
//! entry and compiles quickly (fully unrolled networks took lavapipe's
//! LLVM tens of seconds to compile). [`Network`] picks these kernels
//! where a shape allows and the layer kernels elsewhere. The forward's
//! layer code ([`forward_layers`]) is shared with the encoding fused into
//! the network (`fused_encoding.rs`), whose first layer reads registers,
//! and with the fused ray march (`march.rs`), whose layers all stay in
//! registers ([`LayerIo`]).
//!
//! The arithmetic is that of `linear_forward.wgsl`,
//! `activation_backward.wgsl` and `linear_backward_dx.wgsl` (and the
//! CPU's): sums over i (forward) or o (backward) in order from 0 by fused
//! multiply-adds, the bias last, the same activation derivatives; so the
//! values are those of the layer-by-layer kernels (bit for bit on
//! lavapipe, `tests/wgpu_mlp.rs`).

use std::fmt::Write;

use newton_field::{reference::Activation, reference::MlpLayout};

use crate::context::{Gpu, Kernel, WG};
use crate::mlp::{act_code, MlpBuffers, MlpKernels};
use crate::params::{count, Count};
use crate::GpuError;

/// Layers a generated kernel takes (each layer's output is one binding).
pub const MAX_LAYERS: usize = 6;
/// Widest layer input or output the generator unrolls.
pub const MAX_WIDTH: usize = 256;

/// Whether [`FusedMlp`] handles `layout`.
pub fn mlp_fusable(layout: &MlpLayout) -> bool {
    !layout.layers.is_empty()
        && layout.layers.len() <= MAX_LAYERS
        && layout.layers.iter().all(|l| l.inputs <= MAX_WIDTH && l.outputs <= MAX_WIDTH)
}

fn act_expr(act: Activation, v: &str) -> String {
    match act_code(act) {
        1 => format!("max({v}, 0.0)"),
        2 => format!("1.0 / (1.0 + exp(-{v}))"),
        _ => v.to_string(),
    }
}

/// The forward of `layout`: every layer's activated output is written
/// (binding 3 + k) and read back by the next layer. Each layer's inputs
/// are loaded into named registers (the input count is a constant), the
/// outputs are a loop (uniform across invocations, so every weight load is
/// one broadcast), and the inner product over the inputs is unrolled:
/// the code is one multiply-add per input per layer, so it compiles
/// quickly (fully unrolled networks took lavapipe's LLVM tens of seconds).
pub fn forward_source(layout: &MlpLayout) -> String {
    let mut s = String::new();
    let _ = writeln!(s, "// Generated: fused forward of an MLP {}.", shape(layout));
    let _ = writeln!(s, "struct Params {{ n: u32 }}");
    let _ = writeln!(s, "@group(0) @binding(0) var<uniform> p: Params;");
    let _ = writeln!(s, "@group(0) @binding(1) var<storage, read> w: array<f32>;");
    let _ = writeln!(s, "@group(0) @binding(2) var<storage, read> x: array<f32>;");
    s.push_str(&output_bindings(layout, 3));
    let _ = writeln!(s, "@compute @workgroup_size(WG)");
    let _ = writeln!(s, "fn main(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>, @builtin(local_invocation_index) lid: u32) {{");
    let _ = writeln!(s, "    let b = linear_index(wid, nwg, lid, WG);");
    let _ = writeln!(s, "    if b >= p.n {{ return; }}");
    let inputs = layout.layers.first().map_or(0, |l| l.inputs);
    s.push_str(&forward_layers(layout, &|i| format!("x[b * {inputs}u + {i}u]"), LayerIo::STORAGE));
    let _ = writeln!(s, "}}");
    s
}

/// `[(inputs, outputs), ...]` of the layers, for the generated code's header.
pub fn shape(layout: &MlpLayout) -> String {
    format!("{:?}", layout.layers.iter().map(|l| (l.inputs, l.outputs)).collect::<Vec<_>>())
}

/// The bindings of every layer's output, `y0` at `first`.
pub fn output_bindings(layout: &MlpLayout, first: usize) -> String {
    let mut s = String::new();
    for k in 0..layout.layers.len() {
        let _ = writeln!(s, "@group(0) @binding({}) var<storage, read_write> y{k}: array<f32>;", first + k);
    }
    s
}

/// Where a generated forward's layers keep their outputs.
#[derive(Debug, Clone, Copy)]
pub struct LayerIo<'a> {
    /// The parameters' buffer.
    pub weights: &'a str,
    /// Layer k's output is `{prefix}{k}`.
    pub prefix: &'a str,
    /// Each layer's output in a private array the code declares (the
    /// march, `march.rs`), else in its storage buffer at sample `b`.
    pub private: bool,
}

impl LayerIo<'static> {
    /// The fused forwards' layout: parameters `w`, layer k writes `y{k}`
    /// (a storage buffer) at sample `b`.
    pub const STORAGE: LayerIo<'static> = LayerIo { weights: "w", prefix: "y", private: false };
}

/// The body of a fused forward once sample `b` is known (with
/// [`LayerIo::STORAGE`]) or a sample's registers are (private outputs):
/// the first layer's input `i` is the expression `input(i)` (a load, or a
/// register the caller computed).
pub fn forward_layers(layout: &MlpLayout, input: &dyn Fn(usize) -> String, io: LayerIo) -> String {
    let last = layout.layers.len().saturating_sub(1);
    let (w, y) = (io.weights, io.prefix);
    let mut s = String::new();
    for (k, l) in layout.layers.iter().enumerate() {
        let off = layout.offset(k);
        let act = if k == last { layout.output } else { layout.hidden };
        if io.private {
            let _ = writeln!(s, "    var {y}{k}: array<f32, {}>;", l.outputs);
        }
        let _ = writeln!(s, "    {{");
        for i in 0..l.inputs {
            let src = match (k, io.private) {
                (0, _) => input(i),
                (_, true) => format!("{y}{}[{i}u]", k - 1),
                (_, false) => format!("{y}{}[b * {}u + {i}u]", k - 1, l.inputs),
            };
            let _ = writeln!(s, "        let a{i} = {src};");
        }
        let at = if io.private {
            "o".to_string()
        } else {
            let _ = writeln!(s, "        let yb = b * {}u;", l.outputs);
            "yb + o".to_string()
        };
        let _ = writeln!(s, "        for (var o = 0u; o < {}u; o++) {{", l.outputs);
        let _ = writeln!(s, "            let r = {off}u + o * {}u;", l.inputs);
        let _ = writeln!(s, "            var acc = 0.0;");
        for i in 0..l.inputs {
            let _ = writeln!(s, "            acc = fma({w}[r + {i}u], a{i}, acc);");
        }
        let v = format!("(acc + {w}[{}u + o])", off + l.inputs * l.outputs);
        let _ = writeln!(s, "            {y}{k}[{at}] = {};", act_expr(act, &v));
        let _ = writeln!(s, "        }}");
        let _ = writeln!(s, "    }}");
    }
    s
}

/// `act'` from the activated output `y`, as `activation_backward.wgsl` and
/// `linear_backward_dx.wgsl` apply it (`v · factor`).
fn act_factor(act: Activation, y: &str) -> Option<String> {
    match act_code(act) {
        1 => Some(format!("select(0.0, 1.0, {y} > 0.0)")),
        2 => Some(format!("{y} * (1.0 - {y})")),
        _ => None,
    }
}

/// The backward through `layout` to every layer's pre-activation output
/// gradient (binding 3 + L + k, for the weight gradients) and, with
/// `dx`, to the input (the last binding; the layers' outputs the
/// activations' derivatives need come first, [`backward_reads`]): the output activation's
/// derivative from `d_out`, then per layer from the top
/// `∂L/∂x_i = Σ_o W[o, i] g_o` (o in order, fused multiply-adds, as
/// `linear_backward_dx.wgsl`) times the hidden activation's derivative.
/// Each layer's g sits in named registers; the loop over i is uniform.
/// Which layers' outputs the backward reads (for an activation's
/// derivative; a layer without activation needs none). Only these are
/// bound: a binding the shader does not use is not in its layout.
pub fn backward_reads(layout: &MlpLayout) -> Vec<bool> {
    let last = layout.layers.len() - 1;
    (0..=last).map(|k| act_factor(if k == last { layout.output } else { layout.hidden }, "y").is_some()).collect()
}

pub fn backward_source(layout: &MlpLayout, dx: bool) -> String {
    let layers = layout.layers.len();
    let last = layers - 1;
    let reads = backward_reads(layout);
    let mut s = String::new();
    let _ = writeln!(s, "// Generated: fused backward of an MLP {} (dx: {dx}).", shape(layout));
    let _ = writeln!(s, "struct Params {{ n: u32 }}");
    let _ = writeln!(s, "@group(0) @binding(0) var<uniform> p: Params;");
    let _ = writeln!(s, "@group(0) @binding(1) var<storage, read> w: array<f32>;");
    let _ = writeln!(s, "@group(0) @binding(2) var<storage, read> d_out: array<f32>;");
    let mut binding = 3;
    for (k, _) in reads.iter().enumerate().filter(|r| *r.1) {
        let _ = writeln!(s, "@group(0) @binding({binding}) var<storage, read> y{k}: array<f32>;");
        binding += 1;
    }
    for k in 0..layers {
        let _ = writeln!(s, "@group(0) @binding({binding}) var<storage, read_write> g{k}: array<f32>;");
        binding += 1;
    }
    if dx {
        let _ = writeln!(s, "@group(0) @binding({binding}) var<storage, read_write> dx: array<f32>;");
    }
    let _ = writeln!(s, "@compute @workgroup_size(WG)");
    let _ = writeln!(s, "fn main(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>, @builtin(local_invocation_index) lid: u32) {{");
    let _ = writeln!(s, "    let b = linear_index(wid, nwg, lid, WG);");
    let _ = writeln!(s, "    if b >= p.n {{ return; }}");
    let out = layout.layers[last].outputs;
    let _ = writeln!(s, "    {{");
    let _ = writeln!(s, "        let yb = b * {out}u;");
    let _ = writeln!(s, "        for (var o = 0u; o < {out}u; o++) {{");
    let g = match act_factor(layout.output, &format!("y{last}[yb + o]")) {
        Some(f) => format!("d_out[yb + o] * ({f})"),
        None => "d_out[yb + o] * 1.0".to_string(),
    };
    let _ = writeln!(s, "            g{last}[yb + o] = {g};");
    let _ = writeln!(s, "        }}");
    let _ = writeln!(s, "    }}");
    for k in (0..layers).rev() {
        if k == 0 && !dx {
            break;
        }
        let l = layout.layers[k];
        let off = layout.offset(k);
        let _ = writeln!(s, "    {{");
        let _ = writeln!(s, "        let gb = b * {}u;", l.outputs);
        for o in 0..l.outputs {
            let _ = writeln!(s, "        let h{o} = g{k}[gb + {o}u];");
        }
        let _ = writeln!(s, "        let xb = b * {}u;", l.inputs);
        let _ = writeln!(s, "        for (var i = 0u; i < {}u; i++) {{", l.inputs);
        let _ = writeln!(s, "            var acc = 0.0;");
        for o in 0..l.outputs {
            let _ = writeln!(s, "            acc = fma(w[{}u + i], h{o}, acc);", off + o * l.inputs);
        }
        if k > 0 {
            if let Some(f) = act_factor(layout.hidden, &format!("y{}[xb + i]", k - 1)) {
                let _ = writeln!(s, "            acc *= {f};");
            }
            let _ = writeln!(s, "            g{}[xb + i] = acc;", k - 1);
        } else {
            let _ = writeln!(s, "            dx[xb + i] = acc;");
        }
        let _ = writeln!(s, "        }}");
        let _ = writeln!(s, "    }}");
    }
    let _ = writeln!(s, "}}");
    s
}

/// The generated kernels of one network.
pub struct FusedMlp {
    pub layout: MlpLayout,
    kernel: Kernel,
    /// The backward without and with ∂L/∂x, where the adapter binds
    /// enough storage buffers (3 + 2 · layers).
    backward: Option<[Kernel; 2]>,
}

impl FusedMlp {
    pub fn new(gpu: &Gpu, layout: &MlpLayout) -> Result<FusedMlp, GpuError> {
        if !mlp_fusable(layout) {
            return Err(GpuError::InvalidInput(format!(
                "fused mlp: at most {MAX_LAYERS} layers of at most {MAX_WIDTH} values"
            )));
        }
        Ok(FusedMlp {
            layout: layout.clone(),
            kernel: Kernel::new(gpu, "mlp_fused_forward", &forward_source(layout), "main", WG)?,
            backward: if (3 + 2 * layout.layers.len()) as u32 <= gpu.limits.max_storage_buffers_per_shader_stage {
                Some([
                    Kernel::new(gpu, "mlp_fused_backward", &backward_source(layout, false), "main", WG)?,
                    Kernel::new(gpu, "mlp_fused_backward_dx", &backward_source(layout, true), "main", WG)?,
                ])
            } else {
                None
            },
        })
    }

    /// `Mlp::forward` over `n` samples of `x` into `bufs` (every layer's
    /// output; the network's is `bufs.output()`).
    #[allow(clippy::too_many_arguments)]
    pub fn record_forward(
        &self,
        gpu: &Gpu,
        enc: &mut wgpu::CommandEncoder,
        params: &wgpu::Buffer,
        x: &wgpu::Buffer,
        n: usize,
        bufs: &MlpBuffers,
    ) -> Result<(), GpuError> {
        if n > bufs.capacity || bufs.outs.len() != self.layout.layers.len() {
            return Err(GpuError::InvalidInput(format!(
                "fused mlp: buffers for {} samples and {} layers, got {n} samples",
                bufs.capacity,
                bufs.outs.len()
            )));
        }
        let mut bind: Vec<&wgpu::Buffer> = vec![params, x];
        bind.extend(bufs.outs.iter());
        self.kernel.record(gpu, enc, &Count { n: count(n)? }, &bind, n as u64)
    }

    /// Whether the fused backward runs on this adapter (else
    /// [`FusedMlp::record_backward`] runs the layer kernels).
    pub fn has_backward(&self) -> bool {
        self.backward.is_some()
    }

    /// `Mlp::backward` (as `MlpKernels::record_backward`): the fused
    /// backward to every layer's gradient and, if given, `dx`, then each
    /// layer's weight gradient by `mlp`'s chunked reduction into
    /// `dparams`. Needs the forward's activations in `bufs`.
    #[allow(clippy::too_many_arguments)]
    pub fn record_backward(
        &self,
        gpu: &Gpu,
        enc: &mut wgpu::CommandEncoder,
        mlp: &MlpKernels,
        params: &wgpu::Buffer,
        x: &wgpu::Buffer,
        n: usize,
        bufs: &mut MlpBuffers,
        d_out: &wgpu::Buffer,
        dx: Option<&wgpu::Buffer>,
        dparams: &wgpu::Buffer,
    ) -> Result<(), GpuError> {
        let Some(kernels) = &self.backward else {
            return mlp.record_backward(gpu, enc, &self.layout, params, x, n, bufs, d_out, dx, dparams);
        };
        if n > bufs.capacity || bufs.gs.len() != self.layout.layers.len() || bufs.outs.len() != self.layout.layers.len()
        {
            return Err(GpuError::InvalidInput(format!(
                "fused mlp backward: buffers for {} samples (backward scratch: {}), got {n}",
                bufs.capacity,
                !bufs.gs.is_empty()
            )));
        }
        if n == 0 {
            return Ok(());
        }
        let mut bind: Vec<&wgpu::Buffer> = vec![params, d_out];
        bind.extend(bufs.outs.iter().zip(backward_reads(&self.layout)).filter(|(_, r)| *r).map(|(b, _)| b));
        bind.extend(bufs.gs.iter());
        let kernel = match dx {
            Some(dx) => {
                bind.push(dx);
                &kernels[1]
            }
            None => &kernels[0],
        };
        kernel.record(gpu, enc, &Count { n: count(n)? }, &bind, n as u64)?;
        mlp.ensure_partial(gpu, &self.layout, n, bufs);
        for (k, l) in self.layout.layers.iter().enumerate().rev() {
            let input = if k == 0 { x } else { &bufs.outs[k - 1] };
            mlp.record_param_grad(gpu, enc, *l, self.layout.offset(k), &bufs.gs[k], input, n, bufs, dparams)?;
        }
        Ok(())
    }
}

/// One network on the device: its shape and, where the shape allows
/// ([`mlp_fusable`]), its generated kernels; the layer kernels otherwise.
pub struct Network {
    pub layout: MlpLayout,
    fused: Option<FusedMlp>,
}

impl Network {
    pub fn new(gpu: &Gpu, layout: &MlpLayout) -> Result<Network, GpuError> {
        let fused = if mlp_fusable(layout) { Some(FusedMlp::new(gpu, layout)?) } else { None };
        Ok(Network { layout: layout.clone(), fused })
    }

    /// `Mlp::forward` over `n` samples of `x` into `bufs`.
    #[allow(clippy::too_many_arguments)]
    pub fn record_forward(
        &self,
        gpu: &Gpu,
        enc: &mut wgpu::CommandEncoder,
        mlp: &MlpKernels,
        params: &wgpu::Buffer,
        x: &wgpu::Buffer,
        n: usize,
        bufs: &MlpBuffers,
    ) -> Result<(), GpuError> {
        match &self.fused {
            Some(f) => f.record_forward(gpu, enc, params, x, n, bufs),
            None => mlp.record_forward(gpu, enc, &self.layout, params, x, n, bufs),
        }
    }

    /// `Mlp::backward` (see [`FusedMlp::record_backward`]).
    #[allow(clippy::too_many_arguments)]
    pub fn record_backward(
        &self,
        gpu: &Gpu,
        enc: &mut wgpu::CommandEncoder,
        mlp: &MlpKernels,
        params: &wgpu::Buffer,
        x: &wgpu::Buffer,
        n: usize,
        bufs: &mut MlpBuffers,
        d_out: &wgpu::Buffer,
        dx: Option<&wgpu::Buffer>,
        dparams: &wgpu::Buffer,
    ) -> Result<(), GpuError> {
        match &self.fused {
            Some(f) => f.record_backward(gpu, enc, mlp, params, x, n, bufs, d_out, dx, dparams),
            None => mlp.record_backward(gpu, enc, &self.layout, params, x, n, bufs, d_out, dx, dparams),
        }
    }
}
