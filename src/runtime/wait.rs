//! How a process waits for its next message: busy-polling, polling with
//! `sched_yield`, blocking on an iceoryx2 event, spinning briefly before blocking, or
//! sleeping on a futex word in shared memory ([`super::futex`]).
//!
//! With 6 actors, the env and the learner on 2 cores, pure spinning starves whoever is not
//! scheduled; `macflow bench ipc` measures every strategy in that oversubscribed setting,
//! and the default is the one its numbers pick (see the README).
use super::futex::WakeWord;
use anyhow::{Context, Result};
use iceoryx2::port::listener::{Listener, ListenerWaitError};
use iceoryx2::port::notifier::Notifier;
use iceoryx2::prelude::*;
use serde::{Deserialize, Serialize};
use std::time::{Duration, Instant};

#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "snake_case")]
pub enum WaitStrategy {
    /// Poll without pause: the lowest latency while the waiter owns a core.
    Spin,
    /// Poll, yielding the core between polls.
    Yield,
    /// Block on an iceoryx2 event the sender raises after publishing (iceoryx2 wakes the
    /// listener through a Unix datagram socket).
    Event,
    /// The env spins for up to `spin_us` for the actions of a step, then sleeps on the
    /// futex word; actors sleep at once, as with `futex` (an actor's next observation is a
    /// whole env step away, and six spinning actors would starve the env).
    Hybrid,
    /// Sleep on a futex word in shared memory that the sender bumps after publishing
    /// ([`super::futex`]). The default: `macflow bench ipc` on 2 cores with 6 actors and a
    /// busy learner gives it the lowest p50 and p99 of the blocking strategies, below the
    /// Unix-socket baseline (spinning and yielding starve the other processes; README).
    #[default]
    Futex,
}

impl WaitStrategy {
    pub const ALL: [WaitStrategy; 5] = [
        WaitStrategy::Spin,
        WaitStrategy::Yield,
        WaitStrategy::Event,
        WaitStrategy::Hybrid,
        WaitStrategy::Futex,
    ];

    /// Whether senders must raise an iceoryx2 event after publishing.
    pub fn uses_events(self) -> bool {
        self == WaitStrategy::Event
    }

    /// Whether waiters sleep on a futex word ([`super::futex`]).
    pub fn uses_futex(self) -> bool {
        matches!(self, WaitStrategy::Futex | WaitStrategy::Hybrid)
    }

    pub fn name(self) -> &'static str {
        match self {
            WaitStrategy::Spin => "spin",
            WaitStrategy::Yield => "yield",
            WaitStrategy::Event => "event",
            WaitStrategy::Hybrid => "hybrid",
            WaitStrategy::Futex => "futex",
        }
    }
}

/// The event service a [`Waiter`] blocks on and [`Waker`]s raise.
fn event_service(
    node: &Node<ipc::Service>,
    event: &str,
) -> Result<iceoryx2::service::port_factory::event::PortFactory<ipc::Service>> {
    node.service_builder(&event.try_into().with_context(|| format!("service name {event}"))?)
        .event()
        .max_notifiers(256)
        // All actors listen on one observation event; restarted ones briefly twice.
        .max_listeners(256)
        .open_or_create()
        .map_err(|e| anyhow::anyhow!("event service {event}: {e:?}"))
}

/// The receiving side: polls a condition under a strategy.
pub struct Waiter {
    strategy: WaitStrategy,
    spin: Duration,
    listener: Option<Listener<ipc::Service>>,
    word: Option<WakeWord>,
}

impl Waiter {
    /// `event` names the event service (or futex word) to block on, opened or created;
    /// unused by the polling strategies. `spin` is how long `hybrid` spins first (zero:
    /// it sleeps at once).
    pub fn new(
        node: &Node<ipc::Service>,
        strategy: WaitStrategy,
        spin: Duration,
        event: &str,
    ) -> Result<Self> {
        let listener = if strategy.uses_events() {
            let service = event_service(node, event)?;
            Some(
                service
                    .listener_builder()
                    .create()
                    .map_err(|e| anyhow::anyhow!("listener on {event}: {e:?}"))?,
            )
        } else {
            None
        };
        let word = strategy.uses_futex().then(|| WakeWord::open(event)).transpose()?;
        Ok(Waiter { strategy, spin, listener, word })
    }

    /// Calls `poll` until it yields a value or `deadline` passes (then `None`).
    pub fn wait_until<T>(
        &self,
        deadline: Instant,
        mut poll: impl FnMut() -> Result<Option<T>>,
    ) -> Result<Option<T>> {
        let spin_until = Instant::now() + self.spin;
        loop {
            // Read before polling: a wake after this read makes the sleep below return.
            let seen = self.word.as_ref().map(WakeWord::seq);
            if let Some(v) = poll()? {
                return Ok(Some(v));
            }
            let now = Instant::now();
            if now >= deadline {
                return Ok(None);
            }
            match self.strategy {
                WaitStrategy::Spin => std::hint::spin_loop(),
                WaitStrategy::Yield => std::thread::yield_now(),
                WaitStrategy::Hybrid if now < spin_until => std::hint::spin_loop(),
                WaitStrategy::Futex | WaitStrategy::Hybrid => {
                    let word = self.word.as_ref().expect("the futex strategies have a word");
                    // A signal ends the sleep early; the caller's loop sees the stop.
                    word.sleep(seen.unwrap_or(0), (deadline - now).min(Duration::from_millis(20)));
                }
                WaitStrategy::Event => {
                    // Pending notifications are kept by the listener, so one raised between
                    // `poll` and here returns at once; the cap bounds a lost wake-up.
                    let cap = (deadline - now).min(Duration::from_millis(20));
                    let listener = self.listener.as_ref().expect("event strategies have a listener");
                    // A signal (SIGINT/SIGTERM) ends the wait early; the caller's loop sees
                    // the termination request on its node.
                    if let Err(e) = listener.timed_wait(|_| {}, cap) {
                        if matches!(e, ListenerWaitError::InterruptSignal) {
                            return Ok(None);
                        }
                        anyhow::bail!("event wait: {e:?}");
                    }
                }
            }
        }
    }
}

/// The sending side: raises the event a [`Waiter`] blocks on (a no-op for polling).
pub struct Waker {
    notifier: Option<Notifier<ipc::Service>>,
    word: Option<WakeWord>,
}

impl Waker {
    pub fn new(node: &Node<ipc::Service>, strategy: WaitStrategy, event: &str) -> Result<Self> {
        let notifier = if strategy.uses_events() {
            let service = event_service(node, event)?;
            Some(
                service
                    .notifier_builder()
                    .create()
                    .map_err(|e| anyhow::anyhow!("notifier on {event}: {e:?}"))?,
            )
        } else {
            None
        };
        let word = strategy.uses_futex().then(|| WakeWord::open(event)).transpose()?;
        Ok(Waker { notifier, word })
    }

    pub fn wake(&self) -> Result<()> {
        if let Some(w) = &self.word {
            w.wake();
        }
        if let Some(n) = &self.notifier {
            n.notify().map_err(|e| anyhow::anyhow!("notify: {e:?}"))?;
        }
        Ok(())
    }
}
