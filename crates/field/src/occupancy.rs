//! Occupancy: a 16³ grid of bits over the spherical coordinates
//! `(θ, φ, u)` in `[0, 1]³` (the encoding's coordinates, so a cell is a
//! wedge of directions times a shell of inverse distance), marking cells
//! where the field has density. Rendering skips samples in empty cells
//! (their density is taken as 0 and the networks are not run on them).
//!
//! A coordinate `c` lies in cell `min(floor(16 c), 15)` on each axis (θ is
//! in `[0, 1)`, so the θ axis wraps with no seam); cell `(i, j, k)` (θ, φ,
//! u) is bit `i + 16 j + 256 k`. Serialised as 512 bytes, bit `b` of byte
//! `n` holding cell `8 n + b`.
//!
//! Two ways to fill it:
//! - While training ([`OccupancyTracker`]): each cell keeps the largest
//!   volume-rendering weight `w = T α` of any training sample whose
//!   midpoint fell in it, decayed by `decay` every iteration:
//!   `v ← max(decay · v, w_max of this batch)`; a cell is occupied while
//!   `v >= weight_threshold`. Every cell starts at `v = 1` (occupied), so
//!   cells that training never sees with weight fade out after
//!   `ln(threshold) / ln(decay)` iterations (342 with the defaults).
//!   Dropping a sample of weight `w` changes its ray's colour by at most
//!   about `2w` and its depth by about `w (t + D)` (its own contribution,
//!   and the transmittance it took from the samples behind it). A young
//!   field has a faint haze in free space (many samples of weight ~0.005
//!   that together shift the expected depth by decimetres), hence the low
//!   default threshold: it skips little until training has cleared the
//!   haze, then about half of the samples.
//! - From a field alone ([`OccupancyGrid::from_field`], for renderers
//!   that only get a snapshot): a cell is occupied if `σ / u² = σ (1+r)²`
//!   at any of a fixed lattice of points in it reaches a threshold. That
//!   is the opacity per unit of `u`: samples spaced evenly in disparity
//!   are roughly evenly spaced in `u`, so it compares the opacity a
//!   sample would have anywhere along the ray, where a bare `σ` would
//!   treat the long far bins like the short near ones.

use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::field::Field;
use crate::real::Real;
use crate::FieldError;

/// Cells per axis.
pub const RES: usize = 16;
/// Cells in the grid.
pub const CELLS: usize = RES * RES * RES;
/// Bytes of [`OccupancyGrid::to_bytes`].
pub const BYTES: usize = CELLS / 8;
/// A threshold on `σ / u²` for [`OccupancyGrid::from_field`]: on the
/// generated room it keeps every cell of a young (hazy) field and skips
/// about half of the samples of a converged one, changing the rendered
/// depth by millimetres (tests/occupancy.rs).
pub const FIELD_THRESHOLD: f32 = 0.05;
/// Test points per cell of [`OccupancyGrid::from_field`], per axis (θ, φ,
/// u): finer in u, across which surfaces are thin.
pub const POINTS: [usize; 3] = [4, 4, 8];

/// The cell of spherical coordinates `c`.
#[inline(always)]
pub fn cell_of<T: Real>(c: [T; 3]) -> usize {
    let top = T::from_i32(RES as i32 - 1);
    let r = T::from_i32(RES as i32);
    let i = (c[0] * r).floor_clamped_i32(top) as usize;
    let j = (c[1] * r).floor_clamped_i32(top) as usize;
    let k = (c[2] * r).floor_clamped_i32(top) as usize;
    i + RES * (j + RES * k)
}

/// One bit per cell.
#[derive(Clone, PartialEq, Eq)]
pub struct OccupancyGrid {
    words: [u64; CELLS / 64],
}

impl std::fmt::Debug for OccupancyGrid {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "OccupancyGrid({}/{CELLS} occupied)", self.occupied())
    }
}

impl Default for OccupancyGrid {
    fn default() -> Self {
        OccupancyGrid::full()
    }
}

impl OccupancyGrid {
    /// Every cell occupied (nothing skipped).
    pub fn full() -> OccupancyGrid {
        OccupancyGrid { words: [u64::MAX; CELLS / 64] }
    }

    /// No cell occupied.
    pub fn empty() -> OccupancyGrid {
        OccupancyGrid { words: [0; CELLS / 64] }
    }

    #[inline(always)]
    pub fn get(&self, cell: usize) -> bool {
        self.words[(cell / 64) % (CELLS / 64)] >> (cell % 64) & 1 != 0
    }

    pub fn set(&mut self, cell: usize, occupied: bool) {
        let w = &mut self.words[(cell / 64) % (CELLS / 64)];
        if occupied {
            *w |= 1 << (cell % 64);
        } else {
            *w &= !(1 << (cell % 64));
        }
    }

    /// Whether the cell holding spherical coordinates `c` is occupied.
    #[inline(always)]
    pub fn contains<T: Real>(&self, c: [T; 3]) -> bool {
        self.get(cell_of(c))
    }

    /// Number of occupied cells.
    pub fn occupied(&self) -> usize {
        self.words.iter().map(|w| w.count_ones() as usize).sum()
    }

    pub fn is_full(&self) -> bool {
        self.words.iter().all(|&w| w == u64::MAX)
    }

    /// The 512-byte serialisation (bit `b` of byte `n` is cell `8n + b`).
    pub fn to_bytes(&self) -> Vec<u8> {
        self.words.iter().flat_map(|w| w.to_le_bytes()).collect()
    }

    /// Reads [`OccupancyGrid::to_bytes`]'s output; any other length is an
    /// error.
    pub fn from_bytes(bytes: &[u8]) -> Result<OccupancyGrid, FieldError> {
        if bytes.len() != BYTES {
            return Err(FieldError::InvalidInput(format!("occupancy grid: {} bytes, expected {BYTES}", bytes.len())));
        }
        let mut g = OccupancyGrid::empty();
        for (w, b) in g.words.iter_mut().zip(bytes.chunks_exact(8)) {
            *w = u64::from_le_bytes([b[0], b[1], b[2], b[3], b[4], b[5], b[6], b[7]]);
        }
        Ok(g)
    }

    /// Marks the cells where `σ / u²` of `field` reaches `threshold` at any
    /// of the `POINTS` (4 x 4 x 8) lattice points of the cell (sub-cell centres).
    /// Deterministic; cells are independent, so the thread count cannot
    /// matter.
    pub fn from_field(field: &Field<f32>, threshold: f32) -> OccupancyGrid {
        let per_cell = POINTS[0] * POINTS[1] * POINTS[2];
        // One task per u-shell of cells (256 cells each).
        let shells: Vec<Vec<bool>> = (0..RES)
            .into_par_iter()
            .map(|k| {
                let mut coords = Vec::with_capacity(RES * RES * per_cell);
                for j in 0..RES {
                    for i in 0..RES {
                        for c in 0..per_cell {
                            let (a, b, d) = (c % POINTS[0], (c / POINTS[0]) % POINTS[1], c / (POINTS[0] * POINTS[1]));
                            let at = |cell: usize, sub: usize, n: usize| {
                                ((cell as f64 + (sub as f64 + 0.5) / n as f64) / RES as f64) as f32
                            };
                            coords.push([at(i, a, POINTS[0]), at(j, b, POINTS[1]), at(k, d, POINTS[2])]);
                        }
                    }
                }
                let sigma = field.density_at(&coords);
                sigma
                    .chunks_exact(per_cell)
                    .zip(coords.chunks_exact(per_cell))
                    .map(|(s, c)| s.iter().zip(c).any(|(&v, p)| v >= threshold * p[2] * p[2]))
                    .collect()
            })
            .collect();
        let mut g = OccupancyGrid::empty();
        for (k, shell) in shells.iter().enumerate() {
            for (n, &occ) in shell.iter().enumerate() {
                g.set(k * RES * RES + n, occ);
            }
        }
        g
    }
}

/// How training marks cells (see the module notes).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct OccupancyConfig {
    /// A cell stays occupied while its decayed largest sample weight is at
    /// least this.
    pub weight_threshold: f64,
    /// Per-iteration decay of a cell's largest weight.
    pub decay: f64,
}

impl Default for OccupancyConfig {
    fn default() -> Self {
        OccupancyConfig { weight_threshold: 1e-3, decay: 0.98 }
    }
}

/// The training-time occupancy state: each cell's decayed largest weight,
/// and the grid they give.
#[derive(Debug, Clone, PartialEq)]
pub struct OccupancyTracker {
    pub config: OccupancyConfig,
    values: Vec<f32>,
    grid: OccupancyGrid,
}

impl OccupancyTracker {
    /// Every cell starts occupied (`v = 1`).
    pub fn new(config: OccupancyConfig) -> OccupancyTracker {
        OccupancyTracker { config, values: vec![1.0; CELLS], grid: OccupancyGrid::full() }
    }

    pub fn grid(&self) -> &OccupancyGrid {
        &self.grid
    }

    /// Each cell's decayed largest weight: with the config and the grid,
    /// the whole state ([`OccupancyTracker::restore`]).
    pub fn values(&self) -> &[f32] {
        &self.values
    }

    /// The tracker whose [`OccupancyTracker::values`] and grid were these.
    pub fn restore(
        config: OccupancyConfig,
        values: Vec<f32>,
        grid: OccupancyGrid,
    ) -> Result<OccupancyTracker, FieldError> {
        if values.len() != CELLS {
            return Err(FieldError::InvalidInput(format!("occupancy: {} cells, expected {CELLS}", values.len())));
        }
        Ok(OccupancyTracker { config, values, grid })
    }

    /// One iteration: `batch_max[c]` is the largest weight of the batch's
    /// samples in cell `c` (0 where none).
    pub fn update<T: Real>(&mut self, batch_max: &[T]) {
        let decay = self.config.decay as f32;
        let th = self.config.weight_threshold as f32;
        for (c, v) in self.values.iter_mut().enumerate() {
            let m = batch_max.get(c).map_or(0.0, |w| w.to_f64() as f32);
            *v = (*v * decay).max(m);
            self.grid.set(c, *v >= th);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cells_bits_and_bytes() {
        assert_eq!(cell_of([0.0f64, 0.0, 0.0]), 0);
        assert_eq!(cell_of([0.999f64, 0.0, 0.0]), 15);
        assert_eq!(cell_of([1.0f64, 1.0, 1.0]), CELLS - 1);
        assert_eq!(cell_of([0.07f32, 0.2, 0.5]), 1 + 16 * (3 + 16 * 8));
        let mut g = OccupancyGrid::empty();
        for c in [0, 7, 64, 1000, CELLS - 1] {
            g.set(c, true);
        }
        g.set(7, false);
        assert_eq!(g.occupied(), 4);
        assert!(g.get(1000) && !g.get(7) && g.contains([1.0f32, 1.0, 1.0]));
        let b = g.to_bytes();
        assert_eq!(b.len(), 512);
        assert_eq!(b[0], 1);
        assert_eq!(b[8], 1);
        assert_eq!(b[125], 1 << 0); // cell 1000 = byte 125, bit 0
        assert_eq!(b[511], 0x80);
        let back = OccupancyGrid::from_bytes(&b).unwrap();
        assert_eq!(back, g);
        assert_eq!(OccupancyGrid::from_bytes(&OccupancyGrid::full().to_bytes()).unwrap(), OccupancyGrid::full());
        for n in [0, 511, 513, 1024] {
            assert!(OccupancyGrid::from_bytes(&vec![0; n]).is_err(), "{n} bytes accepted");
        }
    }

    #[test]
    fn tracker_decays_unvisited_cells() {
        let mut t = OccupancyTracker::new(OccupancyConfig { weight_threshold: 0.01, decay: 0.5 });
        assert!(t.grid().is_full());
        let mut m = vec![0.0f32; CELLS];
        m[5] = 0.3;
        for _ in 0..7 {
            t.update(&m);
        }
        // 0.5^7 < 0.01: only the visited cell survives.
        assert_eq!(t.grid().occupied(), 1);
        assert!(t.grid().get(5));
        m[5] = 0.0;
        t.update(&m); // 0.15
        assert!(t.grid().get(5));
        for _ in 0..4 {
            t.update(&m); // 0.0094
        }
        assert_eq!(t.grid().occupied(), 0);
    }
}
