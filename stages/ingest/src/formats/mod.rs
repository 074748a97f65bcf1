//! The input formats, one module each, every one a [`Format`]: what a kind
//! of `[stages.ingest]` reads (its keys, its depth scale) and how it lists a
//! sequence into a [`Reader`]. [`of`] is the one place that maps a kind to
//! its format, so adding a format is a module here, a variant of
//! [`IngestKind`] and a line of [`of`]. [`parse`] holds the text parsing
//! they share; image decoding is the reader's.

mod folder;
mod icl;
pub(crate) mod mcap;
mod parse;
mod replica;
pub(crate) mod ros2;
pub(crate) mod ros2_live;
mod scannet;
mod tum;

use crate::config::{FilesInput, IngestConfig, IngestKind, Input, McapInput, CLOCK_KEYS, FILE_KEYS, FRAME_KEYS};
use crate::reader::{IngestError, Reader};
use std::path::Path;

/// Groups of `[stages.ingest]` keys (see `config`).
pub(crate) type KeyGroups = &'static [&'static [&'static str]];

/// One input format: what it reads and how it opens.
pub(crate) trait Format: Sync {
    /// Metres per unit of its 16-bit depth when `depth_scale` is not set.
    fn default_depth_scale(&self) -> f64;
    /// The `[stages.ingest]` keys it reads; any other set key is an error.
    fn keys(&self) -> KeyGroups;
    /// Lists the sequence `cfg` names (crop and resize are the reader's).
    fn open(&self, cfg: &IngestConfig) -> Result<Reader, IngestError>;
}

/// The format of `kind`.
pub(crate) fn of(kind: IngestKind) -> &'static dyn Format {
    match kind {
        IngestKind::Folder => &folder::FORMAT,
        IngestKind::Tum => &tum::Tum,
        IngestKind::Replica => &replica::FORMAT,
        IngestKind::Scannet => &scannet::FORMAT,
        IngestKind::IclNuim => &icl::FORMAT,
        IngestKind::Mcap => &mcap::Mcap,
        IngestKind::Ros2 => &ros2_live::Ros2Live,
    }
}

/// A data set folder whose frames carry no stamps (so it reads the virtual
/// clock's `rate_hz`), listed by `open(folder, intrinsics, depth_scale,
/// rate_hz)`.
pub(crate) struct FolderFormat {
    depth_scale: f64,
    open: OpenFolder,
}

/// `open(folder, intrinsics, depth_scale, rate_hz)`.
type OpenFolder = fn(&Path, Option<[f64; 4]>, f64, f64) -> Result<Reader, IngestError>;

impl Format for FolderFormat {
    fn default_depth_scale(&self) -> f64 {
        self.depth_scale
    }

    fn keys(&self) -> KeyGroups {
        &[FRAME_KEYS, FILE_KEYS, CLOCK_KEYS]
    }

    fn open(&self, cfg: &IngestConfig) -> Result<Reader, IngestError> {
        let f = files(cfg)?;
        (self.open)(&f.path, cfg.intrinsics, cfg.depth_scale, f.rate_hz)
    }
}

/// The folder and rate of a data set folder's config.
fn files(cfg: &IngestConfig) -> Result<&FilesInput, IngestError> {
    match &cfg.input {
        Input::Files(f) => Ok(f),
        _ => Err(IngestError::Config(format!(
            "kind {} reads a data set folder, but its settings are those of another input",
            cfg.kind().as_str()
        ))),
    }
}

/// The MCAP input of a recording's config.
fn mcap_input(cfg: &IngestConfig) -> Result<&McapInput, IngestError> {
    match &cfg.input {
        Input::Mcap(m) => Ok(m),
        _ => Err(IngestError::Config(format!(
            "kind {} reads an MCAP file or a bag, but its settings are those of another input",
            cfg.kind().as_str()
        ))),
    }
}
