//! The WGSL sources (`src/shaders/*.wgsl`, one kernel or shared piece each)
//! and the composer that builds a kernel's code from them.
//!
//! A source names the pieces it uses in lines `#import NAME` (NAME a file
//! of `src/shaders/` without `.wgsl`); [`compose`] puts each piece in once,
//! before the first source that imports it (pieces import pieces), and
//! drops the directives. WGSL declarations may come in any order, so only
//! the set matters; a line `#import` left in the code would not compile,
//! so no source can skip the composer. A template marks where generated
//! code goes with a line `//@NAME`; [`compose_with`] fills each, and a
//! placeholder left unfilled, filled twice or absent is an error. The
//! prelude (`prelude.wgsl`) is [`crate::Kernel::new`]'s, for every kernel.

use crate::GpuError;

/// Every source, by name.
const SOURCES: &[(&str, &str)] = &[
    ("activation_backward", include_str!("shaders/activation_backward.wgsl")),
    ("adam", include_str!("shaders/adam.wgsl")),
    ("cell_max", include_str!("shaders/cell_max.wgsl")),
    ("composite", include_str!("shaders/composite.wgsl")),
    ("distortion", include_str!("shaders/distortion.wgsl")),
    ("encode_level", include_str!("shaders/encode_level.wgsl")),
    ("encoding_forward", include_str!("shaders/encoding_forward.wgsl")),
    ("encoding_mlp_forward", include_str!("shaders/encoding_mlp_forward.wgsl")),
    ("encoding_pairs", include_str!("shaders/encoding_pairs.wgsl")),
    ("encoding_reduce", include_str!("shaders/encoding_reduce.wgsl")),
    ("encoding_scatter", include_str!("shaders/encoding_scatter.wgsl")),
    ("field_color_input", include_str!("shaders/field_color_input.wgsl")),
    ("field_common", include_str!("shaders/field_common.wgsl")),
    ("field_raw_backward", include_str!("shaders/field_raw_backward.wgsl")),
    ("fill", FILL),
    ("grid", include_str!("shaders/grid.wgsl")),
    ("linear_backward_dw", include_str!("shaders/linear_backward_dw.wgsl")),
    ("linear_backward_dx", include_str!("shaders/linear_backward_dx.wgsl")),
    ("linear_forward", include_str!("shaders/linear_forward.wgsl")),
    ("loss", include_str!("shaders/loss.wgsl")),
    ("march_forward", include_str!("shaders/march_forward.wgsl")),
    ("prelude", PRELUDE),
    ("proposal_backward", include_str!("shaders/proposal_backward.wgsl")),
    ("proposal_weights", include_str!("shaders/proposal_weights.wgsl")),
    ("radix_histogram", include_str!("shaders/radix_histogram.wgsl")),
    ("radix_scatter", include_str!("shaders/radix_scatter.wgsl")),
    ("reduce_partials", include_str!("shaders/reduce_partials.wgsl")),
    ("render_backward", include_str!("shaders/render_backward.wgsl")),
    ("render_forward", include_str!("shaders/render_forward.wgsl")),
    ("render_samples", include_str!("shaders/render_samples.wgsl")),
    ("scan", include_str!("shaders/scan.wgsl")),
    ("segment_bounds", include_str!("shaders/segment_bounds.wgsl")),
    ("sphere", include_str!("shaders/sphere.wgsl")),
];

/// WGSL [`crate::Kernel::new`] puts before every kernel: the linear
/// invocation index over a 2-D grid of workgroups (one dimension holds at
/// most 65535 of them).
pub const PRELUDE: &str = include_str!("shaders/prelude.wgsl");

/// The plumbing test's kernel (`crate::FILL_WGSL`).
pub const FILL: &str = include_str!("shaders/fill.wgsl");

const IMPORT: &str = "#import ";
const PLACEHOLDER: &str = "//@";

/// The source named `name`, as written.
pub fn source(name: &str) -> Option<&'static str> {
    SOURCES.iter().find(|(n, _)| *n == name).map(|(_, s)| *s)
}

/// The code of kernel `name`: its source after the pieces it imports.
pub fn compose(name: &'static str) -> Result<String, GpuError> {
    let mut out = String::new();
    let mut done = Vec::new();
    add(name, name, &mut done, &mut out)?;
    Ok(out)
}

/// [`compose`] with the template's placeholders filled: `fills` gives the
/// code of each `//@NAME` line, every one exactly once.
pub fn compose_with(name: &'static str, fills: &[(&str, &str)]) -> Result<String, GpuError> {
    let code = compose(name)?;
    let bad = |message: String| GpuError::Shader { name, message };
    let mut out = String::with_capacity(code.len() + fills.iter().map(|(_, f)| f.len()).sum::<usize>());
    let mut used = vec![false; fills.len()];
    for line in code.lines() {
        let Some(key) = line.trim().strip_prefix(PLACEHOLDER) else {
            out.push_str(line);
            out.push('\n');
            continue;
        };
        let i =
            fills.iter().position(|(k, _)| *k == key).ok_or_else(|| bad(format!("placeholder //@{key} not filled")))?;
        if std::mem::replace(&mut used[i], true) {
            return Err(bad(format!("placeholder //@{key} appears twice")));
        }
        out.push_str(fills[i].1);
        if !fills[i].1.ends_with('\n') {
            out.push('\n');
        }
    }
    if let Some(i) = used.iter().position(|u| !u) {
        return Err(bad(format!("no placeholder //@{} to fill", fills[i].0)));
    }
    Ok(out)
}

/// Appends `name`'s imports (each once, depth first), then `name` itself.
fn add(kernel: &'static str, name: &str, done: &mut Vec<String>, out: &mut String) -> Result<(), GpuError> {
    done.push(name.to_string());
    let src = source(name).ok_or_else(|| GpuError::Shader {
        name: kernel,
        message: format!("imports {name:?}, which is no shader source"),
    })?;
    for import in src.lines().filter_map(|l| l.trim().strip_prefix(IMPORT)) {
        let import = import.trim();
        if !done.iter().any(|d| d == import) {
            add(kernel, import, done, out)?;
        }
    }
    for line in src.lines().filter(|l| !l.trim().starts_with(IMPORT)) {
        out.push_str(line);
        out.push('\n');
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_source_composes_and_no_directive_is_left() {
        for (name, _) in SOURCES {
            let code = compose(name).unwrap();
            assert!(!code.lines().any(|l| l.trim().starts_with(IMPORT)), "{name}");
        }
    }

    #[test]
    fn a_piece_comes_once_before_what_imports_it() {
        // march_forward imports encode_level, which imports grid, and grid
        // directly as well.
        let code = compose("march_forward").unwrap();
        let at = |piece: &str| {
            let first = source(piece).unwrap().lines().find(|l| !l.trim().is_empty() && !l.starts_with(IMPORT));
            let first = first.unwrap();
            assert_eq!(code.matches(first).count(), 1, "{piece}");
            code.find(first).unwrap()
        };
        assert!(at("grid") < at("encode_level"));
        assert!(at("encode_level") < at("march_forward"));
        assert!(at("sphere") < at("march_forward"));
    }

    #[test]
    fn placeholders_are_filled_exactly_once() {
        let fills = [("features", "const FEATURES: u32 = 2u;"), ("outputs", ""), ("encode", ""), ("layers", "")];
        let code = compose_with("encoding_mlp_forward", &fills).unwrap();
        assert!(code.contains("const FEATURES: u32 = 2u;\n"));
        assert!(!code.lines().any(|l| l.trim().starts_with(PLACEHOLDER)));
        let err = compose_with("encoding_mlp_forward", &fills[..3]).unwrap_err().to_string();
        assert!(err.contains("//@layers not filled"), "{err}");
        let extra = [fills.as_slice(), &[("colour", "")]].concat();
        let err = compose_with("encoding_mlp_forward", &extra).unwrap_err().to_string();
        assert!(err.contains("no placeholder //@colour"), "{err}");
    }

    #[test]
    fn an_unknown_import_names_itself_and_the_kernel() {
        let mut out = String::new();
        let err = add("k", "no_such_piece", &mut Vec::new(), &mut out).unwrap_err().to_string();
        assert!(err.contains("shader k") && err.contains("\"no_such_piece\""), "{err}");
    }
}
