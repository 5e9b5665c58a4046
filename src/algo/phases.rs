//! Wall time per phase of an update (flow BC, TD target, critic step, ...), summed over
//! updates: what `macflow bench train` reports as `phases_ms`. Off unless asked for, and
//! then only `Instant::now()` at each phase boundary.
use std::collections::BTreeMap;
use std::time::{Duration, Instant};

/// The laps of one update; does nothing when disabled.
pub struct Laps {
    last: Option<(Instant, Duration)>,
    laps: Vec<(&'static str, Duration, Duration)>,
}

/// CPU time of the whole process (all threads) so far.
fn process_cpu() -> Duration {
    let mut t = libc::timespec { tv_sec: 0, tv_nsec: 0 };
    // SAFETY: clock_gettime writes one timespec, which `t` is.
    unsafe { libc::clock_gettime(libc::CLOCK_PROCESS_CPUTIME_ID, &mut t) };
    Duration::new(t.tv_sec as u64, t.tv_nsec as u32)
}

impl Laps {
    pub fn new(enabled: bool) -> Self {
        Laps { last: enabled.then(|| (Instant::now(), process_cpu())), laps: Vec::new() }
    }

    /// Ends the phase `name` (it began at the previous lap, or at `new`).
    pub fn lap(&mut self, name: &'static str) {
        if let Some((wall, cpu)) = self.last {
            let now = (Instant::now(), process_cpu());
            self.laps.push((name, now.0 - wall, now.1 - cpu));
            self.last = Some(now);
        }
    }

    /// Adds the laps of a branch that ran alongside (a concurrent update); the next lap
    /// begins now, when both are done.
    pub fn append(&mut self, other: Laps) {
        self.laps.extend(other.laps);
        if let Some(last) = &mut self.last {
            *last = (Instant::now(), process_cpu());
        }
    }
}

/// Phase times summed over updates.
#[derive(Clone, Debug, Default)]
pub struct PhaseTimes {
    totals: BTreeMap<&'static str, (Duration, Duration)>,
    updates: u64,
}

impl PhaseTimes {
    pub fn add(&mut self, laps: Laps) {
        for (name, wall, cpu) in laps.laps {
            let t = self.totals.entry(name).or_default();
            t.0 += wall;
            t.1 += cpu;
        }
        self.updates += 1;
    }

    pub fn updates(&self) -> u64 {
        self.updates
    }

    /// Mean milliseconds per update of each phase.
    pub fn mean_ms(&self) -> BTreeMap<String, f64> {
        let n = self.updates.max(1) as f64;
        self.totals.iter().map(|(k, d)| (k.to_string(), d.0.as_secs_f64() * 1e3 / n)).collect()
    }

    /// Cores busy in each phase: the process's CPU time over the phase's wall time. A
    /// phase that ran alongside another (a concurrent branch) counts both branches' CPU.
    pub fn cores_busy(&self) -> BTreeMap<String, f64> {
        self.totals
            .iter()
            .map(|(k, d)| (k.to_string(), d.1.as_secs_f64() / d.0.as_secs_f64().max(1e-12)))
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn disabled_laps_record_nothing_and_enabled_ones_every_phase() {
        let mut off = Laps::new(false);
        off.lap("a");
        let mut on = Laps::new(true);
        on.lap("a");
        on.lap("b");
        let mut t = PhaseTimes::default();
        t.add(off);
        assert!(t.mean_ms().is_empty());
        t.add(on);
        assert_eq!(t.updates(), 2);
        assert_eq!(t.mean_ms().keys().collect::<Vec<_>>(), ["a", "b"]);
    }
}
