//! The forward passes of a field: sampling a chunk's rays (the sampler's
//! bins, or the proposal network's weights), the encoding and both
//! networks on their samples, and rendering rays, optionally skipping
//! the samples in empty occupancy cells.

use super::*;

/// Spherical coordinates of the points at distances `t` along a ray.
#[inline]
pub(super) fn along_ray<T: Real>(o: [T; 3], d: [T; 3], t: &[T], coords: &mut [[T; 3]]) {
    for (c, &t) in coords.iter_mut().zip(t) {
        *c = to_spherical([o[0] + d[0] * t, o[1] + d[1] * t, o[2] + d[2] * t]);
    }
}

impl<T: Real> Field<T> {
    /// The middle pass of a group of chunks: the field's encoding of every
    /// chunk's samples (`coords(ws)`) one level at a time over the whole
    /// group, into `enc_levels` (level `l`'s features of the group's sample
    /// `i` at `(l · samples + i) · F`), the levels in parallel. Returns each
    /// chunk's first sample within the group and the group's samples.
    pub(super) fn encode_group(
        &self,
        works: &[Work<T>],
        coords: impl Fn(&Work<T>) -> &[[T; 3]] + Sync,
        enc_levels: &mut Vec<T>,
    ) -> (Vec<usize>, usize) {
        let f = self.grid.config.features;
        let starts: Vec<usize> = works
            .iter()
            .scan(0, |acc, ws| {
                *acc += coords(ws).len();
                Some(*acc - coords(ws).len())
            })
            .collect();
        let samples: usize = works.iter().map(|ws| coords(ws).len()).sum();
        enc_levels.resize(self.grid.levels.len() * samples * f, T::ZERO);
        if samples > 0 {
            enc_levels.par_chunks_mut(samples * f).enumerate().for_each(|(l, out)| {
                for (ws, &at) in works.iter().zip(&starts) {
                    let xs = coords(ws);
                    self.grid.encode_level_batch(&self.table, l, xs, &mut out[at * f..(at + xs.len()) * f]);
                }
            });
        }
        (starts, samples)
    }

    /// One chunk's encoding (`s` samples from the group's sample `at`) out
    /// of [`Field::encode_group`]'s level-major buffer, sample-major into `enc`.
    pub(super) fn gather_encoding(&self, enc_levels: &[T], samples: usize, at: usize, s: usize, enc: &mut Vec<T>) {
        let (f, e) = (self.grid.config.features, self.grid.output_dim());
        enc.resize(s * e, T::ZERO);
        for l in 0..self.grid.levels.len() {
            let src = &enc_levels[(l * samples + at) * f..(l * samples + at + s) * f];
            for (row, v) in enc.chunks_exact_mut(e).zip(src.chunks_exact(f)) {
                row[l * f..(l + 1) * f].copy_from_slice(v);
            }
        }
    }

    /// Runs encoding and both networks on `coords`; sample `i` is seen along
    /// `dirs[ray_of[i]]`.
    pub(super) fn network_forward(&self, coords: &[[T; 3]], dirs: &[[T; 3]], ray_of: &[u32], ws: &mut Work<T>) {
        let s = coords.len();
        let e = self.grid.output_dim();
        ws.enc.resize(s * e, T::ZERO);
        self.grid.encode_batch(&self.table, coords, &mut ws.enc);
        ws.clock.lap(Phase::EncodingForward);
        self.networks_on_encoding(s, dirs, ray_of, ws);
    }

    /// Both networks on the encoding of `s` samples in `ws.enc`; sample `i`
    /// is seen along `dirs[ray_of[i]]`.
    pub(super) fn networks_on_encoding(&self, s: usize, dirs: &[[T; 3]], ray_of: &[u32], ws: &mut Work<T>) {
        let g = self.config.geo_features;
        let dout = 1 + g;
        let cin = g + SH_DIM;
        self.density.forward(&ws.enc, s, &mut ws.dens);
        let raw = ws.dens.output();
        ws.sigma.clear();
        ws.sigma.extend(raw.chunks_exact(dout).map(|h| density_from_raw(h[0])));
        ws.sh.resize(dirs.len(), [T::ZERO; SH_DIM]);
        for (sh, d) in ws.sh.iter_mut().zip(dirs) {
            sh4(*d, sh);
        }
        ws.col_in.resize(s * cin, T::ZERO);
        for (i, &j) in ray_of[..s].iter().enumerate() {
            // Element loops, not copy_from_slice: short copies would be memcpy calls.
            let (geo, dir) = ws.col_in[i * cin..(i + 1) * cin].split_at_mut(g);
            for (c, &h) in geo.iter_mut().zip(&raw[i * dout + 1..(i + 1) * dout]) {
                *c = h;
            }
            for (c, &v) in dir.iter_mut().zip(&ws.sh[j as usize]) {
                *c = v;
            }
        }
        self.color.forward(&ws.col_in, s, &mut ws.col);
        ws.clock.lap(Phase::MlpForward);
    }

    /// Samples rays `first_ray..` of a chunk: the field's bins
    /// (`ws.s_edges`, `t_edges`, `t_mid`, `delta`), their midpoints'
    /// spherical coordinates (`ws.coords`) and rays (`ws.ray_of`),
    /// `sampler.samples` per ray. With a proposal network its bins,
    /// densities and weights come first (`ws.p_*`; samples in cells
    /// `occupancy` marks empty get `σ = 0` unevaluated), and the field's
    /// bins are drawn from them. Returns the proposal samples evaluated.
    #[allow(clippy::too_many_arguments)]
    pub(super) fn sample_chunk(
        &self,
        origins: &[[T; 3]],
        dirs: &[[T; 3]],
        sampler: &SamplerConfig,
        jitter: Option<(u64, u64)>,
        first_ray: usize,
        occupancy: Option<&OccupancyGrid>,
        ws: &mut Work<T>,
    ) -> usize {
        let r = origins.len();
        let n = sampler.samples;
        let key = |j: usize| jitter.map(|(seed, it)| (seed, it, (first_ray + j) as u64));
        ws.s_edges.resize(r * (n + 1), T::ZERO);
        ws.t_edges.resize(r * (n + 1), T::ZERO);
        ws.t_mid.resize(r * n, T::ZERO);
        ws.delta.resize(r * n, T::ZERO);
        ws.coords.resize(r * n, [T::ZERO; 3]);
        let mut evaluated = 0;
        if let Some(prop) = &self.proposal {
            let m = sampler.proposal_samples;
            ws.p_s_edges.resize(r * (m + 1), T::ZERO);
            ws.p_t_edges.resize(r * (m + 1), T::ZERO);
            ws.p_t_mid.resize(r * m, T::ZERO);
            ws.p_delta.resize(r * m, T::ZERO);
            ws.p_coords.resize(r * m, [T::ZERO; 3]);
            for j in 0..r {
                let edges = j * (m + 1)..(j + 1) * (m + 1);
                sampler.bins_n(m, key(j), &mut ws.p_s_edges[edges.clone()], &mut ws.p_t_edges[edges.clone()]);
                midpoints(
                    &ws.p_t_edges[edges],
                    &mut ws.p_t_mid[j * m..(j + 1) * m],
                    &mut ws.p_delta[j * m..(j + 1) * m],
                );
            }
            ws.clock.lap(Phase::Sampling);
            for j in 0..r {
                along_ray(origins[j], dirs[j], &ws.p_t_mid[j * m..(j + 1) * m], &mut ws.p_coords[j * m..(j + 1) * m]);
            }
            ws.clock.lap(Phase::Spherical);
            evaluated = self.proposal_sigma(prop, occupancy, ws);
            ws.clock.lap(Phase::Proposal);
            ws.p_weights.resize(r * m, T::ZERO);
            let padding = T::from_f64(sampler.histogram_padding);
            for j in 0..r {
                let sl = j * m..(j + 1) * m;
                weights_forward(&ws.p_sigma[sl.clone()], &ws.p_delta[sl.clone()], &mut ws.p_weights[sl.clone()]);
                let edges = j * (n + 1)..(j + 1) * (n + 1);
                pdf_edges(
                    &ws.p_s_edges[j * (m + 1)..(j + 1) * (m + 1)],
                    &ws.p_weights[sl],
                    padding,
                    key(j),
                    &mut ws.cdf,
                    &mut ws.s_edges[edges.clone()],
                );
                for (t, &s) in ws.t_edges[edges.clone()].iter_mut().zip(&ws.s_edges[edges]) {
                    *t = T::from_f64(sampler.distance(s.to_f64()));
                }
            }
        } else {
            for j in 0..r {
                let edges = j * (n + 1)..(j + 1) * (n + 1);
                sampler.bins(key(j), &mut ws.s_edges[edges.clone()], &mut ws.t_edges[edges]);
            }
        }
        ws.ray_of.clear();
        for j in 0..r {
            midpoints(
                &ws.t_edges[j * (n + 1)..(j + 1) * (n + 1)],
                &mut ws.t_mid[j * n..(j + 1) * n],
                &mut ws.delta[j * n..(j + 1) * n],
            );
            ws.ray_of.extend(std::iter::repeat_n(j as u32, n));
        }
        ws.clock.lap(Phase::Sampling);
        for j in 0..r {
            along_ray(origins[j], dirs[j], &ws.t_mid[j * n..(j + 1) * n], &mut ws.coords[j * n..(j + 1) * n]);
        }
        ws.clock.lap(Phase::Spherical);
        evaluated
    }

    /// The proposal's densities at `ws.p_coords` into `ws.p_sigma`, skipping
    /// samples in empty cells; returns the samples evaluated.
    pub(super) fn proposal_sigma(
        &self,
        prop: &Proposal<T>,
        occupancy: Option<&OccupancyGrid>,
        ws: &mut Work<T>,
    ) -> usize {
        let grid = match occupancy {
            Some(g) if !g.is_full() => g,
            _ => {
                prop.forward(&ws.p_coords, &mut ws.p_work, &mut ws.p_sigma);
                return ws.p_coords.len();
            }
        };
        ws.keep.clear();
        ws.sub_coords.clear();
        for (i, c) in ws.p_coords.iter().enumerate() {
            if grid.contains(*c) {
                ws.keep.push(i as u32);
                ws.sub_coords.push(*c);
            }
        }
        prop.forward(&ws.sub_coords, &mut ws.p_work, &mut ws.sub_sigma);
        ws.p_sigma.clear();
        ws.p_sigma.resize(ws.p_coords.len(), T::ZERO);
        for (&i, &v) in ws.keep.iter().zip(&ws.sub_sigma) {
            ws.p_sigma[i as usize] = v;
        }
        ws.keep.len()
    }

    /// Samples a chunk and runs the networks on every sample.
    pub(super) fn forward_chunk(
        &self,
        origins: &[[T; 3]],
        dirs: &[[T; 3]],
        sampler: &SamplerConfig,
        jitter: Option<(u64, u64)>,
        first_ray: usize,
        ws: &mut Work<T>,
    ) {
        self.sample_chunk(origins, dirs, sampler, jitter, first_ray, None, ws);
        let coords = std::mem::take(&mut ws.coords);
        let ray_of = std::mem::take(&mut ws.ray_of);
        self.network_forward(&coords, dirs, &ray_of, ws);
        ws.coords = coords;
        ws.ray_of = ray_of;
    }

    /// Samples a chunk and runs the networks only on samples in occupied
    /// cells; the others get `σ = 0` (and colour 0, which then has weight
    /// 0). Returns the number of field samples evaluated. With every sample
    /// kept the values are those of [`Field::forward_chunk`], bit for bit
    /// (each sample's network output does not depend on its batch).
    pub(super) fn forward_chunk_occupied(
        &self,
        origins: &[[T; 3]],
        dirs: &[[T; 3]],
        sampler: &SamplerConfig,
        first_ray: usize,
        occupancy: Option<&OccupancyGrid>,
        ws: &mut Work<T>,
    ) -> usize {
        let grid = match occupancy {
            Some(g) if !g.is_full() => g,
            _ => {
                self.forward_chunk(origins, dirs, sampler, None, first_ray, ws);
                return ws.coords.len();
            }
        };
        self.sample_chunk(origins, dirs, sampler, None, first_ray, Some(grid), ws);
        let total = ws.coords.len();
        let mut keep = std::mem::take(&mut ws.keep);
        let mut coords = std::mem::take(&mut ws.sub_coords);
        let mut ray_of = std::mem::take(&mut ws.sub_ray_of);
        keep.clear();
        coords.clear();
        ray_of.clear();
        for (i, c) in ws.coords.iter().enumerate() {
            if grid.contains(*c) {
                keep.push(i as u32);
                coords.push(*c);
                ray_of.push(ws.ray_of[i]);
            }
        }
        self.network_forward(&coords, dirs, &ray_of, ws);
        // Scatter back to every sample.
        let mut sigma = std::mem::take(&mut ws.sub_sigma);
        let mut rgb = std::mem::take(&mut ws.sub_rgb);
        sigma.clear();
        sigma.resize(total, T::ZERO);
        rgb.clear();
        rgb.resize(3 * total, T::ZERO);
        let out = ws.col.output();
        for (k, &i) in keep.iter().enumerate() {
            let i = i as usize;
            sigma[i] = ws.sigma[k];
            for c in 0..3 {
                rgb[3 * i + c] = out[3 * k + c];
            }
        }
        std::mem::swap(&mut ws.sigma, &mut sigma);
        ws.sub_sigma = sigma;
        ws.sub_rgb = rgb;
        ws.scattered = true;
        let evaluated = keep.len();
        ws.keep = keep;
        ws.sub_coords = coords;
        ws.sub_ray_of = ray_of;
        evaluated
    }

    /// Renders rays (anchor frame, unit directions): at evenly spaced
    /// samples, or, with a proposal network, at the midpoints of the
    /// strata of its weights' CDF (no jitter).
    pub fn render(
        &self,
        origins: &[[T; 3]],
        dirs: &[[T; 3]],
        sampler: &SamplerConfig,
        background: [T; 3],
        chunk_rays: usize,
    ) -> Vec<RayOutput<T>> {
        self.render_occupied(origins, dirs, sampler, background, chunk_rays, None).rays
    }

    /// [`Field::render`], skipping samples in cells that `occupancy` marks
    /// empty (`None`: nothing skipped, the same values as `render`).
    pub fn render_occupied(
        &self,
        origins: &[[T; 3]],
        dirs: &[[T; 3]],
        sampler: &SamplerConfig,
        background: [T; 3],
        chunk_rays: usize,
        occupancy: Option<&OccupancyGrid>,
    ) -> Rendered<T> {
        let n = sampler.samples;
        let chunk = chunk_rays.max(1);
        let per_chunk: Vec<(Vec<RayOutput<T>>, usize)> = origins
            .par_chunks(chunk)
            .zip(dirs.par_chunks(chunk))
            .enumerate()
            .map_init(Work::default, |ws, (c, (o, d))| {
                ws.scattered = false;
                let evaluated = self.forward_chunk_occupied(o, d, sampler, c * chunk, occupancy, ws);
                ws.weights.resize(o.len() * n, T::ZERO);
                let rgb = if ws.scattered { &ws.sub_rgb[..] } else { ws.col.output() };
                let rays = (0..o.len())
                    .map(|j| {
                        let s = j * n..(j + 1) * n;
                        render_forward(
                            &ws.sigma[s.clone()],
                            &rgb[j * n * 3..(j + 1) * n * 3],
                            &ws.t_mid[s.clone()],
                            &ws.delta[s.clone()],
                            background,
                            &mut ws.weights[s],
                        )
                    })
                    .collect();
                (rays, evaluated)
            })
            .collect();
        let samples_evaluated = per_chunk.iter().map(|c| c.1).sum();
        Rendered {
            rays: per_chunk.into_iter().flat_map(|c| c.0).collect(),
            samples_evaluated,
            samples_total: origins.len().min(dirs.len()) * n,
        }
    }
}
