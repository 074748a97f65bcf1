//! What the NEWTON tools share: the seeded mutation fuzzer ([`fuzz`]) and
//! the decoders it is run on ([`fuzz_targets`]), used by the `fuzz` command
//! for long runs and by `tools/tests/fuzz.rs` in CI, and the statistics and
//! tables of the `experiment` command ([`experiment`]).

pub mod experiment;
pub mod fuzz;
pub mod fuzz_targets;
