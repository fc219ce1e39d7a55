//! The reader thread between a decoded stream and the pipeline. It owns three frame buffers
//! (one being decoded, one ready, one being preprocessed), so that nothing is allocated per
//! frame once they have grown to the frame size, and it applies the pacing options:
//! `--stride` (publish every Nth frame), `--realtime` (a newer frame replaces a ready one that
//! the pipeline has not taken yet: the pipeline always gets the latest, the replaced frame
//! counts as dropped), `--idle-timeout` (end after so long without a frame). Waits are sliced,
//! so a stop request (Ctrl-C) ends a stalled stream within a tenth of a second.

use super::decoded::{DecodedFrame, DecodedFrames};
use crate::error::{Error, Result};
use std::sync::{Arc, Condvar, Mutex, MutexGuard};
use std::time::{Duration, Instant};

/// How often a waiting consumer checks for a stop request and the idle timeout.
const WAIT_SLICE: Duration = Duration::from_millis(100);
/// Frame buffers: the producer's, the ready slot's, the consumer's.
const BUFFERS: usize = 3;

#[derive(Debug, Clone, Copy, Default)]
pub struct PumpOptions {
    /// Publish every `stride`th frame (1: all).
    pub stride: u64,
    /// Replace a ready frame by a newer one instead of waiting for the consumer.
    pub realtime: bool,
    /// End the stream after this long without a new frame.
    pub idle_timeout: Option<Duration>,
}

/// What the producer hands over: a frame, or one frame's error.
type Item = Result<DecodedFrame>;

#[derive(Default)]
struct State {
    ready: Option<Item>,
    spare: Vec<DecodedFrame>,
    /// Set once the producer stops: `Ok` at a clean end.
    end: Option<Result<()>>,
    dropped: u64,
    /// The consumer is gone: the producer stops at its next frame.
    closed: bool,
}

struct Shared {
    state: Mutex<State>,
    cv: Condvar,
}

impl Shared {
    fn lock(&self) -> MutexGuard<'_, State> {
        // A poisoned lock means the producer panicked; the state is still consistent.
        self.state.lock().unwrap_or_else(|p| p.into_inner())
    }
}

/// The consumer's end of the reader thread.
pub struct Pump {
    shared: Arc<Shared>,
    idle_timeout: Option<Duration>,
    last_frame: Instant,
}

impl Pump {
    /// Starts the reader thread on `frames`.
    pub fn start(frames: Box<dyn DecodedFrames>, opts: PumpOptions) -> Pump {
        let shared = Arc::new(Shared {
            state: Mutex::new(State {
                spare: (0..BUFFERS).map(|_| DecodedFrame::default()).collect(),
                ..State::default()
            }),
            cv: Condvar::new(),
        });
        let s = Arc::clone(&shared);
        let spawned = std::thread::Builder::new()
            .name("ivggt-source".into())
            .spawn(move || produce(frames, &s, opts));
        if let Err(e) = spawned {
            shared.lock().end = Some(Err(Error::new(format!(
                "cannot start the frame reader thread: {e}"
            ))));
        }
        Pump {
            shared,
            idle_timeout: opts.idle_timeout,
            last_frame: Instant::now(),
        }
    }

    /// The next frame (or one frame's error); `None` at the end of the stream, after the idle
    /// timeout, or once a stop is requested. A fatal error of the stream comes once, then `None`.
    pub fn receive(&mut self) -> Option<Item> {
        let mut st = self.shared.lock();
        loop {
            if crate::signal::stop_requested() {
                return None;
            }
            if let Some(item) = st.ready.take() {
                self.shared.cv.notify_all();
                self.last_frame = Instant::now();
                return Some(item);
            }
            match st.end.take() {
                Some(Ok(())) => {
                    st.end = Some(Ok(()));
                    return None;
                }
                Some(Err(e)) => {
                    st.end = Some(Ok(()));
                    return Some(Err(e));
                }
                None => {}
            }
            if let Some(t) = self.idle_timeout {
                if self.last_frame.elapsed() >= t {
                    return None;
                }
            }
            st = self
                .shared
                .cv
                .wait_timeout(st, WAIT_SLICE)
                .unwrap_or_else(|p| p.into_inner())
                .0;
        }
    }

    /// Gives a frame's buffer back once its pixels are used.
    pub fn recycle(&mut self, f: DecodedFrame) {
        self.shared.lock().spare.push(f);
        self.shared.cv.notify_all();
    }

    /// Frames replaced before the consumer took them (`--realtime`).
    pub fn dropped(&self) -> u64 {
        self.shared.lock().dropped
    }
}

impl Drop for Pump {
    fn drop(&mut self) {
        // The producer may be blocked in a read; it sees `closed` after its next frame, and a
        // guard owned beside the pump (the ffmpeg child) ends such reads.
        self.shared.lock().closed = true;
        self.shared.cv.notify_all();
    }
}

fn produce(mut frames: Box<dyn DecodedFrames>, s: &Shared, opts: PumpOptions) {
    let stride = opts.stride.max(1);
    let Some(mut work) = s.lock().spare.pop() else {
        return;
    };
    let mut index = 0u64;
    loop {
        if s.lock().closed {
            return;
        }
        let read = frames.read_frame(&mut work);
        let taken = index.is_multiple_of(stride);
        match read {
            Ok(false) => return finish(s, Ok(())),
            Ok(true) | Err(Error::BadFrame { .. }) if !taken => {
                index += 1;
                continue;
            }
            Err(e @ Error::BadFrame { .. }) => {
                index += 1;
                let mut st = make_room(s, opts.realtime);
                st.ready = Some(Err(e));
            }
            Ok(true) => {
                work.index = index;
                index += 1;
                let mut st = make_room(s, opts.realtime);
                // Hand the buffer over; take a spare one to decode the next frame into.
                let next = loop {
                    if st.closed {
                        return;
                    }
                    if let Some(b) = st.spare.pop() {
                        break b;
                    }
                    st = s.cv.wait(st).unwrap_or_else(|p| p.into_inner());
                };
                st.ready = Some(Ok(std::mem::replace(&mut work, next)));
            }
            Err(e) => return finish(s, Err(e)),
        }
        s.cv.notify_all();
    }
}

/// Empties the ready slot: waits for the consumer to take it, or with `realtime` drops it.
fn make_room(s: &Shared, realtime: bool) -> MutexGuard<'_, State> {
    let mut st = s.lock();
    if realtime {
        if let Some(old) = st.ready.take() {
            st.dropped += 1;
            if let Ok(b) = old {
                st.spare.push(b);
            }
        }
    } else {
        while st.ready.is_some() && !st.closed {
            st = s.cv.wait(st).unwrap_or_else(|p| p.into_inner());
        }
    }
    st
}

fn finish(s: &Shared, end: Result<()>) {
    s.lock().end = Some(end);
    s.cv.notify_all();
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Frames 0..n of 1x1 pixels whose value is the frame number, produced `delay` apart.
    struct Counter {
        i: u64,
        n: u64,
        delay: Duration,
    }

    impl DecodedFrames for Counter {
        fn read_frame(&mut self, f: &mut DecodedFrame) -> Result<bool> {
            if self.i == self.n {
                return Ok(false);
            }
            std::thread::sleep(self.delay);
            f.rgb.clear();
            f.rgb.extend_from_slice(&[self.i as u8; 3]);
            (f.width, f.height, f.timestamp) = (1, 1, Some(self.i as f64));
            self.i += 1;
            Ok(true)
        }
    }

    fn drain(p: &mut Pump, per_frame: Duration) -> Vec<u8> {
        let mut got = Vec::new();
        while let Some(item) = p.receive() {
            let f = item.unwrap();
            got.push(f.rgb[0]);
            std::thread::sleep(per_frame);
            p.recycle(f);
        }
        got
    }

    #[test]
    fn every_frame_in_order_with_stride() {
        let c = Counter { i: 0, n: 10, delay: Duration::ZERO };
        let mut p = Pump::start(Box::new(c), PumpOptions { stride: 1, ..Default::default() });
        assert_eq!(drain(&mut p, Duration::from_millis(2)), (0..10).collect::<Vec<u8>>());
        assert_eq!(p.dropped(), 0);
        let c = Counter { i: 0, n: 10, delay: Duration::ZERO };
        let mut p = Pump::start(Box::new(c), PumpOptions { stride: 3, ..Default::default() });
        assert_eq!(drain(&mut p, Duration::ZERO), vec![0, 3, 6, 9]);
    }

    #[test]
    fn realtime_takes_the_latest_and_counts_the_rest() {
        // The source makes a frame every 5 ms; the consumer needs 40 ms a frame.
        let c = Counter { i: 0, n: 40, delay: Duration::from_millis(5) };
        let mut p = Pump::start(Box::new(c), PumpOptions { stride: 1, realtime: true, ..Default::default() });
        let got = drain(&mut p, Duration::from_millis(40));
        assert!(got.windows(2).all(|w| w[0] < w[1]), "{got:?}");
        assert_eq!(*got.last().unwrap(), 39, "the last frame is never dropped: {got:?}");
        assert!(got.len() < 20, "{got:?}");
        assert_eq!(p.dropped() + got.len() as u64, 40);
    }

    #[test]
    fn idle_timeout_ends_a_stalled_stream() {
        let c = Counter { i: 0, n: 2, delay: Duration::from_millis(1500) };
        let t = Instant::now();
        let mut p = Pump::start(
            Box::new(c),
            PumpOptions { stride: 1, idle_timeout: Some(Duration::from_millis(300)), ..Default::default() },
        );
        assert!(p.receive().is_none());
        assert!(t.elapsed() < Duration::from_millis(1000));
    }
}
