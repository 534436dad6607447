//! Where a step's time goes: named phases, timed by a device synchronisation at each edge, off
//! unless a bench turns them on (`ogd bench distill|model --phases`). Phases nest: a phase inside
//! another is recorded under the path of both ("backward/recompute/attention"), so each row holds
//! its children. Synchronising removes the host's run-ahead, so a phased step is slower than a plain
//! one: each row is the device time of its kernels plus the launches that could not hide.

use std::cell::RefCell;
use std::collections::BTreeMap;
use std::sync::atomic::{AtomicBool, AtomicI64, Ordering};
use std::sync::Mutex;
use std::time::Instant;

static ON: AtomicBool = AtomicBool::new(false);
/// The CUDA device synchronised at the edges; -1: none (CPU).
static DEVICE: AtomicI64 = AtomicI64::new(-1);
static TOTALS: Mutex<BTreeMap<String, (f64, u64)>> = Mutex::new(BTreeMap::new());

thread_local! {
    static STACK: RefCell<Vec<&'static str>> = const { RefCell::new(Vec::new()) };
}

fn sync() {
    let d = DEVICE.load(Ordering::Relaxed);
    if d >= 0 {
        tch::Cuda::synchronize(d);
    }
}

/// Start recording (clearing what was recorded); `cuda`: the device to synchronise, None on the CPU.
pub fn enable(cuda: Option<usize>) {
    TOTALS.lock().expect("phase totals").clear();
    DEVICE.store(cuda.map_or(-1, |d| d as i64), Ordering::Relaxed);
    ON.store(true, Ordering::Relaxed);
}

/// Stop recording and return (path, seconds, times entered), in path order (a parent before its
/// children).
pub fn take() -> Vec<(String, f64, u64)> {
    ON.store(false, Ordering::Relaxed);
    std::mem::take(&mut *TOTALS.lock().expect("phase totals")).into_iter().map(|(k, (s, n))| (k, s, n)).collect()
}

pub fn enabled() -> bool {
    ON.load(Ordering::Relaxed)
}

/// Run `f` as phase `name` (under the phases around it); when recording is off, just `f()`.
pub fn phase<T>(name: &'static str, f: impl FnOnce() -> T) -> T {
    if !enabled() {
        return f();
    }
    sync();
    let path = STACK.with(|s| {
        let mut s = s.borrow_mut();
        s.push(name);
        s.join("/")
    });
    let t = Instant::now();
    let out = f();
    sync();
    let dt = t.elapsed().as_secs_f64();
    STACK.with(|s| s.borrow_mut().pop());
    let mut totals = TOTALS.lock().expect("phase totals");
    let e = totals.entry(path).or_insert((0.0, 0));
    e.0 += dt;
    e.1 += 1;
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn phases_nest_by_path_and_cost_nothing_when_off() {
        assert_eq!(phase("off", || 7), 7);
        enable(None);
        phase("step", || {
            phase("a", || std::thread::sleep(std::time::Duration::from_millis(5)));
            phase("a", || ());
            phase("b", || phase("a", || ()));
        });
        let got = take();
        let names: Vec<&str> = got.iter().map(|(k, _, _)| k.as_str()).collect();
        assert_eq!(names, ["step", "step/a", "step/b", "step/b/a"]);
        assert_eq!(got[1].2, 2, "entered twice");
        assert!(got[0].1 >= got[1].1 && got[1].1 >= 0.005, "a parent holds its children: {got:?}");
        // Off again: nothing recorded.
        phase("later", || ());
        assert!(take().is_empty());
    }
}
