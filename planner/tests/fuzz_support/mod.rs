//! What every `fuzz_*` test binary shares: a counting global allocator, the case count, and
//! [`bounded`], which runs one decode and holds it to the three properties the fuzz tests
//! check besides "never panics": it returns within [`time_bound`] of its input, its
//! allocations peak below [`alloc_bound`] of it, and it never hangs (a watchdog aborts the process
//! with the input [`HANG_MARGIN`] past its time bound, since a thread stuck in a loop cannot be stopped).
//!
//! The crates' `tests/fuzz_*.rs` include this file by path, so that every decoder is held to
//! the same bounds; it uses only `std` and `proptest`.
//!
//! `GRASP_FUZZ_CASES=N` sets the cases per property for a long run, and `GRASP_FUZZ_SEED=S`
//! another seed for the case generator; without them every run draws the same cases, so
//! that a test run is repeatable and a failure in CI fails the same way here.

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;
use std::collections::BTreeMap;
use std::io::Write as _;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Mutex, OnceLock, PoisonError};
use std::time::{Duration, Instant};

/// The longest one decode may take, even unoptimised on a busy machine: one second plus
/// 50 ns per input byte (20 MB/s, some fifty times slower than protobuf decoding runs in the
/// test profile), so that time follows the bytes actually present. A decoder that takes
/// longer is doing work out of proportion to its input.
#[must_use]
pub fn time_bound(input_len: usize) -> Duration {
    Duration::from_secs(1)
        + Duration::from_nanos(50).saturating_mul(input_len.try_into().unwrap_or(u32::MAX))
}

/// The case generator's seed when `GRASP_FUZZ_SEED` is unset.
const DEFAULT_SEED: u64 = 0x6772_6173_705f_667a;

/// A case still running this long past its [`time_bound`] is taken to hang.
pub const HANG_MARGIN: Duration = Duration::from_secs(15);

/// How much one decode may allocate (the peak of its live heap bytes over the start):
/// 64 MiB plus 64 bytes per input byte, so that memory follows the data actually present
/// and never a count the input merely claims.
#[must_use]
pub fn alloc_bound(input_len: usize) -> usize {
    (64 << 20) + 64 * input_len
}

/// Proptest's configuration for the fuzz properties: `default_cases` per property, or
/// `GRASP_FUZZ_CASES` when it is set, for a long run; a fixed seed, or `GRASP_FUZZ_SEED`.
/// Each file picks its default so that it reaches every generator branch many times and
/// still finishes within a few seconds in the test profile.
#[must_use]
pub fn config(default_cases: u32) -> proptest::test_runner::Config {
    proptest::test_runner::Config {
        cases: from_env("GRASP_FUZZ_CASES", "a number of cases", default_cases),
        rng_seed: proptest::test_runner::RngSeed::Fixed(from_env(
            "GRASP_FUZZ_SEED",
            "a 64-bit unsigned seed",
            DEFAULT_SEED,
        )),
        ..proptest::test_runner::Config::default()
    }
}

/// The number in environment variable `name`, or `default` when it is unset; a value that
/// is not `what` fails the test run.
fn from_env<T: std::str::FromStr>(name: &str, what: &str, default: T) -> T {
    match std::env::var(name) {
        Ok(v) => v
            .trim()
            .parse()
            .unwrap_or_else(|_| panic!("{name}={v:?} is not {what}")),
        Err(_) => default,
    }
}

/// Counts each thread's live heap bytes and their peak. Per thread, so that the tests a
/// binary runs in parallel (and proptest's own generation) do not count against each
/// other; the decoders under test are single-threaded.
struct Counting;

thread_local! {
    static LIVE: Cell<isize> = const { Cell::new(0) };
    static PEAK: Cell<isize> = const { Cell::new(0) };
}

fn grew(bytes: usize) {
    // `try_with` because a thread's last deallocations can run after its locals are gone.
    let _ = LIVE.try_with(|live| {
        let now = live.get() + bytes as isize;
        live.set(now);
        let _ = PEAK.try_with(|peak| peak.set(peak.get().max(now)));
    });
}

fn shrank(bytes: usize) {
    let _ = LIVE.try_with(|live| live.set(live.get() - bytes as isize));
}

#[allow(
    unsafe_code,
    reason = "a global allocator is an unsafe trait; this one only forwards to the system's"
)]
// SAFETY: every method forwards its arguments unchanged to `System`, which upholds the
// `GlobalAlloc` contract; the counting touches only const-initialised thread-locals, which
// never allocate.
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        // SAFETY: the caller's guarantees for `layout` are `System`'s requirements.
        let p = unsafe { System.alloc(layout) };
        if !p.is_null() {
            grew(layout.size());
        }
        p
    }

    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        // SAFETY: as for `alloc`.
        let p = unsafe { System.alloc_zeroed(layout) };
        if !p.is_null() {
            grew(layout.size());
        }
        p
    }

    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        // SAFETY: `ptr` came from this allocator, that is from `System`, with `layout`.
        unsafe { System.dealloc(ptr, layout) };
        shrank(layout.size());
    }

    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        // SAFETY: as for `dealloc`, and the caller guarantees `new_size` is valid.
        let p = unsafe { System.realloc(ptr, layout, new_size) };
        if !p.is_null() {
            if new_size >= layout.size() {
                grew(new_size - layout.size());
            } else {
                shrank(layout.size() - new_size);
            }
        }
        p
    }
}

#[global_allocator]
static ALLOCATOR: Counting = Counting;

/// A case in flight: when it is taken to hang, the decoder's name, and the start of its
/// input.
type Case = (Instant, String, Vec<u8>);

/// The cases in flight, for the watchdog.
struct InFlight {
    next: AtomicU64,
    cases: Mutex<BTreeMap<u64, Case>>,
}

/// Bytes of a hung case's input the watchdog prints.
const SHOWN_INPUT_BYTES: usize = 2048;

fn in_flight() -> &'static InFlight {
    static IN_FLIGHT: OnceLock<InFlight> = OnceLock::new();
    IN_FLIGHT.get_or_init(|| {
        std::thread::spawn(|| {
            loop {
                std::thread::sleep(Duration::from_millis(250));
                let cases = in_flight()
                    .cases
                    .lock()
                    .unwrap_or_else(PoisonError::into_inner);
                if let Some((what, input)) = cases.values().find_map(|(hung_at, what, input)| {
                    (Instant::now() > *hung_at).then_some((what, input))
                }) {
                    // Straight to stderr: the test harness captures `eprintln!` of threads
                    // spawned by a test, and would never print it once the process aborts.
                    let _ = writeln!(
                        std::io::stderr(),
                        "{what} has run {HANG_MARGIN:?} past its time bound on an input starting \"{}\"",
                        input.escape_ascii()
                    );
                    std::process::abort();
                }
            }
        });
        InFlight {
            next: AtomicU64::new(0),
            cases: Mutex::new(BTreeMap::new()),
        }
    })
}

/// Runs `decode` on `input` (what it is told to decode, for the bounds and for messages)
/// and asserts it returned within [`time_bound`]`(input.len())` and allocated at most
/// [`alloc_bound`]`(input.len())` at its peak. `what` names the decoder in messages.
pub fn bounded<T>(what: &str, input: &[u8], decode: impl FnOnce() -> T) -> T {
    let watch = in_flight();
    let id = watch.next.fetch_add(1, Ordering::Relaxed);
    let shown = input[..input.len().min(SHOWN_INPUT_BYTES)].to_vec();
    let time = time_bound(input.len());
    watch
        .cases
        .lock()
        .unwrap_or_else(PoisonError::into_inner)
        .insert(
            id,
            (Instant::now() + time + HANG_MARGIN, what.to_owned(), shown),
        );
    let base = LIVE.with(Cell::get);
    PEAK.with(|p| p.set(base));
    let start = Instant::now();
    let out = decode();
    let elapsed = start.elapsed();
    let peak = PEAK.with(Cell::get) - base;
    watch
        .cases
        .lock()
        .unwrap_or_else(PoisonError::into_inner)
        .remove(&id);
    assert!(
        elapsed < time,
        "{what} took {elapsed:?} on {} input bytes (bound {time:?})",
        input.len()
    );
    let bound = alloc_bound(input.len());
    assert!(
        peak <= bound as isize,
        "{what} allocated {peak} bytes at its peak on {} input bytes (bound {bound})",
        input.len()
    );
    out
}

/// Damage to a file: cut short, a byte changed, or bytes inserted.
#[allow(
    dead_code,
    reason = "the fuzz files that damage files use it; the others include it unused"
)]
#[derive(Debug, Clone)]
pub enum ByteEdit {
    Truncate(f64),
    Xor(f64, u8),
    Insert(f64, Vec<u8>),
}

/// One edit: cut short, a byte changed, or bytes inserted, at a fraction of the length.
#[allow(dead_code, reason = "used by the fuzz files that damage their input")]
pub fn byte_edit() -> impl proptest::strategy::Strategy<Value = ByteEdit> {
    use proptest::prelude::*;
    prop_oneof![
        (0.0..1.0f64).prop_map(ByteEdit::Truncate),
        (0.0..1.0f64, 1..=255u8).prop_map(|(at, x)| ByteEdit::Xor(at, x)),
        (0.0..1.0f64, prop::collection::vec(any::<u8>(), 1..8))
            .prop_map(|(at, b)| ByteEdit::Insert(at, b)),
    ]
}

#[allow(dead_code, reason = "used by the fuzz files that damage files")]
pub fn byte_edits() -> impl proptest::strategy::Strategy<Value = Vec<ByteEdit>> {
    use proptest::prelude::*;
    // Most files stay intact, so that the header's claims are what is tested.
    prop_oneof![3 => Just(Vec::new()), 1 => prop::collection::vec(byte_edit(), 1..3)]
}

#[allow(dead_code, reason = "used by the fuzz files that damage their input")]
pub fn damage(mut bytes: Vec<u8>, edits: &[ByteEdit]) -> Vec<u8> {
    let at = |f: f64, len: usize| ((len as f64 * f) as usize).min(len);
    for edit in edits {
        match edit {
            ByteEdit::Truncate(f) => bytes.truncate(at(*f, bytes.len())),
            ByteEdit::Xor(f, x) => {
                if !bytes.is_empty() {
                    let i = at(*f, bytes.len() - 1);
                    bytes[i] ^= x;
                }
            }
            ByteEdit::Insert(f, b) => {
                let i = at(*f, bytes.len());
                bytes.splice(i..i, b.iter().copied());
            }
        }
    }
    bytes
}
