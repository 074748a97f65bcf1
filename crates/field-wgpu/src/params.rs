//! Every kernel's uniform parameters as a `#[repr(C)]` struct that mirrors
//! its WGSL `struct Params` field by field ([`kernel_params!`](crate::kernel_params)), so a
//! dispatch names what it passes and the test below checks each struct
//! against the composed WGSL: same names, same order, same types.

use crate::GpuError;

/// A kernel's uniform parameters: plain 32-bit fields, in the order of the
/// WGSL `struct Params` they mirror.
pub trait KernelParams: bytemuck::Pod {
    /// `(name, WGSL type)` of each field, in order.
    const FIELDS: &'static [(&'static str, &'static str)];
}

/// What a parameter struct's fields may be: 4 bytes, every bit pattern a
/// value, so a `repr(C)` struct of them has no padding and is `Pod`.
/// Sealed: only `u32` and `f32`.
pub trait Word: sealed::Sealed {}
impl Word for u32 {}
impl Word for f32 {}

mod sealed {
    pub trait Sealed {}
    impl Sealed for u32 {}
    impl Sealed for f32 {}
}

/// Declares a parameter struct: `#[repr(C)]`, `Pod`, and its
/// [`KernelParams::FIELDS`]. Every field must be a [`Word`] (`u32` or
/// `f32`); any other type does not compile:
///
/// ```compile_fail
/// newton_field_wgpu::kernel_params! { struct Bad { n: u32, flag: bool } }
/// ```
///
/// ```
/// newton_field_wgpu::kernel_params! { struct Good { n: u32, scale: f32 } }
/// ```
#[macro_export]
macro_rules! kernel_params {
    ($(#[$meta:meta])* $vis:vis struct $name:ident { $($field:ident: $ty:ident),* $(,)? }) => {
        $(#[$meta])*
        #[repr(C)]
        #[derive(Clone, Copy, Debug, PartialEq)]
        $vis struct $name {
            $(pub $field: $ty),*
        }
        // Every field a Word, checked at compile time...
        const _: () = {
            const fn word<T: $crate::Word>() {}
            $(word::<$ty>();)*
        };
        // SAFETY: ...so every field is a u32 or an f32 (4 bytes, any bit
        // pattern valid), and `repr(C)` of such fields has no padding.
        unsafe impl $crate::bytemuck::Zeroable for $name {}
        unsafe impl $crate::bytemuck::Pod for $name {}
        impl $crate::KernelParams for $name {
            const FIELDS: &'static [(&'static str, &'static str)] = &[$((stringify!($field), stringify!($ty))),*];
        }
    };
}

/// A `usize` count as the `u32` a kernel takes, or an error naming it.
pub fn count(v: usize) -> Result<u32, GpuError> {
    u32::try_from(v).map_err(|_| GpuError::InvalidInput(format!("{v} does not fit in 32 bits")))
}

kernel_params! {
    /// One count: `cell_max`, `scan`, `segment_bounds`, the fused MLPs and
    /// the encoding fused into the density network.
    pub struct Count { n: u32 }
}

kernel_params! {
    /// `adam.wgsl` (both entries).
    pub struct Adam { count: u32, features: u32, beta1: f32, beta2: f32, eps: f32, lr: f32 }
}

kernel_params! {
    /// `encoding_forward.wgsl` and `encoding_scatter.wgsl`.
    pub struct EncodingBatch { n: u32, levels: u32, features: u32 }
}

kernel_params! {
    /// `encoding_pairs.wgsl`.
    pub struct EncodingPairs { n: u32, level: u32 }
}

kernel_params! {
    /// `radix_histogram.wgsl` and `radix_scatter.wgsl`.
    pub struct Radix { n: u32, shift: u32, blocks: u32 }
}

kernel_params! {
    /// `encoding_reduce.wgsl`.
    pub struct EncodingReduce { rows: u32, features: u32, offset: u32, level: u32, stride: u32 }
}

kernel_params! {
    /// `field_color_input.wgsl`.
    pub struct ColorInput { n: u32, samples: u32, geo: u32, ray_offset: u32, masked: u32 }
}

kernel_params! {
    /// `field_raw_backward.wgsl`.
    pub struct RawBackward { n: u32, geo: u32 }
}

kernel_params! {
    /// `fill.wgsl`, the plumbing test's kernel.
    pub struct Fill { n: u32, scale: f32 }
}

kernel_params! {
    /// `linear_forward.wgsl`.
    pub struct LinearForward { n: u32, inputs: u32, outputs: u32, act: u32, offset: u32 }
}

kernel_params! {
    /// `linear_backward_dx.wgsl`.
    pub struct LinearBackwardDx { n: u32, inputs: u32, outputs: u32, offset: u32, act: u32 }
}

kernel_params! {
    /// `linear_backward_dw.wgsl`.
    pub struct LinearBackwardDw { n: u32, inputs: u32, outputs: u32, chunk: u32, chunks: u32 }
}

kernel_params! {
    /// `reduce_partials.wgsl`.
    pub struct ReducePartials { count: u32, chunks: u32, offset: u32 }
}

kernel_params! {
    /// `activation_backward.wgsl`.
    pub struct ActivationBackward { n: u32, act: u32 }
}

kernel_params! {
    /// `loss.wgsl`.
    pub struct Loss { rays: u32, rgb_scale: f32, depth_scale: f32 }
}

kernel_params! {
    /// `distortion.wgsl`.
    pub struct Distortion { rays: u32, samples: u32, scale: f32 }
}

kernel_params! {
    /// `march_forward.wgsl`.
    pub struct March { rays: u32, samples: u32, first_ray: u32, masked: u32, per_sample: u32, bg_r: f32, bg_g: f32, bg_b: f32 }
}

kernel_params! {
    /// `proposal_weights.wgsl`.
    pub struct ProposalWeights { rays: u32, samples: u32, masked: u32 }
}

kernel_params! {
    /// `proposal_backward.wgsl`.
    pub struct ProposalBackward { rays: u32, samples: u32, prop: u32, scale: f32 }
}

kernel_params! {
    /// `render_forward.wgsl`.
    pub struct RenderForward { rays: u32, samples: u32, bg_r: f32, bg_g: f32, bg_b: f32 }
}

kernel_params! {
    /// `render_backward.wgsl`.
    pub struct RenderBackward { rays: u32, samples: u32, bg_r: f32, bg_g: f32, bg_b: f32, has_dw: u32 }
}

kernel_params! {
    /// `render_samples.wgsl`.
    pub struct RenderSamples { rays: u32, samples: u32, first_ray: u32, masked: u32, per_sample: u32 }
}

/// `(name, type)` of the fields of the `struct Params` in `code`.
#[cfg(test)]
fn wgsl_params(code: &str) -> Option<Vec<(String, String)>> {
    let body = code.split("struct Params {").nth(1)?.split('}').next()?;
    let fields = body
        .lines()
        .flat_map(|l| l.split("//").next().unwrap_or("").split(','))
        .filter_map(|f| f.split_once(':'))
        .map(|(name, ty)| (name.trim().to_string(), ty.trim().to_string()))
        .collect();
    Some(fields)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::shaders::compose;

    fn fields<P: KernelParams>() -> Vec<(String, String)> {
        P::FIELDS.iter().map(|(n, t)| (n.to_string(), t.to_string())).collect()
    }

    #[test]
    fn every_struct_mirrors_its_kernels_wgsl() {
        let kernels: &[(&str, Vec<(String, String)>)] = &[
            ("activation_backward", fields::<ActivationBackward>()),
            ("adam", fields::<Adam>()),
            ("cell_max", fields::<Count>()),
            ("distortion", fields::<Distortion>()),
            ("encoding_forward", fields::<EncodingBatch>()),
            ("encoding_mlp_forward", fields::<Count>()),
            ("encoding_pairs", fields::<EncodingPairs>()),
            ("encoding_reduce", fields::<EncodingReduce>()),
            ("encoding_scatter", fields::<EncodingBatch>()),
            ("field_color_input", fields::<ColorInput>()),
            ("field_raw_backward", fields::<RawBackward>()),
            ("fill", fields::<Fill>()),
            ("linear_backward_dw", fields::<LinearBackwardDw>()),
            ("linear_backward_dx", fields::<LinearBackwardDx>()),
            ("linear_forward", fields::<LinearForward>()),
            ("loss", fields::<Loss>()),
            ("march_forward", fields::<March>()),
            ("proposal_backward", fields::<ProposalBackward>()),
            ("proposal_weights", fields::<ProposalWeights>()),
            ("radix_histogram", fields::<Radix>()),
            ("radix_scatter", fields::<Radix>()),
            ("reduce_partials", fields::<ReducePartials>()),
            ("render_backward", fields::<RenderBackward>()),
            ("render_forward", fields::<RenderForward>()),
            ("render_samples", fields::<RenderSamples>()),
            ("scan", fields::<Count>()),
            ("segment_bounds", fields::<Count>()),
        ];
        for (kernel, want) in kernels {
            let code = compose(kernel).unwrap();
            assert_eq!(wgsl_params(&code).as_ref(), Some(want), "{kernel}");
        }
        // The fused MLPs' generated code.
        let layout = newton_field::reference::MlpLayout::new(4, 8, 1, 2, newton_field::reference::Activation::None);
        for code in [crate::fused::forward_source(&layout), crate::fused::backward_source(&layout, true)] {
            assert_eq!(wgsl_params(&code), Some(fields::<Count>()));
        }
    }

    #[test]
    fn a_count_past_32_bits_is_an_error() {
        assert_eq!(count(7).unwrap(), 7);
        assert!(count(1 << 32).unwrap_err().to_string().contains("does not fit in 32 bits"));
    }
}
