//! The multiresolution hash encoding on the GPU: forward
//! (`encoding_forward.wgsl`, one invocation per sample and level) and the
//! backward into the table gradient, deterministic without float atomics
//! by default, or fast with them ([`Encoding::deterministic`]).
//!
//! Deterministic backward, per level: every sample's 8 corners become
//! (row, pair) pairs, pair `8s + k` (`encoding_pairs.wgsl`); a stable LSD
//! radix sort by row, 4 bits per pass over only the bits the level's rows
//! need (`radix_histogram`, `scan`, `radix_scatter`), leaves each row's
//! pairs in (sample, corner) order; `segment_bounds` finds each row's run and
//! `encoding_reduce` sums it in that order. That is exactly the order in
//! which `GridLayout::backward_level_batch` adds the contributions, so the
//! two differ only where one compiler fuses a multiply-add the other does
//! not. Integer atomics appear only in the histogram counts, which are
//! exact. We chose the sort over per-sample partial buffers because it
//! keeps the CPU's summation order and needs memory linear in the samples,
//! not in samples × rows. Its costs: 2-7 sort passes per level, and a row
//! that many samples hit (coarse levels) is summed serially by one
//! invocation.
//!
//! Fast backward (`deterministic = false`, for live mode):
//! `encoding_scatter.wgsl`, one invocation per sample and level, adds each
//! corner's contribution to the table gradient directly, with a
//! compare-exchange loop on the f32's bits (WGSL has no float atomics); no
//! sort, one dispatch for all levels. The adds happen in the schedule's
//! order, so the sums vary in their last bits from run to run (and from
//! the CPU's by as little: `tests/wgpu_encoding.rs`), and a row many
//! samples hit (the coarse levels) makes those samples' adds contend.
//!
//! The touched rows are one `u32` flag per table row (1 = received
//! gradient), the GPU form of `encoding::Touched`.

use newton_field::GridLayout;

use crate::context::{Gpu, Kernel, WG};
use crate::params::{count, Count, EncodingBatch, EncodingPairs, EncodingReduce, Radix};
use crate::shaders::compose;
use crate::GpuError;

/// Keys per radix block (the sort kernels' workgroup size).
const RADIX_BLOCK: u64 = 256;

/// A grid layout and its level table on the device.
pub struct GpuGrid {
    pub layout: GridLayout,
    /// `(resolution, dense, offset, rows)` per level.
    pub levels: wgpu::Buffer,
}

impl GpuGrid {
    pub fn new(gpu: &Gpu, layout: &GridLayout) -> Result<GpuGrid, GpuError> {
        let mut words = Vec::with_capacity(4 * layout.levels.len());
        for l in &layout.levels {
            let fit = |v: usize| {
                u32::try_from(v).map_err(|_| GpuError::InvalidInput(format!("grid offset {v} exceeds 32 bits")))
            };
            words.extend([l.resolution, l.dense as u32, fit(l.offset)?, fit(l.rows)?]);
        }
        // Row indices times F must stay within u32 in the shaders.
        if (layout.total_rows as u64) * (layout.config.features as u64) >= 1 << 32 {
            return Err(GpuError::InvalidInput("grid: rows × features exceeds 32 bits".into()));
        }
        Ok(GpuGrid { layout: layout.clone(), levels: gpu.upload_u32("grid levels", &words) })
    }

    pub fn output_dim(&self) -> usize {
        self.layout.output_dim()
    }
}

/// Scratch of the backward's sort, sized for a number of samples and the
/// largest level; grown on demand.
pub struct SortScratch {
    pairs: usize,
    rows: usize,
    keys: [wgpu::Buffer; 2],
    vals: [wgpu::Buffer; 2],
    weights: wgpu::Buffer,
    hist: wgpu::Buffer,
    start: wgpu::Buffer,
    end: wgpu::Buffer,
}

impl SortScratch {
    pub fn new(gpu: &Gpu, samples: usize, max_rows: usize) -> SortScratch {
        let pairs = 8 * samples.max(1);
        let blocks = (pairs as u64).div_ceil(RADIX_BLOCK) as usize;
        SortScratch {
            pairs,
            rows: max_rows.max(1),
            keys: [gpu.zeros("sort keys a", pairs), gpu.zeros("sort keys b", pairs)],
            vals: [gpu.zeros("sort vals a", pairs), gpu.zeros("sort vals b", pairs)],
            weights: gpu.zeros("pair weights", pairs),
            hist: gpu.zeros("radix histogram", 16 * blocks),
            start: gpu.zeros("run start", max_rows),
            end: gpu.zeros("run end", max_rows),
        }
    }

    fn ensure(&mut self, gpu: &Gpu, samples: usize, max_rows: usize) {
        if 8 * samples > self.pairs || max_rows > self.rows {
            *self = SortScratch::new(gpu, samples.max(self.pairs / 8), max_rows.max(self.rows));
        }
    }
}

/// The encoding kernels.
pub struct Encoding {
    forward: Kernel,
    pairs: Kernel,
    histogram: Kernel,
    scan: Kernel,
    scatter: Kernel,
    bounds: Kernel,
    reduce: Kernel,
    scatter_atomic: Kernel,
    /// Whether the backward sums each row's contributions in the CPU's
    /// order (the default: the same bits every run) or adds them with
    /// atomics (faster; the sums vary in their last bits from run to run).
    pub deterministic: bool,
}

impl Encoding {
    pub fn new(gpu: &Gpu) -> Result<Encoding, GpuError> {
        Ok(Encoding {
            forward: Kernel::new(gpu, "encoding_forward", &compose("encoding_forward")?, "main", WG)?,
            pairs: Kernel::new(gpu, "encoding_pairs", &compose("encoding_pairs")?, "main", WG)?,
            histogram: Kernel::new(gpu, "radix_histogram", &compose("radix_histogram")?, "main", RADIX_BLOCK as u32)?,
            scan: Kernel::new(gpu, "scan", &compose("scan")?, "main", 256)?,
            scatter: Kernel::new(gpu, "radix_scatter", &compose("radix_scatter")?, "main", RADIX_BLOCK as u32)?,
            bounds: Kernel::new(gpu, "segment_bounds", &compose("segment_bounds")?, "main", WG)?,
            reduce: Kernel::new(gpu, "encoding_reduce", &compose("encoding_reduce")?, "main", WG)?,
            scatter_atomic: Kernel::new(gpu, "encoding_scatter", &compose("encoding_scatter")?, "main", WG)?,
            deterministic: true,
        })
    }

    /// Records the encoding of `n` samples (`coords`, 3 per sample) into
    /// `out` (`L · F` per sample, level-major).
    #[allow(clippy::too_many_arguments)]
    pub fn record_forward(
        &self,
        gpu: &Gpu,
        enc: &mut wgpu::CommandEncoder,
        grid: &GpuGrid,
        table: &wgpu::Buffer,
        coords: &wgpu::Buffer,
        out: &wgpu::Buffer,
        n: usize,
    ) -> Result<(), GpuError> {
        let c = &grid.layout.config;
        let p = EncodingBatch { n: count(n)?, levels: count(c.levels)?, features: count(c.features)? };
        self.forward.record(gpu, enc, &p, &[&grid.levels, coords, table, out], (n * c.levels) as u64)
    }

    /// Records the backward of [`Encoding::record_forward`]: adds
    /// `∂L/∂table` to `grad` (zero where no sample reached) from `d_enc`
    /// (`L · F` per sample), and sets `touched[row] = 1` for every row a
    /// sample's corner maps to (with any weight, as the CPU). Sorted, or
    /// with atomics (then `scratch` is not used), as
    /// [`Encoding::deterministic`] says.
    #[allow(clippy::too_many_arguments)]
    pub fn record_backward(
        &self,
        gpu: &Gpu,
        enc: &mut wgpu::CommandEncoder,
        grid: &GpuGrid,
        coords: &wgpu::Buffer,
        d_enc: &wgpu::Buffer,
        n: usize,
        grad: &wgpu::Buffer,
        touched: &wgpu::Buffer,
        scratch: &mut SortScratch,
    ) -> Result<(), GpuError> {
        if n == 0 {
            return Ok(());
        }
        let layout = &grid.layout;
        if !self.deterministic {
            let c = &layout.config;
            let p = EncodingBatch { n: count(n)?, levels: count(c.levels)?, features: count(c.features)? };
            return self.scatter_atomic.record(
                gpu,
                enc,
                &p,
                &[&grid.levels, coords, d_enc, grad, touched],
                (n * c.levels) as u64,
            );
        }
        let max_rows = layout.levels.iter().map(|l| l.rows).max().unwrap_or(1);
        scratch.ensure(gpu, n, max_rows);
        let s = &*scratch;
        let pairs = 8 * n;
        let blocks = (pairs as u64).div_ceil(RADIX_BLOCK);
        let f = layout.config.features;
        for (l, level) in layout.levels.iter().enumerate() {
            self.pairs.record(
                gpu,
                enc,
                &EncodingPairs { n: count(n)?, level: count(l)? },
                &[&grid.levels, coords, &s.keys[0], &s.vals[0], &s.weights],
                n as u64,
            )?;
            // Only the bits that row indices of this level use.
            let bits = usize::BITS - (level.rows.max(2) - 1).leading_zeros();
            let passes = bits.div_ceil(4) as usize;
            for pass in 0..passes {
                let (src, dst) = (pass % 2, 1 - pass % 2);
                let p = Radix { n: count(pairs)?, shift: 4 * pass as u32, blocks: blocks as u32 };
                self.histogram.record_groups(gpu, enc, &p, &[&s.keys[src], &s.hist], blocks)?;
                self.scan.record_groups(gpu, enc, &Count { n: count(16 * blocks as usize)? }, &[&s.hist], 1)?;
                self.scatter.record_groups(
                    gpu,
                    enc,
                    &p,
                    &[&s.keys[src], &s.vals[src], &s.hist, &s.keys[dst], &s.vals[dst]],
                    blocks,
                )?;
            }
            let out = passes % 2;
            enc.clear_buffer(&s.start, 0, Some(4 * level.rows as u64));
            enc.clear_buffer(&s.end, 0, Some(4 * level.rows as u64));
            self.bounds.record(
                gpu,
                enc,
                &Count { n: count(pairs)? },
                &[&s.keys[out], &s.start, &s.end],
                pairs as u64,
            )?;
            let p = EncodingReduce {
                rows: count(level.rows)?,
                features: count(f)?,
                offset: count(level.offset)?,
                level: count(l)?,
                stride: count(layout.output_dim())?,
            };
            self.reduce.record(
                gpu,
                enc,
                &p,
                &[&s.start, &s.end, &s.vals[out], &s.weights, d_enc, grad, touched],
                level.rows as u64,
            )?;
        }
        Ok(())
    }
}
