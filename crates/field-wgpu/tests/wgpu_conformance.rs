#![allow(clippy::unwrap_used, clippy::expect_used)]
//! `WgpuBackend` through `newton_field::conformance`, the suite every
//! backend passes, against the CPU reference within
//! `Tolerance::DEVICE` (see there for each bound's reason): training,
//! rendering, snapshots, the hand-over of the optimiser both ways, edits
//! between steps, and errors. On lavapipe in CI.

mod common;

use newton_field::conformance::{self, Tolerance};
use newton_field_wgpu::{Gpu, WgpuBackend};

fn make() -> impl Fn() -> WgpuBackend {
    let gpu: Gpu = common::gpu();
    move || WgpuBackend::with_gpu(gpu.clone())
}

#[test]
fn wgpu_conformance_training() {
    conformance::training(&make(), &Tolerance::DEVICE);
}

#[test]
fn wgpu_conformance_rendering() {
    conformance::rendering(&make(), &Tolerance::DEVICE);
}

#[test]
fn wgpu_conformance_snapshots() {
    conformance::snapshots(&make(), &Tolerance::DEVICE);
}

#[test]
fn wgpu_conformance_hand_over() {
    conformance::hand_over(&make(), &Tolerance::DEVICE);
}

#[test]
fn wgpu_conformance_edits() {
    conformance::edits(&make(), &Tolerance::DEVICE);
}

#[test]
fn wgpu_conformance_errors() {
    conformance::errors(&make(), &Tolerance::DEVICE);
}
