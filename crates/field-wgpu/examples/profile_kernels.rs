//! Times the kernels of a training iteration one by one on the device, the
//! encoding backward's deterministic and fast paths, and rendering's
//! encoding + density forward unfused and fused (the small profile's
//! shapes; one warm-up, which on lavapipe includes the shader compilation,
//! then a wait after each repetition):
//! `cargo run --release -p newton-field-wgpu --example profile_kernels [-- SAMPLES]`.

use std::time::Instant;

use newton_field::reference::MlpLayout;
use newton_field::{Field, TrainConfig};
use newton_field_wgpu::kernels::EncodedForward;
use newton_field_wgpu::kernels::{Encoding, GpuGrid, SortScratch};
use newton_field_wgpu::kernels::{MlpBuffers, MlpKernels};
use newton_field_wgpu::{Gpu, GpuError};

type Result<T = ()> = std::result::Result<T, Box<dyn std::error::Error>>;

fn time(
    gpu: &Gpu,
    what: &str,
    reps: usize,
    mut f: impl FnMut(&mut wgpu::CommandEncoder) -> std::result::Result<(), GpuError>,
) -> Result {
    let mut enc = gpu.encoder();
    f(&mut enc)?;
    gpu.submit(enc)?;
    gpu.wait()?;
    let t0 = Instant::now();
    for _ in 0..reps {
        let mut enc = gpu.encoder();
        f(&mut enc)?;
        gpu.submit(enc)?;
        gpu.wait()?;
    }
    eprintln!("{what}: {:.2} ms", t0.elapsed().as_secs_f64() * 1e3 / reps as f64);
    Ok(())
}

fn main() -> Result {
    let gpu = Gpu::new()?;
    eprintln!("{}", gpu.describe());
    let cfg = TrainConfig::small();
    let n = match std::env::args().nth(1) {
        Some(v) => v.parse().map_err(|e| format!("SAMPLES {v}: {e}"))?,
        None => 512 * 48,
    };
    let field: Field<f32> = Field::new(cfg.field.clone(), 1)?;
    let grid = GpuGrid::new(&gpu, &field.grid)?;
    let t0 = Instant::now();
    let mut k = Encoding::new(&gpu)?;
    eprintln!("pipelines of the encoding: {:?}", t0.elapsed());
    let coords: Vec<f32> = (0..3 * n).map(|i| ((i as f64 * 0.618034) % 1.0) as f32).collect();
    let c = gpu.upload_f32("c", &coords);
    let t = gpu.upload_f32("t", &field.table);
    let e = field.grid.output_dim();
    let out = gpu.zeros("out", n * e);
    time(&gpu, "encoding forward", 5, |enc| k.record_forward(&gpu, enc, &grid, &t, &c, &out, n))?;
    let g = gpu.zeros("g", field.table.len());
    let touched = gpu.zeros("touched", field.grid.total_rows);
    let mut scratch = SortScratch::new(&gpu, n, 1);
    time(&gpu, "encoding backward (deterministic: sorted)", 3, |enc| {
        k.record_backward(&gpu, enc, &grid, &c, &out, n, &g, &touched, &mut scratch)
    })?;
    k.deterministic = false;
    time(&gpu, "encoding backward (fast: atomics)", 3, |enc| {
        k.record_backward(&gpu, enc, &grid, &c, &out, n, &g, &touched, &mut scratch)
    })?;
    let mut mk = MlpKernels::new(&gpu)?;
    mk.chunk = 16 * 48;
    let dl: MlpLayout = field.density.layout.clone();
    let cl: MlpLayout = field.color.layout.clone();
    let dp = gpu.upload_f32("dp", &field.density.params);
    let cp = gpu.upload_f32("cp", &field.color.params);
    let mut db = MlpBuffers::new(&gpu, &dl, n);
    let mut cb = MlpBuffers::new(&gpu, &cl, n);
    let cin = gpu.zeros("cin", n * cl.layers[0].inputs);
    time(&gpu, "density forward", 5, |enc| mk.record_forward(&gpu, enc, &dl, &dp, &out, n, &db))?;
    time(&gpu, "colour forward", 5, |enc| mk.record_forward(&gpu, enc, &cl, &cp, &cin, n, &cb))?;
    let t0 = Instant::now();
    let fd = newton_field_wgpu::kernels::FusedMlp::new(&gpu, &dl)?;
    eprintln!("pipeline of the fused density forward: {:?}", t0.elapsed());
    let t0 = Instant::now();
    let fc = newton_field_wgpu::kernels::FusedMlp::new(&gpu, &cl)?;
    eprintln!("pipeline of the fused colour forward: {:?}", t0.elapsed());
    time(&gpu, "fused density forward", 5, |enc| fd.record_forward(&gpu, enc, &dp, &out, n, &db))?;
    time(&gpu, "fused colour forward", 5, |enc| fc.record_forward(&gpu, enc, &cp, &cin, n, &cb))?;
    let t0 = Instant::now();
    let fe = EncodedForward::new(&gpu, &field.grid, &dl)?
        .ok_or("the adapter cannot fuse the encoding into the density network")?;
    eprintln!("pipeline of the fused encoding + density forward: {:?}", t0.elapsed());
    let render_out = MlpBuffers::forward_only(&gpu, &dl, n);
    time(&gpu, "encoding + fused density forward", 5, |enc| {
        k.record_forward(&gpu, enc, &grid, &t, &c, &out, n)?;
        fd.record_forward(&gpu, enc, &dp, &out, n, &render_out)
    })?;
    time(&gpu, "fused encoding + density forward", 5, |enc| fe.record(&gpu, enc, &grid, &t, &dp, &c, n, &render_out))?;
    let dout = gpu.zeros("dout", n * 16);
    let dx = gpu.zeros("dx", n * e);
    let gd = gpu.zeros("gd", field.density.params.len());
    let gc = gpu.zeros("gc", field.color.params.len());
    let dcin = gpu.zeros("dcin", n * cl.layers[0].inputs);
    time(&gpu, "density backward", 3, |enc| {
        mk.record_backward(&gpu, enc, &dl, &dp, &out, n, &mut db, &dout, Some(&dx), &gd)
    })?;
    time(&gpu, "colour backward", 3, |enc| {
        mk.record_backward(&gpu, enc, &cl, &cp, &cin, n, &mut cb, &dout, Some(&dcin), &gc)
    })?;
    time(&gpu, "fused density backward", 3, |enc| {
        fd.record_backward(&gpu, enc, &mk, &dp, &out, n, &mut db, &dout, Some(&dx), &gd)
    })?;
    time(&gpu, "fused colour backward", 3, |enc| {
        fc.record_backward(&gpu, enc, &mk, &cp, &cin, n, &mut cb, &dout, Some(&dcin), &gc)
    })?;
    Ok(())
}
