//! Local actor processes: started, restarted with backoff when they die, stopped together.
//!
//! A child that exits while the run goes on is restarted after a delay that doubles from
//! [`FIRST_BACKOFF`] to [`MAX_BACKOFF`] (reset once a child has stayed up for
//! [`STEADY_AFTER`]); before each restart the shared-memory resources the dead process left
//! are removed. Stopping sends SIGTERM to every child, waits [`STOP_GRACE`], then kills
//! what is left. Children also watch their parent, so a learner killed with SIGKILL does not
//! leave actors behind.

use std::path::PathBuf;
use std::process::{Child, Command, Stdio};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use tracing::{info, warn};

/// First restart delay.
pub const FIRST_BACKOFF: Duration = Duration::from_millis(250);
/// Longest restart delay.
pub const MAX_BACKOFF: Duration = Duration::from_secs(10);
/// A child up this long has its backoff reset.
pub const STEADY_AFTER: Duration = Duration::from_secs(30);
/// Time children get to exit after SIGTERM.
pub const STOP_GRACE: Duration = Duration::from_secs(3);

/// How to start a child process.
#[derive(Clone, Debug, Default)]
pub struct LaunchSpec {
    /// The program.
    pub program: PathBuf,
    /// Its arguments.
    pub args: Vec<String>,
    /// Environment variables set for it (secrets go here, not in `args`, which `ps` shows).
    pub env: Vec<(String, String)>,
}

/// How to start child `slot` for the `start`-th time (0 first).
pub type Launch = dyn Fn(usize, u64) -> LaunchSpec + Send + Sync;

struct Slot {
    child: Option<Child>,
    started: Instant,
    starts: u64,
    next_start: Instant,
    backoff: Duration,
}

/// Supervised local actors.
pub struct Supervisor {
    slots: Arc<Mutex<Vec<Slot>>>,
    stop: Arc<AtomicBool>,
    restarts: Arc<AtomicU64>,
    thread: Option<JoinHandle<()>>,
}

fn spawn(launch: &Launch, slot: usize, start: u64) -> std::io::Result<Child> {
    let spec = launch(slot, start);
    Command::new(spec.program)
        .args(spec.args)
        .envs(spec.env)
        .stdin(Stdio::null())
        .spawn()
}

impl Supervisor {
    /// Starts `count` children and watches them; `on_restart(slot)` runs before a dead
    /// child is replaced (to clean up after it). Once `run_stop` is set, dead children stay
    /// dead (a Ctrl-C reaches the children too).
    pub fn start(
        count: usize,
        launch: Box<Launch>,
        run_stop: Arc<AtomicBool>,
        on_restart: impl Fn(usize) + Send + 'static,
    ) -> std::io::Result<Self> {
        let now = Instant::now();
        let mut slots = Vec::with_capacity(count);
        for i in 0..count {
            slots.push(Slot {
                child: Some(spawn(&*launch, i, 0)?),
                started: now,
                starts: 1,
                next_start: now,
                backoff: FIRST_BACKOFF,
            });
        }
        let slots = Arc::new(Mutex::new(slots));
        let stop = Arc::new(AtomicBool::new(false));
        let restarts = Arc::new(AtomicU64::new(0));
        let thread = {
            let (slots, stop, restarts) = (slots.clone(), stop.clone(), restarts.clone());
            std::thread::Builder::new()
                .name("fuzzynav-supervisor".into())
                .spawn(move || watch(&slots, &stop, &run_stop, &restarts, &*launch, &on_restart))?
        };
        Ok(Self {
            slots,
            stop,
            restarts,
            thread: Some(thread),
        })
    }

    /// Children restarted so far.
    pub fn restarts(&self) -> u64 {
        self.restarts.load(Ordering::Relaxed)
    }

    /// Process ids of the running children, by slot.
    pub fn pids(&self) -> Vec<Option<u32>> {
        let slots = self.slots.lock().expect("slots");
        slots
            .iter()
            .map(|s| s.child.as_ref().map(Child::id))
            .collect()
    }

    /// Stops every child: SIGTERM, then SIGKILL after [`STOP_GRACE`].
    pub fn stop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
        let mut slots = self.slots.lock().expect("slots");
        for s in slots.iter() {
            if let Some(c) = &s.child {
                // SAFETY: kill(2) on a child's pid we have not reaped yet.
                unsafe { libc::kill(c.id() as libc::pid_t, libc::SIGTERM) };
            }
        }
        let deadline = Instant::now() + STOP_GRACE;
        for s in slots.iter_mut() {
            let Some(mut c) = s.child.take() else {
                continue;
            };
            loop {
                match c.try_wait() {
                    Ok(Some(_)) => break,
                    Ok(None) if Instant::now() < deadline => {
                        std::thread::sleep(Duration::from_millis(20));
                    }
                    _ => {
                        warn!(pid = c.id(), "actor did not stop; killing it");
                        let _ = c.kill();
                        let _ = c.wait();
                        break;
                    }
                }
            }
        }
    }
}

impl Drop for Supervisor {
    fn drop(&mut self) {
        self.stop();
    }
}

fn watch(
    slots: &Mutex<Vec<Slot>>,
    stop: &AtomicBool,
    run_stop: &AtomicBool,
    restarts: &AtomicU64,
    launch: &Launch,
    on_restart: &dyn Fn(usize),
) {
    let stopping = || stop.load(Ordering::Relaxed) || run_stop.load(Ordering::Relaxed);
    while !stopping() {
        std::thread::sleep(Duration::from_millis(100));
        let mut slots = slots.lock().expect("slots");
        for (i, s) in slots.iter_mut().enumerate() {
            if stopping() {
                return;
            }
            if let Some(c) = &mut s.child {
                match c.try_wait() {
                    Ok(None) => continue,
                    Ok(Some(status)) => {
                        if s.started.elapsed() > STEADY_AFTER {
                            s.backoff = FIRST_BACKOFF;
                        }
                        warn!(slot = i, %status, restart_in = ?s.backoff, "actor exited");
                        s.child = None;
                        s.next_start = Instant::now() + s.backoff;
                        s.backoff = (s.backoff * 2).min(MAX_BACKOFF);
                        on_restart(i);
                    }
                    Err(e) => {
                        warn!(slot = i, error = %e, "cannot wait for an actor");
                        continue;
                    }
                }
            }
            if s.child.is_none() && Instant::now() >= s.next_start {
                match spawn(launch, i, s.starts) {
                    Ok(c) => {
                        info!(slot = i, pid = c.id(), "actor restarted");
                        restarts.fetch_add(1, Ordering::Relaxed);
                        metrics::counter!(proto::metrics::ACTOR_RESTARTS).increment(1);
                        s.child = Some(c);
                        s.started = Instant::now();
                        s.starts += 1;
                    }
                    Err(e) => {
                        warn!(slot = i, error = %e, "cannot restart an actor");
                        s.next_start = Instant::now() + s.backoff;
                        s.backoff = (s.backoff * 2).min(MAX_BACKOFF);
                    }
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sh(script: &'static str) -> Box<Launch> {
        Box::new(move |_, _| LaunchSpec {
            program: "/bin/sh".into(),
            args: vec!["-c".into(), script.into()],
            env: vec![],
        })
    }

    #[test]
    fn a_child_that_dies_is_restarted_with_growing_delays() {
        let cleaned = Arc::new(AtomicU64::new(0));
        let c = cleaned.clone();
        let mut s = Supervisor::start(
            1,
            sh("exit 3"),
            Arc::new(AtomicBool::new(false)),
            move |_| {
                c.fetch_add(1, Ordering::Relaxed);
            },
        )
        .unwrap();
        let start = Instant::now();
        while s.restarts() < 2 {
            assert!(start.elapsed() < Duration::from_secs(10), "no restarts");
            std::thread::sleep(Duration::from_millis(20));
        }
        // 0.25 s, then 0.5 s: two restarts cannot happen faster than the backoff allows.
        assert!(
            start.elapsed() >= FIRST_BACKOFF * 3,
            "{:?}",
            start.elapsed()
        );
        assert!(cleaned.load(Ordering::Relaxed) >= 2);
        s.stop();
    }

    #[test]
    fn stop_ends_every_child_and_a_stopped_run_restarts_nothing() {
        let run_stop = Arc::new(AtomicBool::new(false));
        let mut s = Supervisor::start(2, sh("sleep 30"), run_stop.clone(), |_| {}).unwrap();
        let pids: Vec<u32> = s.pids().into_iter().flatten().collect();
        assert_eq!(pids.len(), 2);
        run_stop.store(true, Ordering::Relaxed);
        let t = Instant::now();
        s.stop();
        assert!(
            t.elapsed() < STOP_GRACE,
            "SIGTERM should end `sleep` at once"
        );
        for pid in pids {
            assert!(!std::path::Path::new(&format!("/proc/{pid}")).exists());
        }
        assert_eq!(s.restarts(), 0);
    }
}
