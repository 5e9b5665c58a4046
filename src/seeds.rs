//! Every random stream of a run, derived from the run's one seed in one place.
//!
//! A stream is named by a [`Stream`] and, where it has one, an index (an episode number,
//! an env step, an agent): `rng(seed, Stream::EnvReset, episode)`. Streams that are
//! indexed by the position they are used at (a reset seed per episode, a noise draw per
//! env step) are stateless: a process that restarts, or a run that resumes, draws exactly
//! what it would have drawn without the interruption.
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

/// The named streams. The discriminant is part of the derivation: never renumber one.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[repr(u64)]
pub enum Stream {
    /// The env process's reset seed of online episode `index` (see [`env_reset`]).
    EnvReset = 1,
    /// Actor `agent`'s policy noise at env step `seq`: index `seq`, see [`actor_noise`].
    ActorNoise = 2,
    /// The learner's minibatch and update noise, reseeded at each checkpoint: index = the
    /// update count the checkpoint was taken at.
    Learner = 3,
    /// Evaluation episodes (reset seeds and policy noise): index = evaluation number.
    Evaluation = 4,
    /// Dataset collection by a behaviour policy: index = the dataset kind's number.
    Collection = 5,
}

/// SplitMix64's finalizer: a bijection that spreads every input bit over the output.
fn mix(mut z: u64) -> u64 {
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// The 64-bit seed of `stream` at `index` for the run seeded `seed`.
pub fn seed_of(seed: u64, stream: Stream, index: u64) -> u64 {
    mix(mix(mix(seed) ^ stream as u64) ^ index)
}

/// A generator for `stream` at `index`.
pub fn rng(seed: u64, stream: Stream, index: u64) -> ChaCha8Rng {
    ChaCha8Rng::seed_from_u64(seed_of(seed, stream, index))
}

/// The reset seed of env instance `instance`'s online episode `episode`. Instance 0 draws
/// what a run's one env always drew; the others are seeded apart by the instance.
pub fn env_reset(seed: u64, instance: usize, episode: u64) -> u64 {
    use rand::Rng;
    let seed = if instance == 0 { seed } else { mix(seed ^ mix(instance as u64).rotate_left(17)) };
    rng(seed, Stream::EnvReset, episode).random::<u64>()
}

/// Agent `agent`'s noise generator for env step `seq` (the run's step number, unique over
/// env instances).
pub fn actor_noise(seed: u64, agent: usize, seq: u64) -> ChaCha8Rng {
    // The agent goes into the seed, the step into the index, so that no two (agent, step)
    // pairs share a stream.
    rng(mix(seed ^ mix(agent as u64 + 1)), Stream::ActorNoise, seq)
}

/// The networks of a learner, each initialized from its own seed (see [`net_init`]).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Net {
    /// The first network: the flow, the actor, the denoiser (and a target copy of it).
    Policy,
    /// MAC-Flow's and FQL's one-step policies.
    OneStepPolicy,
    /// The critics (and their targets, which start as copies).
    Critic,
    /// OMIGA's state values (and their targets).
    Value,
}

/// The initialization seed of network `net` of a learner seeded `seed`: `seed` plus 0, 100,
/// 200 or 300. These offsets fixed every trained result so far; they are kept as they are.
pub fn net_init(seed: u64, net: Net) -> u64 {
    seed.wrapping_add(match net {
        Net::Policy => 0,
        Net::OneStepPolicy => 100,
        Net::Critic => 200,
        Net::Value => 300,
    })
}

/// Streams derived from a seed by a fixed mask or offset rather than by [`seed_of`]. These
/// derivations fixed the datasets, evaluations and experiments made so far and are kept
/// bit for bit: changing one changes every result made with it.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Fixed {
    /// The policy noise of an evaluation, beside its reset seeds ([`crate::eval`]).
    EvalPolicyNoise,
    /// The policy noise of a dataset collection, beside its reset seeds
    /// ([`crate::data::collect`]).
    CollectionPolicyNoise,
    /// A didactic experiment's minibatches and update noise.
    ExperimentTraining,
    /// A didactic experiment's draws from the trained policies.
    ExperimentSampling,
    /// The landmark experiment's evaluation states.
    LandmarkStates,
    /// The landmark experiment's measurement noise.
    LandmarkMeasure,
    /// The reset seeds of the landmark experiment's rollouts.
    LandmarkRollouts,
    /// The policy noise of the landmark experiment's rollouts, beside their reset seeds.
    LandmarkRolloutNoise,
}

/// The seed of the fixed stream `stream` for `seed`.
pub fn fixed(seed: u64, stream: Fixed) -> u64 {
    match stream {
        Fixed::EvalPolicyNoise => seed ^ 0xA5A5_5A5A_F00D_BEEF,
        Fixed::CollectionPolicyNoise => seed ^ 0x9E37_79B9_7F4A_7C15,
        Fixed::ExperimentTraining => seed.wrapping_add(1),
        Fixed::ExperimentSampling => seed.wrapping_add(2),
        Fixed::LandmarkStates => seed.wrapping_add(3),
        Fixed::LandmarkMeasure => seed.wrapping_add(4),
        Fixed::LandmarkRollouts => seed.wrapping_add(5),
        Fixed::LandmarkRolloutNoise => seed ^ 0x5EED,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::Rng;

    #[test]
    fn streams_are_repeatable_and_distinct() {
        let draw = |mut r: ChaCha8Rng| r.random::<u64>();
        assert_eq!(draw(rng(7, Stream::EnvReset, 3)), draw(rng(7, Stream::EnvReset, 3)));
        let mut seen = std::collections::HashSet::new();
        for seed in 0..4 {
            for stream in [Stream::EnvReset, Stream::ActorNoise, Stream::Learner, Stream::Evaluation] {
                for index in 0..50 {
                    assert!(seen.insert(seed_of(seed, stream, index)), "{seed} {stream:?} {index}");
                }
            }
            let resets: std::collections::HashSet<u64> =
                (0..4).flat_map(|j| (0..50).map(move |e| env_reset(seed, j, e))).collect();
            assert_eq!(resets.len(), 200, "env instances reset apart");
            assert_eq!(env_reset(seed, 0, 5), draw(rng(seed, Stream::EnvReset, 5)), "instance 0 as before");
            for agent in 0..6 {
                for seq in 0..50 {
                    assert!(seen.insert(draw(actor_noise(seed, agent, seq))), "{seed} {agent} {seq}");
                }
            }
        }
    }
}
