//! Seeded mutation fuzzing of the decoders that read outside input.
//!
//! Each case takes one input of a target's corpus (real files and messages)
//! and applies a few mutations drawn from a counter-based generator keyed
//! by (seed, case): bit flips, interesting bytes, little-endian lengths set
//! to extremes, truncation, deleted, duplicated and spliced ranges. A case
//! is therefore reproducible from its seed and number alone
//! (`fuzz --target T --seed S --case N`). The decoder must return (an `Ok`
//! or an error, never a panic), within [`CASE_DEADLINE`], and must not ask
//! for one allocation larger than [`MAX_ALLOCATION`]: an allocation sized
//! by an untrusted length shows up as exactly that.

use std::alloc::{GlobalAlloc, Layout, System};
use std::sync::atomic::{AtomicU64, AtomicUsize, Ordering};
use std::sync::{mpsc, Arc};
use std::time::{Duration, Instant};

/// The largest single allocation a decoder may request while decoding an
/// input of at most a few megabytes.
pub const MAX_ALLOCATION: usize = 64 << 20;
/// A case taking longer is a hang.
pub const CASE_DEADLINE: Duration = Duration::from_secs(10);

/// The system allocator, remembering the largest request since
/// [`largest_allocation_since_reset`]. A binary that fuzzes installs it:
/// `#[global_allocator] static A: CountingAllocator = CountingAllocator;`.
pub struct CountingAllocator;

static LARGEST: AtomicUsize = AtomicUsize::new(0);

// SAFETY: every call forwards to `System` with the same arguments; the
// bookkeeping is a relaxed atomic max that allocates nothing.
unsafe impl GlobalAlloc for CountingAllocator {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        LARGEST.fetch_max(layout.size(), Ordering::Relaxed);
        // SAFETY: forwarded unchanged.
        unsafe { System.alloc(layout) }
    }
    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        LARGEST.fetch_max(layout.size(), Ordering::Relaxed);
        // SAFETY: forwarded unchanged.
        unsafe { System.alloc_zeroed(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        // SAFETY: forwarded unchanged.
        unsafe { System.dealloc(ptr, layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        LARGEST.fetch_max(new_size, Ordering::Relaxed);
        // SAFETY: forwarded unchanged.
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

/// The largest allocation requested since the last call (process-wide;
/// cases run one at a time). Zero when [`CountingAllocator`] is not installed.
pub fn largest_allocation_since_reset() -> usize {
    LARGEST.swap(0, Ordering::Relaxed)
}

/// SplitMix64 over a counter: the `i`-th number of stream `key`.
fn mix(key: u64, i: u64) -> u64 {
    let mut z = key.wrapping_add(i.wrapping_mul(0x9E37_79B9_7F4A_7C15));
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

struct Draw {
    key: u64,
    i: u64,
}

impl Draw {
    fn next(&mut self) -> u64 {
        self.i += 1;
        mix(self.key, self.i)
    }
    /// Uniform in `0..n` (`n > 0`).
    fn below(&mut self, n: usize) -> usize {
        (self.next() % n as u64) as usize
    }
}

/// The input of case `case` of `seed`: a corpus entry with 1 to 4 mutations.
pub fn mutate(corpus: &[Vec<u8>], seed: u64, case: u64) -> Vec<u8> {
    let mut d = Draw { key: mix(seed, case ^ 0x5EED), i: 0 };
    let mut b = corpus[d.below(corpus.len())].clone();
    for _ in 0..1 + d.below(4) {
        if b.is_empty() {
            b.push(d.next() as u8);
            continue;
        }
        let at = d.below(b.len());
        match d.below(8) {
            0 => b[at] ^= 1 << d.below(8),
            1 => b[at] = [0x00, 0x01, 0x7F, 0x80, 0xFF, b'\n', b'"', b'='][d.below(8)],
            2 => {
                // A little-endian u32 or u64 set to an extreme: lengths, sizes, counts.
                let v: u64 = [u64::MAX, u32::MAX as u64, 1 << 31, 1 << 40, 0, 0x7FFF_FFFF][d.below(6)];
                let width = if d.below(2) == 0 { 4 } else { 8 };
                for (k, byte) in v.to_le_bytes().iter().take(width).enumerate() {
                    if let Some(x) = b.get_mut(at + k) {
                        *x = *byte;
                    }
                }
            }
            3 => b.truncate(at),
            4 => {
                let n = 1 + d.below((b.len() - at).min(64));
                b.drain(at..at + n);
            }
            5 => {
                let n = 1 + d.below((b.len() - at).min(64));
                let copy = b[at..at + n].to_vec();
                let to = d.below(b.len());
                b.splice(to..to, copy);
            }
            6 => {
                // A range from another corpus entry (or this one) pasted over.
                let other = &corpus[d.below(corpus.len())];
                if !other.is_empty() {
                    let from = d.below(other.len());
                    let n = 1 + d.below((other.len() - from).min(256));
                    let end = (at + n).min(b.len());
                    b.splice(at..end, other[from..from + n].iter().copied());
                }
            }
            _ => b.insert(at, d.next() as u8),
        }
    }
    b
}

/// A decoder's call on one input: any `Result` it returns is fine, a panic
/// is not.
pub type Decode = Box<dyn Fn(&[u8]) + Send + Sync>;

/// A decoder under test: its name, the valid inputs mutations start from,
/// and the call.
pub struct Target {
    pub name: &'static str,
    pub corpus: Vec<Vec<u8>>,
    pub decode: Decode,
}

/// What one target's run found.
#[derive(Debug)]
pub struct Outcome {
    pub target: &'static str,
    pub cases: u64,
    pub elapsed: Duration,
    /// The first failing case: (case number, what happened).
    pub failure: Option<(u64, String)>,
}

/// Runs `target` on cases `first..first + cases` of `seed`, stopping early
/// at `budget`, on a worker thread watched for hangs.
pub fn run(target: Arc<Target>, seed: u64, first: u64, cases: u64, budget: Duration) -> Outcome {
    let started = Instant::now();
    let done = Arc::new(AtomicU64::new(0));
    let (tx, rx) = mpsc::channel::<(u64, String)>();
    let (t, d) = (Arc::clone(&target), Arc::clone(&done));
    let worker = std::thread::Builder::new().name(format!("fuzz-{}", target.name)).spawn(move || {
        let hook = std::panic::take_hook();
        std::panic::set_hook(Box::new(|_| {})); // panics are reported below, with their case
        for case in first..first + cases {
            if started.elapsed() > budget {
                break;
            }
            let input = mutate(&t.corpus, seed, case);
            largest_allocation_since_reset();
            let result = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| (t.decode)(&input)));
            let largest = largest_allocation_since_reset();
            let failure = match result {
                Err(p) => Some(format!(
                    "panicked: {}",
                    p.downcast_ref::<String>()
                        .cloned()
                        .or_else(|| p.downcast_ref::<&str>().map(|s| s.to_string()))
                        .unwrap_or_default()
                )),
                Ok(()) if largest > MAX_ALLOCATION => Some(format!(
                    "asked for one allocation of {largest} bytes decoding {} bytes (sized by an untrusted length?)",
                    input.len()
                )),
                Ok(()) => None,
            };
            d.store(case - first + 1, Ordering::Relaxed);
            if let Some(f) = failure {
                let _ = tx.send((case, f));
                break;
            }
        }
        std::panic::set_hook(hook);
    });
    let mut failure = None;
    if worker.is_ok() {
        let mut last = (0, Instant::now());
        loop {
            match rx.recv_timeout(Duration::from_millis(50)) {
                Ok(f) => {
                    failure = Some(f);
                    break;
                }
                Err(mpsc::RecvTimeoutError::Disconnected) => break,
                Err(mpsc::RecvTimeoutError::Timeout) => {
                    let n = done.load(Ordering::Relaxed);
                    if n != last.0 {
                        last = (n, Instant::now());
                    } else if last.1.elapsed() > CASE_DEADLINE {
                        // The worker is left behind; the process reports and ends.
                        failure = Some((first + n, format!("no answer after {CASE_DEADLINE:?} (a hang)")));
                        break;
                    }
                }
            }
        }
    } else {
        failure = Some((first, "cannot start a fuzz thread".into()));
    }
    Outcome { target: target.name, cases: done.load(Ordering::Relaxed), elapsed: started.elapsed(), failure }
}
