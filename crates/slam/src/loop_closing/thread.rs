//! The loop-closing thread (ORB-SLAM2 `LoopClosing::Run`) and the background global BA.
//!
//! **Threads** ([`LoopClosingThread`], the default mode of [`crate::System`], after ORB-SLAM2's
//! `LoopClosing::Run`): loop closing runs in its own thread, fed by the local mapping thread
//! with each keyframe it has finished ([`crate::shared::Shared::loop_inbox`]). The keyframe's
//! bag of words is computed outside the map lock, detection runs under it, then each
//! candidate's geometric verification under a lock of its own (tracking and local mapping wait
//! at most for one of these steps: our map has a single lock, where ORB-SLAM2 lets tracking
//! run beside loop detection). A verified loop first
//! aborts and joins a running global BA (ORB-SLAM2 `mbStopGBA`), then stops local mapping
//! between two keyframes (`RequestStop` / `isStopped`:
//! [`crate::shared::Shared::stop_local_mapping`], which also aborts its running local
//! BA), and is corrected under the map lock (tracking waits, then re-reads its last frame's pose
//! from its reference keyframe, ORB-SLAM2 `UpdateLastFrame`). The **global BA** then runs on a
//! snapshot of every keyframe and point ([`GlobalBaJob`]) in a thread of its own, without any
//! lock, and is merged with local mapping stopped ([`merge_global_ba`]: snapshot keyframes take
//! their optimised pose, keyframes created meanwhile are corrected through the spanning tree,
//! `T_c_w,corr = T_c_w · T_w_p · T_p_w,corr`; snapshot points take their optimised position,
//! other points move with their reference keyframe). Its result is reported in
//! [`BackEnd::global_ba_reports`]. [`crate::System::shutdown`] drains the queue, waits for the
//! running global BA and its merge, and joins the threads; errors and panics of either thread
//! become [`SlamError::LoopClosing`] on the tracker's next call. In the deterministic mode
//! ([`crate::SlamConfig::deterministic`]) everything runs inline after local mapping, global BA
//! included, in the same order as before the thread existed (bit-identical trajectories).

use super::global_ba::{merge_global_ba, GlobalBaJob, GlobalBaMerge, GlobalBaReport};
use super::BackEnd;
use crate::contention::LockRole;
use crate::map::KeyFrameId;
use crate::place_recognition::bag_of_words;
use crate::shared::{LoopMessage, Shared};
use crate::{Result, SlamError};
use ssp_geometry::StereoRig;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc::{self, Receiver, Sender};
use std::sync::{Arc, Mutex, MutexGuard};
use std::thread::JoinHandle;
use std::time::Instant;

/// Loop closing in its own thread (ORB-SLAM2's `LoopClosing::Run`), fed by local mapping
/// through [`Shared::loop_inbox`]. Per keyframe it computes the bag of words outside the map
/// lock, detects under it and verifies each candidate under a lock of its own (tracking and
/// local mapping wait at most for one step); on a loop it aborts a running
/// global BA and joins it, stops local mapping ([`Shared::stop_local_mapping`]), corrects the
/// loop under the map lock (tracking waits), and starts a global BA on a snapshot in a thread
/// of its own, which merges its result through the spanning tree ([`merge_global_ba`]) with
/// local mapping stopped. Lock order everywhere: mapping gate, map, back end.
pub struct LoopClosingThread {
    inbox: Sender<LoopMessage>,
    stop_gba: Arc<AtomicBool>,
    back_end: Arc<Mutex<BackEnd>>,
    handle: Option<JoinHandle<Result<()>>>,
}

impl LoopClosingThread {
    /// Starts the thread around `back_end` and attaches its inbox to `shared` (the mapping
    /// thread then hands it every keyframe it finishes).
    pub fn spawn(shared: Arc<Shared>, back_end: BackEnd, rig: StereoRig) -> Result<Self> {
        let (inbox, rx) = mpsc::channel();
        let stop_gba = Arc::new(AtomicBool::new(false));
        let back_end = Arc::new(Mutex::new(back_end));
        let (sh, be, stop) = (
            Arc::clone(&shared),
            Arc::clone(&back_end),
            Arc::clone(&stop_gba),
        );
        let handle = std::thread::Builder::new()
            .name("ssp-loop-closing".into())
            .spawn(move || run_loop_closing(&sh, &be, &rig, &rx, &stop))
            .map_err(|e| SlamError::LoopClosing(format!("cannot start the thread: {e}")))?;
        *shared
            .loop_inbox
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner) = Some(inbox.clone());
        Ok(Self {
            inbox,
            stop_gba,
            back_end,
            handle: Some(handle),
        })
    }

    /// Queues a keyframe (normally local mapping does it); `false` if the thread is gone.
    #[cfg_attr(not(feature = "testing"), allow(dead_code))] // used by the integration tests
    pub fn send(&self, kf: KeyFrameId) -> bool {
        self.inbox.send(LoopMessage::KeyFrame(kf)).is_ok()
    }

    /// The back end, locked. Do not take the map lock while holding it (lock order: map
    /// first).
    pub fn back_end(&self) -> Result<MutexGuard<'_, BackEnd>> {
        lock_back_end(&self.back_end)
    }

    /// The back end, locked even if a panicking thread poisoned the lock (for reports).
    pub fn back_end_for_reading(&self) -> MutexGuard<'_, BackEnd> {
        self.back_end
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner)
    }

    /// The thread's error if it has stopped (it only stops on an error or a panic before
    /// [`LoopClosingThread::finish`]).
    pub fn check(&mut self) -> Result<()> {
        if !self.handle.as_ref().is_some_and(JoinHandle::is_finished) {
            return Ok(());
        }
        Err(match self.handle.take().map(JoinHandle::join) {
            Some(Ok(Err(e))) => loop_error(e),
            Some(Err(_)) => SlamError::LoopClosing("the loop-closing thread panicked".into()),
            Some(Ok(Ok(()))) | None => {
                SlamError::LoopClosing("the loop-closing thread has stopped".into())
            }
        })
    }

    /// Processes every queued keyframe, waits for the running global BA and its merge, joins
    /// the thread and returns the back end (with its loops and reports).
    pub fn finish(mut self, shared: &Shared) -> Result<BackEnd> {
        *shared
            .loop_inbox
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner) = None;
        // A send error means the thread is gone; join tells why.
        let _ = self.inbox.send(LoopMessage::Stop);
        let result = self.handle.take().map(JoinHandle::join);
        match result {
            Some(Ok(Ok(()))) | None => {}
            Some(Ok(Err(e))) => return Err(loop_error(e)),
            Some(Err(_)) => {
                return Err(SlamError::LoopClosing(
                    "the loop-closing thread panicked".into(),
                ))
            }
        }
        let back_end = Arc::clone(&self.back_end);
        // The thread (and the global BA it joined) has ended: ours is the last other copy.
        drop(self);
        match Arc::try_unwrap(back_end) {
            Ok(m) => m
                .into_inner()
                .map_err(|_| SlamError::LoopClosing("the back end lock is poisoned".into())),
            Err(_) => Err(SlamError::LoopClosing(
                "the back end is still shared after the thread ended".into(),
            )),
        }
    }
}

impl Drop for LoopClosingThread {
    /// Stops the thread without waiting for the global BA (it is aborted, nothing merged).
    fn drop(&mut self) {
        self.stop_gba.store(true, Ordering::SeqCst);
        let _ = self.inbox.send(LoopMessage::Stop);
        if let Some(h) = self.handle.take() {
            let _ = h.join();
        }
    }
}

/// A loop-closing error as [`SlamError::LoopClosing`] (kept as is if it already is one).
fn loop_error(e: SlamError) -> SlamError {
    match e {
        SlamError::LoopClosing(_) => e,
        other => SlamError::LoopClosing(other.to_string()),
    }
}

fn lock_back_end(b: &Mutex<BackEnd>) -> Result<MutexGuard<'_, BackEnd>> {
    b.lock().map_err(|_| {
        SlamError::LoopClosing("the back end lock is poisoned: a SLAM thread panicked".into())
    })
}

/// The body of the loop-closing thread, see [`LoopClosingThread`].
fn run_loop_closing(
    shared: &Arc<Shared>,
    back_end: &Arc<Mutex<BackEnd>>,
    rig: &StereoRig,
    inbox: &Receiver<LoopMessage>,
    stop_gba: &Arc<AtomicBool>,
) -> Result<()> {
    let mut gba: Option<JoinHandle<Result<()>>> = None;
    while let Ok(LoopMessage::KeyFrame(kf)) = inbox.recv() {
        let t = Instant::now();
        // The bag of words (the vocabulary descent, the costliest part of detection) from a
        // copy of the keyframe's descriptors, outside the map lock: tracking does not wait
        // for it.
        let todo = {
            let b = lock_back_end(back_end)?;
            (!b.closer.places.has(kf)).then(|| b.closer.places.shared_vocabulary())
        };
        if let Some(vocabulary) = todo {
            let descriptors = {
                let st = shared.lock_as(LockRole::LoopDetection)?;
                st.map
                    .keyframe(kf)
                    .ok()
                    .map(|k| k.features.descriptors.clone())
            };
            if let Some(d) = descriptors {
                let bow = bag_of_words(&vocabulary, &d)?;
                lock_back_end(back_end)?.closer.places.set(kf, bow);
            }
        }
        // Detection under the map lock, then each candidate's verification under its own:
        // tracking waits at most for one step, not for the whole verification.
        let candidates = {
            let st = shared.lock_as(LockRole::LoopDetection)?;
            let mut b = lock_back_end(back_end)?;
            b.closer.detect_candidates(&st.map, kf)?
        };
        let mut found = None;
        for c in candidates {
            let st = shared.lock_as(LockRole::LoopDetection)?;
            let mut b = lock_back_end(back_end)?;
            found = b.closer.verify_candidate(&st.map, rig, kf, c)?;
            if found.is_some() {
                break;
            }
        }
        if let Some(found) = found {
            // ORB-SLAM2 `CorrectLoop`: stop a running global BA, then local mapping.
            if let Some(h) = gba.take() {
                stop_gba.store(true, Ordering::SeqCst);
                join_gba(h)?;
            }
            stop_gba.store(false, Ordering::SeqCst);
            let _stopped = shared.stop_local_mapping();
            let mut st = shared.lock_as(LockRole::LoopCorrection)?;
            let mut b = lock_back_end(back_end)?;
            // Local mapping may have culled either keyframe since the verification.
            if st.map.keyframe(kf).is_ok() && st.map.keyframe(found.loop_kf).is_ok() {
                b.closer.close(&mut st.map, rig, kf, found, false)?;
                shared.flags.corrections.fetch_add(1, Ordering::SeqCst);
                let iterations = b.closer.options.global_ba_iterations;
                if iterations > 0 {
                    if let Some(job) = GlobalBaJob::prepare(&st.map, rig)? {
                        let (sh, be, stop) = (
                            Arc::clone(shared),
                            Arc::clone(back_end),
                            Arc::clone(stop_gba),
                        );
                        let h = std::thread::Builder::new()
                            .name("ssp-global-ba".into())
                            .spawn(move || run_global_ba(&sh, &be, job, iterations, kf, &stop))
                            .map_err(|e| {
                                SlamError::LoopClosing(format!("cannot start the global BA: {e}"))
                            })?;
                        gba = Some(h);
                    }
                }
            }
        }
        lock_back_end(back_end)?.loop_ms += t.elapsed().as_secs_f64() * 1e3;
    }
    if let Some(h) = gba.take() {
        join_gba(h)?;
    }
    Ok(())
}

fn join_gba(h: JoinHandle<Result<()>>) -> Result<()> {
    match h.join() {
        Ok(r) => r,
        Err(_) => Err(SlamError::LoopClosing(
            "the global BA thread panicked".into(),
        )),
    }
}

/// The background global BA of the loop closed at `loop_kf`: optimise the snapshot without any
/// lock, then (unless aborted) merge it with local mapping stopped and the map locked.
fn run_global_ba(
    shared: &Shared,
    back_end: &Mutex<BackEnd>,
    mut job: GlobalBaJob,
    iterations: usize,
    loop_kf: KeyFrameId,
    stop: &AtomicBool,
) -> Result<()> {
    let t = Instant::now();
    let (keyframes, points) = job.size();
    let ba = job.solve(iterations, stop)?;
    let mut report = GlobalBaReport {
        loop_kf: loop_kf.0,
        keyframes,
        points,
        iterations: ba.iterations,
        initial_cost: ba.initial_cost,
        final_cost: ba.final_cost,
        aborted: true,
        merge: GlobalBaMerge::default(),
        ms: 0.0,
    };
    if !stop.load(Ordering::SeqCst) {
        let result = job.result()?;
        shared.pause();
        let _stopped = shared.stop_local_mapping();
        let mut st = shared.lock_as(LockRole::GlobalBaMerge)?;
        if !stop.load(Ordering::SeqCst) {
            report.merge = merge_global_ba(&mut st.map, &result)?;
            report.aborted = false;
            shared.flags.corrections.fetch_add(1, Ordering::SeqCst);
        }
        report.ms = t.elapsed().as_secs_f64() * 1e3;
        lock_back_end(back_end)?.global_ba.push(report);
        return Ok(());
    }
    report.ms = t.elapsed().as_secs_f64() * 1e3;
    lock_back_end(back_end)?.global_ba.push(report);
    tracing::info!("global BA after the loop at {loop_kf:?}: aborted by a newer loop");
    Ok(())
}
