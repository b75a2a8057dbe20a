//! The state the SLAM threads share and the messages between them (ORB-SLAM2 shares its `Map`,
//! the keyframe queues and the flags of `LocalMapping` / `LoopClosing` between its threads).
//!
//! - [`MapState`]: the map and its bookkeeping (culled keyframes with their pose relative to
//!   their spanning-tree parent, `T_c_parent`, so that `T_w_c = T_w_p · T_c_parent⁻¹` still
//!   gives their pose; recently created points; the keyframe count).
//! - [`Shared`]: the map state behind a `Mutex`, the coordination flags ([`MappingFlags`]:
//!   ORB-SLAM2's `mbAcceptKeyFrames`, `mbAbortBA`, the length of `mlNewKeyFrames`, and the
//!   count of loop corrections, `mnBigChangeIdx`), the gate that stops local mapping between
//!   two keyframes ([`Shared::stop_local_mapping`], ORB-SLAM2 `RequestStop` / `isStopped`), and
//!   the inbox of the loop-closing thread ([`Shared::loop_inbox`]).
//! - The messages: [`MapperMessage`] (tracking → local mapping, a [`NewKeyFrame`]),
//!   [`MappingTiming`] (local mapping → tracking), [`LoopMessage`] (local mapping → loop
//!   closing).
//!
//! **Lock order** everywhere: mapping gate, then map, then back end. A lock poisoned by a
//! panicking thread is reported as an error ([`Shared::lock`]) rather than a panic; readers
//! that only report ([`Shared::lock_for_reading`]) take the data anyway.
//!
//! This module imports none of the thread modules ([`crate::local_mapping`],
//! [`crate::loop_closing`], [`crate::system`]); they all import it.

use crate::contention::{DelayInjection, LockRole, LockWaits};
use crate::map::{KeyFrameId, Map, MapPointId};
use crate::{Result, SlamError};
use ssp_geometry::Se3;
use std::collections::BTreeMap;
use std::ops::{Deref, DerefMut};
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::mpsc::Sender;
use std::sync::{Mutex, MutexGuard, TryLockError};
use std::time::Instant;

/// Everything local mapping and tracking share: the map and its bookkeeping.
#[derive(Debug, Clone)]
pub struct MapState {
    /// Keyframes and map points.
    pub map: Map,
    /// Culled keyframes: their spanning-tree parent and pose relative to it (`T_c_parent`).
    pub culled: BTreeMap<KeyFrameId, (KeyFrameId, Se3)>,
    /// Recently created map points and the keyframe sequence number at their creation.
    pub recent_points: Vec<(MapPointId, u32)>,
    /// Keyframes created so far (the sequence number of the latest one).
    pub n_keyframes_created: u32,
}

impl MapState {
    /// An empty state around `map`.
    pub fn new(map: Map) -> Self {
        Self {
            map,
            culled: BTreeMap::new(),
            recent_points: Vec::new(),
            n_keyframes_created: 0,
        }
    }

    /// Camera → world pose of a keyframe, live or culled (through its parent chain).
    pub fn keyframe_T_w_c(&self, kf: KeyFrameId) -> Result<Se3> {
        let mut k = kf;
        let mut T_kf_k = Se3::identity();
        // Each step moves to the parent; the chain ends at a live keyframe.
        for _ in 0..=self.culled.len() {
            if let Ok(live) = self.map.keyframe(k) {
                return Ok(live.T_w_c().compose(&T_kf_k.inverse()));
            }
            let (parent, T_k_parent) = self.culled.get(&k).ok_or(SlamError::UnknownKeyFrame(k))?;
            T_kf_k = T_kf_k.compose(T_k_parent);
            k = *parent;
        }
        Err(SlamError::UnknownKeyFrame(kf))
    }

    /// The live keyframe that stands for `kf`: itself, or the first live ancestor of a culled
    /// keyframe; `None` if the chain is broken.
    pub fn live_keyframe(&self, kf: KeyFrameId) -> Option<KeyFrameId> {
        let mut k = kf;
        for _ in 0..=self.culled.len() {
            if self.map.keyframe(k).is_ok() {
                return Some(k);
            }
            k = self.culled.get(&k)?.0;
        }
        None
    }
}

/// Flags shared between tracking and the mapping thread (ORB-SLAM2's `mbAcceptKeyFrames`,
/// `mbAbortBA`, and the length of `mlNewKeyFrames`).
#[derive(Debug)]
pub struct MappingFlags {
    /// Local mapping is idle and accepts keyframes.
    pub accept_keyframes: AtomicBool,
    /// Stop the running bundle adjustment.
    pub abort_ba: AtomicBool,
    /// Keyframes sent and not yet taken up by the mapper (ORB-SLAM2 `KeyframesInQueue`).
    pub queued: AtomicUsize,
    /// Map corrections made by the loop-closing thread so far (loop corrections and global-BA
    /// merges; ORB-SLAM2's `mnBigChangeIdx`): the tracker re-reads its last frame's pose from
    /// its reference keyframe when this changes.
    pub corrections: AtomicUsize,
}

impl Default for MappingFlags {
    fn default() -> Self {
        Self {
            accept_keyframes: AtomicBool::new(true),
            abort_ba: AtomicBool::new(false),
            queued: AtomicUsize::new(0),
            corrections: AtomicUsize::new(0),
        }
    }
}

/// The shared part of the system.
#[derive(Debug)]
pub struct Shared {
    /// The map and its bookkeeping.
    pub state: Mutex<MapState>,
    /// Coordination flags.
    pub flags: MappingFlags,
    /// Held by the mapping thread while it processes a keyframe; whoever else holds it keeps
    /// local mapping stopped between two keyframes (ORB-SLAM2 `RequestStop` / `isStopped`, see
    /// [`Shared::stop_local_mapping`]).
    pub(crate) mapping_gate: Mutex<()>,
    /// Where the mapping thread hands each finished keyframe: the loop-closing thread's inbox
    /// ([`crate::loop_closing::LoopClosingThread`]), when there is one.
    pub loop_inbox: Mutex<Option<Sender<LoopMessage>>>,
    /// Who holds the map lock and who waited for it ([`crate::contention`]).
    pub lock_waits: LockWaits,
    /// Injected delays (the concurrency tests' debug option), if any.
    pub inject: Option<DelayInjection>,
}

/// The map lock, held by one role (see [`Shared::lock_as`]); dereferences to the [`MapState`].
pub struct MapGuard<'a> {
    guard: MutexGuard<'a, MapState>,
    waits: &'a LockWaits,
}

impl Deref for MapGuard<'_> {
    type Target = MapState;
    fn deref(&self) -> &MapState {
        &self.guard
    }
}

impl DerefMut for MapGuard<'_> {
    fn deref_mut(&mut self) -> &mut MapState {
        &mut self.guard
    }
}

impl Drop for MapGuard<'_> {
    fn drop(&mut self) {
        // Before the mutex itself is released (the guard field drops after this body).
        self.waits.released();
    }
}

impl Shared {
    /// Shared state around `map`.
    pub fn new(map: Map) -> Self {
        Self {
            state: Mutex::new(MapState::new(map)),
            flags: MappingFlags::default(),
            mapping_gate: Mutex::new(()),
            loop_inbox: Mutex::new(None),
            lock_waits: LockWaits::default(),
            inject: None,
        }
    }

    /// Shared state around `map` with delays injected at the lock and the thread hand-overs
    /// ([`crate::contention`]).
    pub fn with_delays(map: Map, inject: Option<DelayInjection>) -> Self {
        Self {
            inject,
            ..Self::new(map)
        }
    }

    /// An injection point of the delays, if any are injected.
    pub fn pause(&self) {
        crate::contention::pause(self.inject.as_ref());
    }

    /// Stops local mapping (ORB-SLAM2 `RequestStop` + wait for `isStopped`): raises the abort
    /// flag of a running local BA and waits until the keyframe being processed is finished;
    /// the mapping thread takes no other keyframe while the guard lives. Lock order: this
    /// gate before the map lock. Without a mapping thread it returns at once.
    pub fn stop_local_mapping(&self) -> MutexGuard<'_, ()> {
        self.pause();
        self.flags.abort_ba.store(true, Ordering::SeqCst);
        // The gate guards no data: a poisoned gate is still a valid gate.
        self.mapping_gate
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner)
    }

    /// Hands a finished keyframe to the loop-closing thread, if one is attached.
    pub(crate) fn hand_to_loop_closing(&self, kf: KeyFrameId) {
        self.pause();
        let inbox = self
            .loop_inbox
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner);
        if let Some(tx) = inbox.as_ref() {
            // A stopped loop closer reports its own error to the tracker.
            let _ = tx.send(LoopMessage::KeyFrame(kf));
        }
    }

    /// Locks the map for `role`; a lock poisoned by a panic of the other thread is an error.
    /// A contended acquisition is timed and charged to `role` and the holder it waited for
    /// ([`Shared::lock_waits`]).
    pub fn lock_as(&self, role: LockRole) -> Result<MapGuard<'_>> {
        self.acquire(role).map_err(|_| {
            SlamError::LocalMapping("the map lock is poisoned: a SLAM thread panicked".into())
        })
    }

    /// Locks the map for reading even if poisoned (the data of a panicked writer is still
    /// structurally valid: every map edit leaves the arenas consistent before it can fail).
    pub fn lock_for_reading(&self) -> MapGuard<'_> {
        match self.acquire(LockRole::Report) {
            Ok(g) => g,
            Err(poisoned) => {
                self.lock_waits.held_by(LockRole::Report);
                MapGuard {
                    guard: poisoned.into_inner(),
                    waits: &self.lock_waits,
                }
            }
        }
    }

    /// The acquisition behind [`Shared::lock_as`] (with the injection points around it).
    fn acquire(
        &self,
        role: LockRole,
    ) -> std::result::Result<MapGuard<'_>, std::sync::PoisonError<MutexGuard<'_, MapState>>> {
        self.pause();
        let guard = match self.state.try_lock() {
            Ok(g) => g,
            Err(TryLockError::Poisoned(p)) => return Err(p),
            Err(TryLockError::WouldBlock) => {
                let holder = self.lock_waits.holder();
                let t = Instant::now();
                let g = self.state.lock()?;
                self.lock_waits.record(role, holder, t.elapsed());
                g
            }
        };
        self.lock_waits.held_by(role);
        self.pause();
        Ok(MapGuard {
            guard,
            waits: &self.lock_waits,
        })
    }
}

/// Milliseconds spent by local mapping on one keyframe.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct MappingTiming {
    /// Insertion, culling, triangulation, fusion, keyframe culling.
    pub local_map_ms: f64,
    /// Local bundle adjustment.
    pub local_ba_ms: f64,
}

/// A keyframe handed to local mapping.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct NewKeyFrame {
    /// The keyframe.
    pub kf: KeyFrameId,
    /// Its creation sequence number ([`MapState::n_keyframes_created`] right after it).
    pub seq: u32,
    /// Index of the input frame it was made from.
    pub frame: usize,
}

/// Messages to the mapping thread.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum MapperMessage {
    /// Process a new keyframe.
    KeyFrame(NewKeyFrame),
    /// Finish the queue and stop.
    Stop,
}

/// Messages to the loop-closing thread.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LoopMessage {
    /// A keyframe local mapping has finished.
    KeyFrame(KeyFrameId),
    /// Finish the queue, wait for the running global BA (and its merge), stop.
    Stop,
}

/// Milliseconds since `t`.
pub fn ms_since(t: Instant) -> f64 {
    t.elapsed().as_secs_f64() * 1e3
}
