//! Where a training pass spends its time: the phases, their totals, and
//! the per-chunk clock that charges them (a no-op unless a profile asks).

/// Where a training iteration spends its time, in the order a pass runs
/// them ([`Field::loss_and_grad_timed`](super::Field::loss_and_grad_timed)).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Phase {
    /// Drawing the batch's rays from the training views (the caller's).
    Rays,
    /// Bins along the rays: even (jittered) ones, and the field's drawn
    /// from the proposal's weights.
    Sampling,
    /// Points along the rays to `(θ, φ, u)`.
    Spherical,
    /// The proposal network's densities and weights.
    Proposal,
    /// The field's hash encoding.
    EncodingForward,
    /// Density and colour MLPs (and the SH of the view directions).
    MlpForward,
    /// Volume rendering, the losses and their backward to σ and colour.
    Render,
    /// Colour and density MLPs backward, to the encoding's gradient.
    MlpBackward,
    /// The proposal loss and the proposal network's backward.
    ProposalBackward,
    /// Per-chunk largest weight per occupancy cell.
    OccupancyStatistic,
    /// Summing the chunks' gradients and losses in chunk order.
    Reduction,
    /// Scattering the encoding gradient into the table rows (field and
    /// proposal), level by level.
    TableBackward,
    /// Folding the cell maxima into the occupancy grid (the backend's).
    OccupancyUpdate,
    /// The optimiser step (the backend's).
    Adam,
}

impl Phase {
    pub const ALL: [Phase; 14] = [
        Phase::Rays,
        Phase::Sampling,
        Phase::Spherical,
        Phase::Proposal,
        Phase::EncodingForward,
        Phase::MlpForward,
        Phase::Render,
        Phase::MlpBackward,
        Phase::ProposalBackward,
        Phase::OccupancyStatistic,
        Phase::Reduction,
        Phase::TableBackward,
        Phase::OccupancyUpdate,
        Phase::Adam,
    ];

    pub fn name(self) -> &'static str {
        match self {
            Phase::Rays => "ray generation",
            Phase::Sampling => "sampling (bins, PDF draws)",
            Phase::Spherical => "spherical mapping",
            Phase::Proposal => "proposal forward",
            Phase::EncodingForward => "encoding forward",
            Phase::MlpForward => "MLP forward",
            Phase::Render => "compositing, losses, their backward",
            Phase::MlpBackward => "MLP backward",
            Phase::ProposalBackward => "proposal backward",
            Phase::OccupancyStatistic => "occupancy statistic",
            Phase::Reduction => "chunk reduction",
            Phase::TableBackward => "table-gradient accumulation",
            Phase::OccupancyUpdate => "occupancy update",
            Phase::Adam => "Adam",
        }
    }
}

/// Wall-clock seconds per [`Phase`] of one or more passes. The phases
/// inside the parallel chunk loop share its wall time in proportion to
/// the thread time each took.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct PhaseTimes {
    pub seconds: [f64; Phase::ALL.len()],
}

impl PhaseTimes {
    pub fn get(&self, phase: Phase) -> f64 {
        self.seconds[phase as usize]
    }

    pub fn total(&self) -> f64 {
        self.seconds.iter().sum()
    }

    /// Adds `seconds` to `phase`.
    pub fn add(&mut self, phase: Phase, seconds: f64) {
        self.seconds[phase as usize] += seconds;
    }
}

/// Thread time per phase within one chunk; a no-op unless started.
#[derive(Debug, Default)]
pub(super) struct PhaseClock {
    last: Option<std::time::Instant>,
    pub(super) seconds: [f64; Phase::ALL.len()],
}

impl PhaseClock {
    pub(super) fn start(&mut self, on: bool) {
        self.seconds = [0.0; Phase::ALL.len()];
        self.last = on.then(std::time::Instant::now);
    }

    /// Goes on timing after a pause, keeping the seconds so far.
    pub(super) fn resume(&mut self, on: bool) {
        self.last = on.then(std::time::Instant::now);
    }

    /// Charges the time since the last lap to `phase`.
    #[inline(always)]
    pub(super) fn lap(&mut self, phase: Phase) {
        if let Some(t) = self.last {
            let now = std::time::Instant::now();
            self.seconds[phase as usize] += (now - t).as_secs_f64();
            self.last = Some(now);
        }
    }
}
