//! A wake-up word in shared memory that processes sleep on with the Linux `futex` call:
//! the [`WaitStrategy::Futex`](super::wait::WaitStrategy::Futex) strategy.
//!
//! An iceoryx2 event wakes its listener through a Unix datagram socket (one `sendto` and
//! one socket wake-up per notification); this is the kernel's cheapest cross-process
//! wake-up instead: a counter the waker increments, then `FUTEX_WAKE` on its address. The
//! waker makes the system call only if someone sleeps, so a notification nobody waits for
//! costs two atomic operations.
//!
//! One segment per event name, `/dev/shm/macflow-wake.<event name, '/' as '.'>`, two
//! `u32`s: `seq` (bumped by every wake) and `sleepers`. A waiter reads `seq` before it
//! polls its data and sleeps only while `seq` is unchanged, so a wake between its poll and
//! its sleep is never lost. Every process holding a segment keeps a shared `flock` on it;
//! [`remove_stale`] unlinks the segments no live process holds (a crashed run's), and the
//! supervisor unlinks its own run's at the end ([`remove_run`]).
use anyhow::{Context, Result, bail};
use std::ffi::CString;
use std::sync::atomic::{AtomicU32, Ordering};
use std::time::Duration;

const DIR: &str = "/dev/shm";
const PREFIX: &str = "macflow-wake.";

/// The segment's file name for an event name.
fn file_name(event: &str) -> String {
    format!("{PREFIX}{}", event.replace('/', "."))
}

#[repr(C)]
struct Word {
    seq: AtomicU32,
    sleepers: AtomicU32,
}

/// One mapped wake-up word.
pub struct WakeWord {
    word: *const Word,
    fd: libc::c_int,
}

// SAFETY: the mapping is shared memory accessed only through atomics.
unsafe impl Send for WakeWord {}
unsafe impl Sync for WakeWord {}

impl WakeWord {
    /// Opens (or creates) the word for `event`; both sides call this.
    pub fn open(event: &str) -> Result<Self> {
        // A concurrent [`remove_stale`] may unlink the file between our open and our lock;
        // then we hold a file nobody else will find, so open again.
        for _ in 0..100 {
            let w = Self::open_once(event)?;
            if w.linked() {
                return Ok(w);
            }
        }
        bail!("{DIR}/{} keeps disappearing (is another process removing it?)", file_name(event))
    }

    fn linked(&self) -> bool {
        // SAFETY: fstat into a zeroed stat struct on our own descriptor.
        unsafe {
            let mut st: libc::stat = std::mem::zeroed();
            libc::fstat(self.fd, &mut st) == 0 && st.st_nlink > 0
        }
    }

    fn open_once(event: &str) -> Result<Self> {
        let name = CString::new(format!("/{}", file_name(event))).context("event name")?;
        // SAFETY: plain libc calls on a NUL-terminated name; every result is checked.
        unsafe {
            let fd = libc::shm_open(name.as_ptr(), libc::O_CREAT | libc::O_RDWR | libc::O_CLOEXEC, 0o600);
            if fd < 0 {
                bail!("shm_open {DIR}/{}: {}", file_name(event), std::io::Error::last_os_error());
            }
            // Held for the process's life (released by the kernel even on kill -9).
            if libc::flock(fd, libc::LOCK_SH) != 0
                || libc::ftruncate(fd, size_of::<Word>() as libc::off_t) != 0
            {
                let e = std::io::Error::last_os_error();
                libc::close(fd);
                bail!("set up {DIR}/{}: {e}", file_name(event));
            }
            let p = libc::mmap(
                std::ptr::null_mut(),
                size_of::<Word>(),
                libc::PROT_READ | libc::PROT_WRITE,
                libc::MAP_SHARED,
                fd,
                0,
            );
            if p == libc::MAP_FAILED {
                let e = std::io::Error::last_os_error();
                libc::close(fd);
                bail!("mmap {DIR}/{}: {e}", file_name(event));
            }
            Ok(WakeWord { word: p as *const Word, fd })
        }
    }

    fn word(&self) -> &Word {
        // SAFETY: mapped for the lifetime of self; ftruncate zero-filled it, a valid Word.
        unsafe { &*self.word }
    }

    /// The wake count, to pass to [`sleep`](Self::sleep) after polling.
    pub fn seq(&self) -> u32 {
        self.word().seq.load(Ordering::SeqCst)
    }

    /// Wakes every process sleeping on this word.
    pub fn wake(&self) {
        let w = self.word();
        w.seq.fetch_add(1, Ordering::SeqCst);
        // SeqCst on both sides: either the sleeper sees the new seq and does not sleep,
        // or this load sees the sleeper and wakes it.
        if w.sleepers.load(Ordering::SeqCst) > 0 {
            // SAFETY: a futex call on an aligned u32 in a shared mapping.
            unsafe {
                libc::syscall(libc::SYS_futex, &w.seq as *const AtomicU32, libc::FUTEX_WAKE, i32::MAX);
            }
        }
    }

    /// Sleeps until a wake after `seen` was read, `timeout` passes or a signal arrives;
    /// returns at once if the count already moved on.
    pub fn sleep(&self, seen: u32, timeout: Duration) {
        let w = self.word();
        w.sleepers.fetch_add(1, Ordering::SeqCst);
        if w.seq.load(Ordering::SeqCst) == seen {
            let ts = libc::timespec {
                tv_sec: timeout.as_secs() as libc::time_t,
                tv_nsec: timeout.subsec_nanos() as libc::c_long,
            };
            // SAFETY: as in `wake`; the kernel compares seq with `seen` atomically, so a
            // wake between the load above and this call makes it return at once.
            unsafe {
                libc::syscall(libc::SYS_futex, &w.seq as *const AtomicU32, libc::FUTEX_WAIT, seen, &ts);
            }
        }
        w.sleepers.fetch_sub(1, Ordering::SeqCst);
    }
}

impl Drop for WakeWord {
    fn drop(&mut self) {
        // SAFETY: unmapping what `open` mapped and closing its descriptor (drops the lock).
        unsafe {
            libc::munmap(self.word as *mut libc::c_void, size_of::<Word>());
            libc::close(self.fd);
        }
    }
}

/// Unlinks the words of the events whose names start with `prefix` (a run's topic prefix).
pub fn remove_run(prefix: &str) -> usize {
    remove_where(|name| name.starts_with(&file_name(prefix)), false)
}

/// Unlinks every word no live process holds (left by a crashed run); returns how many.
pub fn remove_stale() -> usize {
    remove_where(|_| true, true)
}

fn remove_where(matches: impl Fn(&str) -> bool, only_unheld: bool) -> usize {
    let Ok(dir) = std::fs::read_dir(DIR) else { return 0 };
    let mut removed = 0;
    for entry in dir.flatten() {
        let name = entry.file_name().to_string_lossy().into_owned();
        if !name.starts_with(PREFIX) || !matches(&name) {
            continue;
        }
        let path = entry.path();
        if only_unheld && held(&path) {
            continue;
        }
        if std::fs::remove_file(&path).is_ok() {
            removed += 1;
        }
    }
    removed
}

/// Whether some process holds the word at `path` (its shared lock blocks an exclusive one).
fn held(path: &std::path::Path) -> bool {
    use std::os::fd::AsRawFd;
    let Ok(f) = std::fs::File::open(path) else { return false };
    // SAFETY: flock on a descriptor we own; the lock goes with the file when it drops.
    unsafe { libc::flock(f.as_raw_fd(), libc::LOCK_EX | libc::LOCK_NB) != 0 }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::time::Instant;

    fn unique(tag: &str) -> String {
        format!("macflow/test-{}-{tag}-{:x}", std::process::id(), rand::random::<u32>())
    }

    #[test]
    fn a_wake_before_the_sleep_is_not_lost() {
        let event = unique("early");
        let (a, b) = (WakeWord::open(&event).unwrap(), WakeWord::open(&event).unwrap());
        let seen = a.seq();
        b.wake();
        let t = Instant::now();
        a.sleep(seen, Duration::from_secs(10));
        assert!(t.elapsed() < Duration::from_secs(5), "slept through a wake that came first");
        assert_eq!(a.seq(), seen.wrapping_add(1));
        remove_run(&event);
    }

    #[test]
    fn a_sleeper_is_woken_from_another_thread() {
        let event = unique("wake");
        let a = WakeWord::open(&event).unwrap();
        let seen = a.seq();
        let waker = std::thread::spawn({
            let event = event.clone();
            move || {
                let b = WakeWord::open(&event).unwrap();
                std::thread::sleep(Duration::from_millis(50));
                b.wake();
            }
        });
        let t = Instant::now();
        while a.seq() == seen && t.elapsed() < Duration::from_secs(10) {
            a.sleep(seen, Duration::from_secs(10));
        }
        assert_ne!(a.seq(), seen, "never woken");
        assert!(t.elapsed() < Duration::from_secs(5));
        waker.join().unwrap();
        remove_run(&event);
    }

    #[test]
    fn only_unheld_words_count_as_stale() {
        let (held_name, dropped_name) = (unique("held"), unique("dropped"));
        let _held = WakeWord::open(&held_name).unwrap();
        drop(WakeWord::open(&dropped_name).unwrap());
        let path = |e: &str| std::path::Path::new(DIR).join(file_name(e));
        remove_stale();
        assert!(path(&held_name).exists(), "a word in use was removed");
        assert!(!path(&dropped_name).exists(), "an unheld word survived");
        assert_eq!(remove_run(&held_name), 1);
        assert!(!path(&held_name).exists());
    }
}
