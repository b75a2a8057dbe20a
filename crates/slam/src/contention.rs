//! Contention between the SLAM threads: who waited for the map lock, for how long and behind
//! whom ([`LockWaits`]), and the injected delays of the concurrency tests ([`DelayInjection`]).
//!
//! **Lock waits.** Every taker of the map lock names its role ([`LockRole`]). A taker first
//! tries the lock; only when that fails does it read which role holds it (an atomic written
//! by every holder right after it got the lock) and time its blocking wait. The wait is
//! charged to the pair (waiter, holder seen at the start of the wait): `count`, total and
//! maximum milliseconds. An uncontended lock costs one `try_lock`; the holder read is a
//! snapshot (the holder may change during a long wait: the wait is charged to the first).
//!
//! **Delay injection** (a debug option: `ssp run --inject-delays MAX_MS`): at each injection
//! point a thread sleeps, with probability ½, a time drawn uniformly from [0, MAX_MS]. The
//! points are around every acquisition of the map lock (before it, which reorders the
//! threads' arrivals, and right after it, which holds the lock longer), where local mapping
//! stops for a loop correction, between two keyframes of the mapper and before a global BA
//! merges. Each thread draws from its own generator, seeded with `seed ⊕ h(thread name)`
//! (FNV-1a of the name), so a run's delays depend on the seed and on the schedule only through
//! the order of a thread's own points. The delays widen every window in which one thread sees
//! another's half-done work; a run with them must end as one without them: no deadlock, no
//! panic, a complete trajectory.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::cell::RefCell;
use std::collections::BTreeMap;
use std::sync::atomic::{AtomicU8, Ordering};
use std::sync::Mutex;
use std::time::Duration;

/// Which part of the system takes (or waits for) the map lock.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, serde::Serialize)]
#[serde(rename_all = "snake_case")]
#[repr(u8)]
pub enum LockRole {
    /// No holder recorded (the lock was released between the failed try and the read).
    None = 0,
    /// Tracking of a frame.
    Tracking = 1,
    /// Local mapping (triangulation, fusion, the BA's copy and update, culling).
    LocalMapping = 2,
    /// Loop detection and geometric verification.
    LoopDetection = 3,
    /// Loop correction (essential graph, loop fusion).
    LoopCorrection = 4,
    /// The merge of a background global BA.
    GlobalBaMerge = 5,
    /// Reports and accessors of the system (trajectory, map access, shutdown).
    Report = 6,
}

impl LockRole {
    fn from_u8(v: u8) -> Self {
        match v {
            1 => Self::Tracking,
            2 => Self::LocalMapping,
            3 => Self::LoopDetection,
            4 => Self::LoopCorrection,
            5 => Self::GlobalBaMerge,
            6 => Self::Report,
            _ => Self::None,
        }
    }
}

/// The waits of one role behind another.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct LockWait {
    /// Who waited.
    pub waiter: LockRole,
    /// Who held the lock when the wait began.
    pub holder: LockRole,
    /// Contended acquisitions.
    pub count: u64,
    /// Total time waited (ms).
    pub total_ms: f64,
    /// Longest single wait (ms).
    pub max_ms: f64,
}

/// The holder of the map lock and the waits so far (see the module doc).
#[derive(Debug, Default)]
pub struct LockWaits {
    holder: AtomicU8,
    waits: Mutex<BTreeMap<(LockRole, LockRole), LockWait>>,
}

impl LockWaits {
    /// Records that `role` now holds the lock.
    pub fn held_by(&self, role: LockRole) {
        self.holder.store(role as u8, Ordering::SeqCst);
    }

    /// Records that the lock was released.
    pub fn released(&self) {
        self.holder.store(LockRole::None as u8, Ordering::SeqCst);
    }

    /// The role holding the lock now (a snapshot).
    pub fn holder(&self) -> LockRole {
        LockRole::from_u8(self.holder.load(Ordering::SeqCst))
    }

    /// Charges a wait of `waited` to (`waiter`, `holder`).
    pub fn record(&self, waiter: LockRole, holder: LockRole, waited: Duration) {
        let ms = waited.as_secs_f64() * 1e3;
        let mut w = self
            .waits
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner);
        let e = w.entry((waiter, holder)).or_insert(LockWait {
            waiter,
            holder,
            count: 0,
            total_ms: 0.0,
            max_ms: 0.0,
        });
        e.count += 1;
        e.total_ms += ms;
        e.max_ms = e.max_ms.max(ms);
    }

    /// Every (waiter, holder) pair that waited, in role order.
    pub fn report(&self) -> Vec<LockWait> {
        self.waits
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner)
            .values()
            .copied()
            .collect()
    }
}

/// Injected delays (see the module doc): the longest delay and the seed.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DelayInjection {
    /// Longest delay (ms); each point sleeps U(0, max_ms) with probability ½.
    pub max_ms: f64,
    /// Seed of the threads' generators.
    pub seed: u64,
}

thread_local! {
    /// This thread's generator for the injected delays, made at its first point.
    static DELAY_RNG: RefCell<Option<ChaCha8Rng>> = const { RefCell::new(None) };
}

/// FNV-1a 64 of a string (the thread-name part of a generator's seed).
fn fnv1a(s: &str) -> u64 {
    s.bytes().fold(0xcbf2_9ce4_8422_2325, |h, b| {
        (h ^ u64::from(b)).wrapping_mul(0x0000_0100_0000_01b3)
    })
}

impl DelayInjection {
    /// One injection point: maybe sleeps (see the module doc).
    pub fn pause(&self) {
        if self.max_ms <= 0.0 || !self.max_ms.is_finite() {
            return;
        }
        let ms = DELAY_RNG.with(|cell| {
            let mut slot = cell.borrow_mut();
            let rng = slot.get_or_insert_with(|| {
                let name = std::thread::current().name().unwrap_or("").to_owned();
                ChaCha8Rng::seed_from_u64(self.seed ^ fnv1a(&name))
            });
            if rng.random_bool(0.5) {
                rng.random_range(0.0..=self.max_ms)
            } else {
                0.0
            }
        });
        if ms > 0.0 {
            std::thread::sleep(Duration::from_secs_f64(ms * 1e-3));
        }
    }
}

/// Injection point for an optional injection (a no-op without one).
pub fn pause(inject: Option<&DelayInjection>) {
    if let Some(d) = inject {
        d.pause();
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::time::Instant;

    #[test]
    fn waits_are_charged_to_the_pair_and_summed() {
        let w = LockWaits::default();
        assert_eq!(w.holder(), LockRole::None);
        w.held_by(LockRole::LoopDetection);
        assert_eq!(w.holder(), LockRole::LoopDetection);
        w.record(
            LockRole::Tracking,
            LockRole::LoopDetection,
            Duration::from_millis(3),
        );
        w.record(
            LockRole::Tracking,
            LockRole::LoopDetection,
            Duration::from_millis(5),
        );
        w.record(
            LockRole::Tracking,
            LockRole::LocalMapping,
            Duration::from_millis(1),
        );
        w.released();
        assert_eq!(w.holder(), LockRole::None);
        let r = w.report();
        assert_eq!(r.len(), 2);
        // Role order: local mapping (2) before loop detection (3).
        assert_eq!(r[0].holder, LockRole::LocalMapping);
        assert_eq!(r[1].count, 2);
        assert!((r[1].total_ms - 8.0).abs() < 1e-9 && (r[1].max_ms - 5.0).abs() < 1e-9);
    }

    #[test]
    fn delays_are_bounded_and_repeat_per_thread_name() {
        let d = DelayInjection {
            max_ms: 2.0,
            seed: 7,
        };
        let run = || {
            std::thread::Builder::new()
                .name("delay-test".into())
                .spawn(move || {
                    let t = Instant::now();
                    for _ in 0..20 {
                        d.pause();
                    }
                    t.elapsed()
                })
                .unwrap()
                .join()
                .unwrap()
        };
        let (a, b) = (run(), run());
        // 20 points, at most 2 ms each (plus the scheduler's slack).
        assert!(a < Duration::from_millis(200), "{a:?}");
        // Half the points sleep about 1 ms on average: some sleep happened.
        assert!(a > Duration::from_millis(2), "{a:?}");
        // Same seed and name: the same draws (the sleeps differ only by the scheduler).
        assert!(
            (a.as_secs_f64() - b.as_secs_f64()).abs() < 0.05,
            "{a:?} {b:?}"
        );
        // No injection: nothing.
        let t = Instant::now();
        pause(None);
        DelayInjection {
            max_ms: 0.0,
            seed: 1,
        }
        .pause();
        assert!(t.elapsed() < Duration::from_millis(5));
    }
}
