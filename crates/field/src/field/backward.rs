//! The training pass of a field: a batch cut into chunks, each sampled,
//! encoded (level by level over a group of chunks), rendered, its losses
//! and their backward through both networks taken, then the hash-table
//! gradient scattered level by level, in a fixed order.

use super::*;

/// Chunks of a batch whose workspaces are held at once: the group the
/// field's encoding runs over level by level. The default job's 448 rays
/// are 28 chunks, one group of 7k samples; a 4096-ray batch is 4 groups.
pub(super) const GROUP_CHUNKS: usize = 64;

/// What a chunk contributes to the batch.
pub(super) struct ChunkOut<T> {
    rgb_sq: f64,
    depth_abs: f64,
    dist: f64,
    d_density: Vec<T>,
    d_color: Vec<T>,
    prop: f64,
    d_proposal: Vec<T>,
    /// (occupancy cell, largest sample weight in it).
    cells: Vec<(u16, T)>,
    /// Thread seconds per phase (zeros unless timed).
    seconds: [f64; Phase::ALL.len()],
}

/// A chunk's slices of the batch-wide buffers the table backward reads.
pub(super) struct ChunkBufs<'a, T> {
    d_enc: &'a mut [T],
    coords: &'a mut [[T; 3]],
    p_d_enc: &'a mut [T],
    p_coords: &'a mut [[T; 3]],
}

/// Whether a ray has a depth to supervise (0, NaN or infinite: none).
fn has_depth<T: Real>(d: T) -> bool {
    d.is_finite() && d > T::ZERO
}

/// What each loss term's gradient is scaled by: the losses are means over
/// the batch's rays (colour over channels too, depth over the rays with
/// depth, the proposal loss over rays and field samples), with the
/// configured weights.
struct LossScales<T> {
    rgb: T,
    depth: T,
    distortion: T,
    proposal: T,
    background: [T; 3],
}

impl<T: Real> LossScales<T> {
    fn new(loss: &LossConfig, rays: usize, depth_rays: usize, samples: usize) -> LossScales<T> {
        LossScales {
            rgb: T::from_f64(1.0 / (3.0 * rays as f64)),
            depth: T::from_f64(if depth_rays > 0 { loss.depth_weight / depth_rays as f64 } else { 0.0 }),
            distortion: T::from_f64(loss.distortion_weight / rays as f64),
            proposal: T::from_f64(loss.proposal_weight / (rays * samples) as f64),
            background: loss.background.map(T::from_f64),
        }
    }
}

/// Volume rendering of rays `r0..r1` (a chunk, `n` samples each, networks
/// already run into `ws`), their colour, depth and distortion losses, and
/// the backward of all three into `ws.d_sigma` and `ws.d_rgb`; the losses'
/// unscaled sums (squared colour error, absolute depth error, distortion).
fn render_losses_backward<T: Real>(
    ws: &mut Work<T>,
    rays: &Rays<T>,
    r0: usize,
    r1: usize,
    n: usize,
    scales: &LossScales<T>,
) -> (f64, f64, f64) {
    let s = (r1 - r0) * n;
    ws.weights.resize(s, T::ZERO);
    ws.d_sigma.resize(s, T::ZERO);
    ws.d_rgb.resize(s * 3, T::ZERO);
    ws.d_w.resize(n, T::ZERO);
    let (mut rgb_sq, mut depth_abs, mut dist) = (0.0, 0.0, 0.0);
    let rgb = ws.col.output();
    for j in 0..r1 - r0 {
        let sl = j * n..(j + 1) * n;
        let cl = j * n * 3..(j + 1) * n * 3;
        let out = render_forward(
            &ws.sigma[sl.clone()],
            &rgb[cl.clone()],
            &ws.t_mid[sl.clone()],
            &ws.delta[sl.clone()],
            scales.background,
            &mut ws.weights[sl.clone()],
        );
        let (sq, mut gc) = squared_error(out.rgb, rays.rgb[r0 + j]);
        rgb_sq += sq.to_f64();
        for v in gc.iter_mut() {
            *v *= scales.rgb;
        }
        let target = rays.depth[r0 + j];
        let gd = if has_depth(target) {
            let (a, g) = abs_error(out.depth, target);
            depth_abs += a.to_f64();
            g * scales.depth
        } else {
            T::ZERO
        };
        ws.d_w.fill(T::ZERO);
        let dv = distortion(
            &ws.weights[sl.clone()],
            &ws.s_edges[j * (n + 1)..(j + 1) * (n + 1)],
            scales.distortion,
            &mut ws.d_w,
        );
        dist += dv.to_f64();
        render_backward(
            &ws.sigma[sl.clone()],
            &rgb[cl.clone()],
            &ws.t_mid[sl.clone()],
            &ws.delta[sl.clone()],
            scales.background,
            &ws.weights[sl.clone()],
            RayGrad { rgb: gc, depth: gd },
            Some(&ws.d_w),
            &mut ws.d_sigma[sl],
            &mut ws.d_rgb[cl],
        );
    }
    (rgb_sq, depth_abs, dist)
}

/// Adds the chunk loop's wall time `region` to `times`, shared between the
/// phases by the thread time the chunks spent in each.
fn share_wall_time<T>(times: &mut PhaseTimes, outs: &[ChunkOut<T>], region: f64) {
    let mut thread = [0.0; Phase::ALL.len()];
    for o in outs {
        for (a, &v) in thread.iter_mut().zip(&o.seconds) {
            *a += v;
        }
    }
    let sum: f64 = thread.iter().sum();
    for (a, &v) in times.seconds.iter_mut().zip(&thread) {
        *a += if sum > 0.0 { region * v / sum } else { 0.0 };
    }
}

/// Adds the chunks' network gradients and occupancy statistic into
/// `grads` in chunk order (fixed, so the bits do not depend on the
/// threads); the batch's loss sums (colour, depth, distortion, proposal).
fn reduce_chunks<T: Real>(outs: &[ChunkOut<T>], grads: &mut FieldGrads<T>) -> [f64; 4] {
    let (mut rgb_sq, mut depth_abs, mut dist, mut prop) = (0.0, 0.0, 0.0, 0.0);
    for o in outs {
        rgb_sq += o.rgb_sq;
        depth_abs += o.depth_abs;
        dist += o.dist;
        prop += o.prop;
        for (g, &v) in grads.density.iter_mut().zip(&o.d_density) {
            *g += v;
        }
        for (g, &v) in grads.color.iter_mut().zip(&o.d_color) {
            *g += v;
        }
        for (g, &v) in grads.proposal_mlp.iter_mut().zip(&o.d_proposal) {
            *g += v;
        }
        // max is exact and commutative: any order gives the same bits.
        for &(c, w) in &o.cells {
            let m = &mut grads.cell_max[c as usize];
            *m = m.max(w);
        }
    }
    [rgb_sq, depth_abs, dist, prop]
}

/// The largest weight per occupancy cell over the chunk's first `s`
/// samples (`ws.weights`, `ws.coords`), as a sparse list in first-hit order.
pub(super) fn chunk_cell_max<T: Real>(ws: &mut Work<T>, s: usize) -> Vec<(u16, T)> {
    ws.cell_max.resize(CELLS, T::ZERO);
    ws.cells_hit.clear();
    for (c, &w) in ws.coords[..s].iter().zip(&ws.weights[..s]) {
        if w > T::ZERO {
            let cell = cell_of(*c);
            let m = &mut ws.cell_max[cell];
            if *m == T::ZERO {
                ws.cells_hit.push(cell as u16);
            }
            *m = m.max(w);
        }
    }
    let out = ws.cells_hit.iter().map(|&c| (c, ws.cell_max[c as usize])).collect();
    for &c in &ws.cells_hit {
        ws.cell_max[c as usize] = T::ZERO;
    }
    out
}

impl<T: Real> Field<T> {
    /// Loss of a training batch and its gradient, added to `grads`.
    /// `jitter`: `Some((seed, iteration))` for stratified samples keyed by
    /// `(seed, iteration, ray index)`, `None` for even ones.
    pub fn loss_and_grad(
        &self,
        rays: &Rays<T>,
        pass: &PassConfig,
        jitter: Option<(u64, u64)>,
        grads: &mut FieldGrads<T>,
    ) -> Result<LossStats, FieldError> {
        self.loss_and_grad_timed(rays, pass, jitter, grads, None)
    }

    /// [`Field::loss_and_grad`], adding the wall time of each [`Phase`] to
    /// `times` when given (a profile; the results are the same bits).
    pub fn loss_and_grad_timed(
        &self,
        rays: &Rays<T>,
        pass: &PassConfig,
        jitter: Option<(u64, u64)>,
        grads: &mut FieldGrads<T>,
        mut times: Option<&mut PhaseTimes>,
    ) -> Result<LossStats, FieldError> {
        let timed = times.is_some();
        let wall = std::time::Instant::now();
        let b = self.check_batch(rays, pass, grads)?;
        let n = pass.sampler.samples;
        let e = self.grid.output_dim();
        let chunk = pass.chunk_rays.max(1);
        let depth_rays = rays.depth.iter().filter(|&&d| has_depth(d)).count();
        let loss = &pass.loss;
        let scales = LossScales::new(loss, b, depth_rays, n);
        let s_total = b * n;
        // Proposal samples per ray and encoding width (0 without one).
        let (m, ep) = self.proposal.as_ref().map_or((0, 0), |p| (pass.sampler.proposal_samples, p.grid.output_dim()));

        let mut d_enc = std::mem::take(&mut grads.d_enc);
        let mut coords = std::mem::take(&mut grads.coords);
        let mut p_d_enc = std::mem::take(&mut grads.p_d_enc);
        let mut p_coords = std::mem::take(&mut grads.p_coords);
        d_enc.resize(s_total * e, T::ZERO);
        coords.resize(s_total, [T::ZERO; 3]);
        p_d_enc.resize(b * m * ep, T::ZERO);
        p_coords.resize(b * m, [T::ZERO; 3]);
        let chunks = b.div_ceil(chunk);
        let mut bufs: Vec<ChunkBufs<T>> = Vec::with_capacity(chunks);
        {
            let mut de = d_enc.chunks_mut(chunk * n * e);
            let mut co = coords.chunks_mut(chunk * n);
            let mut pde = p_d_enc.chunks_mut((chunk * m * ep).max(1));
            let mut pco = p_coords.chunks_mut((chunk * m).max(1));
            for _ in 0..chunks {
                bufs.push(ChunkBufs {
                    d_enc: de.next().unwrap_or_default(),
                    coords: co.next().unwrap_or_default(),
                    p_d_enc: pde.next().unwrap_or_default(),
                    p_coords: pco.next().unwrap_or_default(),
                });
            }
        }

        // Chunks go in groups of at most GROUP_CHUNKS, each in three passes:
        // sampling and the proposal pass per chunk; the field's encoding one
        // level at a time over the whole group, so each level's table stays
        // in cache (chunk by chunk every gather went to a cold row of a
        // multi-megabyte table); then the networks, losses and backward per
        // chunk. Every sample's values are computed as they would be chunk
        // by chunk, so the bits do not depend on the grouping.
        let group = chunks.min(GROUP_CHUNKS);
        if grads.work.len() < group {
            grads.work.resize_with(group, Work::default);
        }
        let mut enc_levels = std::mem::take(&mut grads.enc_levels);
        let works = &mut grads.work[..group];
        let mut outs: Vec<ChunkOut<T>> = Vec::with_capacity(chunks);
        let mut bufs = bufs.into_iter();
        let rays_of = |c: usize| (c * chunk, ((c + 1) * chunk).min(b));
        for g0 in (0..chunks).step_by(group) {
            let ids: Vec<usize> = (g0..(g0 + group).min(chunks)).collect();
            let group_works = &mut works[..ids.len()];
            group_works.par_iter_mut().zip(&ids).for_each(|(ws, &c)| {
                ws.clock.start(timed);
                let (r0, r1) = rays_of(c);
                self.sample_chunk(&rays.origins[r0..r1], &rays.dirs[r0..r1], &pass.sampler, jitter, r0, None, ws);
            });
            let encoding = std::time::Instant::now();
            let (starts, samples) = self.encode_group(group_works, Work::sampled, &mut enc_levels);
            let encoding_s = if timed { encoding.elapsed().as_secs_f64() } else { 0.0 };
            let group_bufs: Vec<ChunkBufs<T>> = bufs.by_ref().take(ids.len()).collect();
            let enc_levels = &enc_levels;
            let group_outs: Vec<ChunkOut<T>> = group_works
                .par_iter_mut()
                .zip(group_bufs)
                .zip(ids.par_iter().zip(&starts))
                .map(|((ws, buf), (&c, &at))| {
                    ws.clock.resume(timed);
                    let (r0, r1) = rays_of(c);
                    let s = (r1 - r0) * n;
                    self.gather_encoding(enc_levels, samples, at, s, &mut ws.enc);
                    // The level pass's wall time, shared by the group's chunks (both cores ran it).
                    ws.clock.seconds[Phase::EncodingForward as usize] +=
                        encoding_s * rayon::current_num_threads() as f64 / ids.len() as f64;
                    ws.clock.lap(Phase::EncodingForward);
                    let (dirs, ray_of) = (&rays.dirs[r0..r1], std::mem::take(&mut ws.ray_of));
                    self.networks_on_encoding(s, dirs, &ray_of, ws);
                    ws.ray_of = ray_of;
                    let (rgb_sq, depth_abs, dist) = render_losses_backward(ws, rays, r0, r1, n, &scales);
                    ws.clock.lap(Phase::Render);
                    let (d_density, d_color) = self.networks_backward(ws, s, &mut buf.d_enc[..s * e]);
                    buf.coords[..s].copy_from_slice(&ws.coords[..s]);
                    ws.clock.lap(Phase::MlpBackward);
                    let (prop, d_proposal) = match &self.proposal {
                        Some(p) => {
                            let sp = (r1 - r0) * m;
                            let v = self.proposal_backward(
                                p,
                                r1 - r0,
                                n,
                                m,
                                scales.proposal,
                                ws,
                                &mut buf.p_d_enc[..sp * ep],
                            );
                            buf.p_coords[..sp].copy_from_slice(&ws.p_coords[..sp]);
                            v
                        }
                        None => (0.0, Vec::new()),
                    };
                    ws.clock.lap(Phase::ProposalBackward);
                    let cells = chunk_cell_max(ws, s);
                    ws.clock.lap(Phase::OccupancyStatistic);
                    ChunkOut {
                        rgb_sq,
                        depth_abs,
                        dist,
                        d_density,
                        d_color,
                        prop,
                        d_proposal,
                        cells,
                        seconds: ws.clock.seconds,
                    }
                })
                .collect();
            outs.extend(group_outs);
        }
        grads.enc_levels = enc_levels;
        if let Some(t) = times.as_deref_mut() {
            share_wall_time(t, &outs, wall.elapsed().as_secs_f64());
        }
        let reduction = std::time::Instant::now();
        let [rgb_sq, depth_abs, dist, prop] = reduce_chunks(&outs, grads);
        let table_backward = std::time::Instant::now();
        if let Some(t) = times.as_deref_mut() {
            t.seconds[Phase::Reduction as usize] += (table_backward - reduction).as_secs_f64();
        }
        self.table_backward(grads, &coords, &d_enc, &p_coords, &p_d_enc);
        grads.d_enc = d_enc;
        grads.coords = coords;
        grads.p_d_enc = p_d_enc;
        grads.p_coords = p_coords;
        if let Some(t) = times {
            t.seconds[Phase::TableBackward as usize] += table_backward.elapsed().as_secs_f64();
        }

        let rgb_mse = rgb_sq / (3.0 * b as f64);
        let depth_l1 = if depth_rays > 0 { depth_abs / depth_rays as f64 } else { 0.0 };
        let distortion = dist / b as f64;
        let proposal = prop / (b * n) as f64;
        Ok(LossStats {
            total: rgb_mse
                + loss.depth_weight * depth_l1
                + loss.distortion_weight * distortion
                + loss.proposal_weight * proposal,
            rgb_mse,
            depth_l1,
            distortion,
            proposal,
            rays: b,
            depth_rays,
            samples: s_total,
        })
    }

    /// Checks a training batch and the gradient buffers; the batch's ray count.
    fn check_batch(&self, rays: &Rays<T>, pass: &PassConfig, grads: &FieldGrads<T>) -> Result<usize, FieldError> {
        pass.sampler.validate()?;
        let b = rays.checked_len().map_err(FieldError::InvalidInput)?;
        if !grads.matches(self) {
            return Err(FieldError::InvalidInput("gradient buffers do not match the field".into()));
        }
        Ok(b)
    }

    /// The backward of a chunk's `s` samples through the colour and density
    /// networks, from `ws.d_sigma` and `ws.d_rgb`: writes `∂L/∂encoding` to
    /// `d_enc` and returns the density and colour networks' gradients.
    fn networks_backward(&self, ws: &mut Work<T>, s: usize, d_enc: &mut [T]) -> (Vec<T>, Vec<T>) {
        let g = self.config.geo_features;
        let dout = 1 + g;
        let cin = g + SH_DIM;
        let mut d_color = vec![T::ZERO; self.color.params.len()];
        ws.d_col_in.resize(s * cin, T::ZERO);
        self.color.backward(&ws.col_in, s, &mut ws.col, &ws.d_rgb, Some(&mut ws.d_col_in), &mut d_color);
        ws.d_raw.resize(s * dout, T::ZERO);
        for i in 0..s {
            // dσ/dh_0 = exp(min(h_0 - 1, 15)) = σ (trunc_exp's backward).
            ws.d_raw[i * dout] = ws.d_sigma[i] * ws.sigma[i];
            for (d, &v) in ws.d_raw[i * dout + 1..(i + 1) * dout].iter_mut().zip(&ws.d_col_in[i * cin..i * cin + g]) {
                *d = v;
            }
        }
        let mut d_density = vec![T::ZERO; self.density.params.len()];
        self.density.backward(&ws.enc, s, &mut ws.dens, &ws.d_raw, Some(d_enc), &mut d_density);
        (d_density, d_color)
    }

    /// Scatters the batch's encoding gradients into the hash tables: one
    /// task per level (of the field's grid and the proposal's), samples in
    /// batch order.
    fn table_backward(
        &self,
        grads: &mut FieldGrads<T>,
        coords: &[[T; 3]],
        d_enc: &[T],
        p_coords: &[[T; 3]],
        p_d_enc: &[T],
    ) {
        type LevelTask<'a, T> = (&'a GridLayout, usize, &'a [[T; 3]], &'a [T], usize, &'a mut [T], &'a mut Touched);
        let mut tasks: Vec<LevelTask<T>> = Vec::new();
        split_levels(&self.grid, coords, d_enc, &mut grads.table, &mut grads.touched, &mut tasks);
        if let Some(p) = &self.proposal {
            split_levels(
                &p.grid,
                p_coords,
                p_d_enc,
                &mut grads.proposal_table,
                &mut grads.proposal_touched,
                &mut tasks,
            );
        }
        tasks
            .into_par_iter()
            .for_each(|(grid, l, xs, d, stride, g, touched)| grid.backward_level_batch(l, xs, d, stride, g, touched));
    }

    /// The proposal loss of a chunk's `r` rays (field bins and weights in
    /// `ws`, held constant) and its backward into the proposal network:
    /// writes `∂L/∂encoding` to `d_enc` and returns the loss's (unscaled)
    /// sum and the MLP gradient.
    #[allow(clippy::too_many_arguments)]
    pub(super) fn proposal_backward(
        &self,
        prop: &Proposal<T>,
        r: usize,
        n: usize,
        m: usize,
        scale: T,
        ws: &mut Work<T>,
        d_enc: &mut [T],
    ) -> (f64, Vec<T>) {
        ws.p_d_w.clear();
        ws.p_d_w.resize(r * m, T::ZERO);
        ws.p_d_sigma.resize(r * m, T::ZERO);
        let mut value = 0.0;
        for j in 0..r {
            let sl = j * m..(j + 1) * m;
            let v = interlevel(
                &ws.s_edges[j * (n + 1)..(j + 1) * (n + 1)],
                &ws.weights[j * n..(j + 1) * n],
                &ws.p_s_edges[j * (m + 1)..(j + 1) * (m + 1)],
                &ws.p_weights[sl.clone()],
                scale,
                &mut ws.scratch,
                &mut ws.p_d_w[sl.clone()],
            );
            value += v.to_f64();
            weights_backward(
                &ws.p_sigma[sl.clone()],
                &ws.p_delta[sl.clone()],
                &ws.p_weights[sl.clone()],
                &ws.p_d_w[sl.clone()],
                &mut ws.p_d_sigma[sl],
            );
        }
        let mut d_mlp = vec![T::ZERO; prop.mlp.params.len()];
        prop.backward(&mut ws.p_work, &ws.p_sigma[..r * m], &ws.p_d_sigma[..r * m], d_enc, &mut d_mlp);
        (value, d_mlp)
    }
}

/// Appends one backward task per level of `grid`: its slice of the table
/// gradient `table` and touched rows, with the batch's coordinates and
/// encoding gradient.
#[allow(clippy::type_complexity)]
pub(super) fn split_levels<'a, T: Real>(
    grid: &'a GridLayout,
    coords: &'a [[T; 3]],
    d_enc: &'a [T],
    table: &'a mut [T],
    touched: &'a mut [Touched],
    tasks: &mut Vec<(&'a GridLayout, usize, &'a [[T; 3]], &'a [T], usize, &'a mut [T], &'a mut Touched)>,
) {
    let f = grid.config.features;
    let e = grid.output_dim();
    let mut rest: &mut [T] = table;
    for ((l, level), t) in grid.levels.iter().enumerate().zip(touched.iter_mut()) {
        let (head, tail) = rest.split_at_mut(level.rows * f);
        tasks.push((grid, l, coords, d_enc, e, head, t));
        rest = tail;
    }
}
