//! The learner's online replay buffer: joint transitions as the env process sends them,
//! in a ring of fixed capacity, sampled uniformly into the same [`Batch`] the offline
//! phase uses, optionally mixed with offline data.
use super::messages::TransitionLayout;
use crate::data::Dims;
use crate::data::batch::{Batch, DatasetSampler};
use rand::Rng;
use rand_chacha::ChaCha8Rng;

pub struct ReplayBuffer {
    layout: TransitionLayout,
    capacity: usize,
    /// `[capacity, layout.len()]` transitions, row `i % capacity` holding push `i`.
    rows: Vec<f32>,
    terminal: Vec<f32>,
    /// Per row, the joint action of the transition that followed it in its episode
    /// (zeros after a terminal one), for in-sample targets (ICQ's); `has_next` says
    /// whether it is known yet (never, for the last row of a truncated episode).
    next_actions: Vec<f32>,
    has_next: Vec<bool>,
    /// Rows with `has_next`.
    with_next: usize,
    /// Per stream (env instance), the row of its last push, while it waits for its
    /// successor.
    waiting: Vec<Option<usize>>,
    pushed: usize,
    dims: Dims,
}

impl ReplayBuffer {
    /// A ring of `capacity` transitions fed by `streams` env instances.
    pub fn new(layout: TransitionLayout, dims: Dims, capacity: usize, streams: usize) -> Self {
        assert!(capacity > 0, "replay capacity must be positive");
        ReplayBuffer {
            layout,
            capacity,
            rows: Vec::new(),
            terminal: Vec::new(),
            next_actions: Vec::new(),
            has_next: Vec::new(),
            with_next: 0,
            waiting: vec![None; streams.max(1)],
            pushed: 0,
            dims,
        }
    }

    pub fn len(&self) -> usize {
        self.pushed.min(self.capacity)
    }

    pub fn is_empty(&self) -> bool {
        self.pushed == 0
    }

    /// Rows whose next action is known (what a batch with next actions draws from).
    pub fn len_with_next_actions(&self) -> usize {
        self.with_next
    }

    /// Stores one transition (`data` in [`TransitionLayout`] order) of env instance
    /// `stream`, evicting the oldest once full. `follows`: it is the successor, in the same
    /// episode, of the transition that stream pushed before it, whose next action it
    /// therefore gives.
    pub fn push(&mut self, data: &[f32], terminal: bool, truncated: bool, follows: bool, stream: usize) {
        let (w, na) = (self.layout.len(), self.layout.n * self.layout.a);
        assert_eq!(data.len(), w, "transition width");
        let actions = &self.layout.split(data)[1];
        if let Some(prev) = self.waiting[stream].take()
            && follows
        {
            self.next_actions[prev * na..(prev + 1) * na].copy_from_slice(actions);
            self.set_has_next(prev, true);
        }
        let i = self.pushed % self.capacity;
        // The row evicted may be another stream's, still waiting for its successor.
        for wait in &mut self.waiting {
            if *wait == Some(i) {
                *wait = None;
            }
        }
        if self.rows.len() < self.capacity * w {
            self.rows.extend_from_slice(data);
            self.terminal.push(0.0);
            self.next_actions.extend(std::iter::repeat_n(0.0, na));
            self.has_next.push(false);
        } else {
            self.rows[i * w..(i + 1) * w].copy_from_slice(data);
            self.next_actions[i * na..(i + 1) * na].fill(0.0);
        }
        self.terminal[i] = terminal as u8 as f32;
        // A terminal transition bootstraps from nothing: its next action is known (zeros).
        self.set_has_next(i, terminal);
        self.waiting[stream] = (!terminal && !truncated).then_some(i);
        self.pushed += 1;
    }

    fn set_has_next(&mut self, i: usize, v: bool) {
        if self.has_next[i] != v {
            self.has_next[i] = v;
            if v {
                self.with_next += 1;
            } else {
                self.with_next -= 1;
            }
        }
    }

    /// `size` transitions drawn uniformly; with `offline` and `offline_fraction` > 0, that
    /// share of the rows comes from the offline dataset instead (appendix E's online
    /// phase trains on new rollouts; mixing is an option).
    /// With `next_actions`, only rows whose next action is known are drawn, and the batch
    /// carries them (call with [`len_with_next_actions`](Self::len_with_next_actions) > 0).
    pub fn sample(
        &self,
        size: usize,
        offline: Option<(&DatasetSampler<'_>, f64)>,
        next_actions: bool,
        rng: &mut ChaCha8Rng,
    ) -> Batch {
        let from_offline = match offline {
            Some((_, f)) if f > 0.0 => ((size as f64 * f).round() as usize).min(size),
            _ => 0,
        };
        let mut b = self.gather(size - from_offline, next_actions, rng);
        if let Some((sampler, _)) = offline.filter(|_| from_offline > 0) {
            append(&mut b, sampler.sample(from_offline, rng));
        }
        b
    }

    fn gather(&self, size: usize, with_next: bool, rng: &mut ChaCha8Rng) -> Batch {
        let l = self.layout;
        let (d, w) = (self.dims, l.len());
        let discrete = l.k > 0;
        let mut b = Batch {
            size,
            dims: d,
            obs: Vec::with_capacity(size * l.n * l.o),
            actions: Vec::with_capacity(size * l.n * l.a),
            rewards: Vec::with_capacity(size * l.n),
            next_obs: Vec::with_capacity(size * l.n * l.o),
            terminal: Vec::with_capacity(size),
            next_actions: with_next.then(|| Vec::with_capacity(size * l.n * l.a)),
            legal: discrete.then(Vec::new),
            next_legal: discrete.then(Vec::new),
        };
        assert!(!with_next || self.with_next > 0, "no replay row has its next action yet");
        let na = l.n * l.a;
        for _ in 0..size {
            let mut i = rng.random_range(0..self.len());
            while with_next && !self.has_next[i] {
                i = rng.random_range(0..self.len());
            }
            if let Some(next) = b.next_actions.as_mut() {
                next.extend_from_slice(&self.next_actions[i * na..(i + 1) * na]);
            }
            let [obs, act, rew, next, legal, next_legal] = l.split(&self.rows[i * w..(i + 1) * w]);
            b.obs.extend_from_slice(obs);
            b.actions.extend_from_slice(act);
            b.rewards.extend_from_slice(rew);
            b.next_obs.extend_from_slice(next);
            b.terminal.push(self.terminal[i]);
            if let (Some(bl), Some(bn)) = (b.legal.as_mut(), b.next_legal.as_mut()) {
                bl.extend_from_slice(legal);
                bn.extend_from_slice(next_legal);
            }
        }
        b
    }
}

/// Appends `more`'s rows to `b` (same dims).
fn append(b: &mut Batch, more: Batch) {
    b.size += more.size;
    b.obs.extend(more.obs);
    b.actions.extend(more.actions);
    b.rewards.extend(more.rewards);
    b.next_obs.extend(more.next_obs);
    b.terminal.extend(more.terminal);
    b.next_actions = match (b.next_actions.take(), more.next_actions) {
        (Some(mut x), Some(y)) => {
            x.extend(y);
            Some(x)
        }
        _ => None,
    };
    if let (Some(l), Some(m)) = (b.legal.as_mut(), more.legal) {
        l.extend(m);
    }
    if let (Some(l), Some(m)) = (b.next_legal.as_mut(), more.next_legal) {
        l.extend(m);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    #[test]
    fn ring_evicts_oldest_and_samples_whole_transitions() {
        let layout = TransitionLayout { n: 1, o: 1, a: 1, k: 0 };
        let dims = Dims { t: 0, n: 1, o: 1, a: 1, s: 0, k: 0 };
        let mut r = ReplayBuffer::new(layout, dims, 2, 1);
        for x in 0..3 {
            let x = x as f32;
            r.push(&[x, 10.0 + x, 20.0 + x, 30.0 + x], x == 2.0, false, true, 0);
        }
        assert_eq!(r.len(), 2);
        let b = r.sample(50, None, false, &mut ChaCha8Rng::seed_from_u64(0));
        assert_eq!(b.size, 50);
        for i in 0..50 {
            let x = b.obs[i];
            assert!(x == 1.0 || x == 2.0, "row 0 was evicted");
            assert_eq!((b.actions[i], b.rewards[i], b.next_obs[i]), (10.0 + x, 20.0 + x, 30.0 + x));
            assert_eq!(b.terminal[i], (x == 2.0) as u8 as f32);
        }
    }

    #[test]
    fn next_actions_are_the_successors_within_an_episode() {
        let layout = TransitionLayout { n: 1, o: 1, a: 1, k: 0 };
        let dims = Dims { t: 0, n: 1, o: 1, a: 1, s: 0, k: 0 };
        let mut r = ReplayBuffer::new(layout, dims, 8, 1);
        // Episode 0: obs 0, 1, 2 (2 terminal); episode 1: 3, 4 (4 truncated); episode 2: 5.
        let row = |x: f32| [x, 10.0 + x, 0.0, 0.0];
        for (x, terminal, truncated, follows) in [
            (0.0, false, false, false),
            (1.0, false, false, true),
            (2.0, true, false, true),
            (3.0, false, false, false),
            (4.0, false, true, true),
            (5.0, false, false, false),
        ] {
            r.push(&row(x), terminal, truncated, follows, 0);
        }
        // 0 and 1 have their successors, 2 is terminal, 3 has 4; 4 (truncated) never
        // gets one and 5 waits.
        assert_eq!(r.len_with_next_actions(), 4);
        let b = r.sample(200, None, true, &mut ChaCha8Rng::seed_from_u64(1));
        let next = b.next_actions.as_ref().unwrap();
        for (&obs, &next) in b.obs.iter().zip(next) {
            let want = match obs {
                0.0 => 11.0,
                1.0 => 12.0,
                2.0 => 0.0,
                3.0 => 14.0,
                x => panic!("row {x} has no next action"),
            };
            assert_eq!(next, want, "row {obs}");
        }
        assert_eq!(b.obs.len(), 200);
        // A push that does not follow (a restarted env's first step) links nothing.
        r.push(&row(6.0), false, false, false, 0);
        assert_eq!(r.len_with_next_actions(), 4);
        r.push(&row(7.0), false, false, true, 0);
        assert_eq!(r.len_with_next_actions(), 5);
    }

    #[test]
    fn next_actions_link_within_each_env_instance_when_their_steps_interleave() {
        let layout = TransitionLayout { n: 1, o: 1, a: 1, k: 0 };
        let dims = Dims { t: 0, n: 1, o: 1, a: 1, s: 0, k: 0 };
        let mut r = ReplayBuffer::new(layout, dims, 8, 2);
        let row = |x: f32| [x, 10.0 + x, 0.0, 0.0];
        // Instance 0 steps 0, 2, 4 (one episode); instance 1 steps 1, 3 (3 ends it).
        for (x, stream, terminal, follows) in [
            (0.0, 0, false, false),
            (1.0, 1, false, false),
            (2.0, 0, false, true),
            (3.0, 1, true, true),
            (4.0, 0, false, true),
        ] {
            r.push(&row(x), terminal, false, follows, stream);
        }
        // 0 → 2, 2 → 4, 1 → 3, 3 terminal; 4 waits.
        assert_eq!(r.len_with_next_actions(), 4);
        let b = r.sample(100, None, true, &mut ChaCha8Rng::seed_from_u64(2));
        for (&obs, &next) in b.obs.iter().zip(b.next_actions.as_ref().unwrap()) {
            let want = match obs {
                0.0 => 12.0,
                1.0 => 13.0,
                2.0 => 14.0,
                3.0 => 0.0,
                x => panic!("row {x} has no next action"),
            };
            assert_eq!(next, want, "row {obs}");
        }
    }
}
