//! Every message schema and topic name of the NEWTON dataflow, and nothing else.
//!
//! This crate owns the wire: the `.proto` files under `proto/` (compiled at
//! build time by protox + prost, no system `protoc`), the topic table
//! ([`topics`]) that is the only place a key like `newton/<run>/ingest/frames`
//! is spelled, and strict decoding ([`codec`]) that names the topic and
//! sequence number of any malformed message. It knows nothing about zenoh,
//! MCAP or the algorithms that fill the messages.

pub mod codec;
pub mod foxglove_msgs;
pub mod geometry;
pub mod topics;

/// Generated protobuf types of package `newton`. Their docs are the
/// `.proto` comments, which name keys like `newton/<run>/...` as plain text.
#[allow(clippy::all, rustdoc::invalid_html_tags)]
pub mod pb {
    include!(concat!(env!("OUT_DIR"), "/newton.rs"));
}

/// Generated protobuf types of Foxglove's well-known schemas.
#[allow(clippy::all, rustdoc::invalid_html_tags)]
pub mod foxglove {
    include!(concat!(env!("OUT_DIR"), "/foxglove.rs"));
}

pub use codec::{decode, encode, DecodeError, Message};
pub use topics::Topic;

/// Version written in every `Header.schema_version`; decoding rejects others.
/// Bump it (and the golden bytes in `tests/golden.rs`) on a breaking change.
pub const SCHEMA_VERSION: u32 = 1;

/// Encoded `google.protobuf.FileDescriptorSet` holding every schema above,
/// with their imports, as MCAP's `protobuf` schema encoding expects.
pub fn file_descriptor_set() -> &'static [u8] {
    include_bytes!(concat!(env!("OUT_DIR"), "/descriptors.bin"))
}

impl pb::Pose {
    /// The pose as `[tx, ty, tz, qx, qy, qz, qw]` (TUM order).
    pub fn to_array(&self) -> [f64; 7] {
        [self.tx, self.ty, self.tz, self.qx, self.qy, self.qz, self.qw]
    }

    /// A pose from `[tx, ty, tz, qx, qy, qz, qw]` (TUM order).
    pub fn from_array(v: [f64; 7]) -> pb::Pose {
        pb::Pose { tx: v[0], ty: v[1], tz: v[2], qx: v[3], qy: v[4], qz: v[5], qw: v[6] }
    }
}
