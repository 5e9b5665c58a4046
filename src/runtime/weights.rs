//! Weights distribution: the learner writes every agent's deployed policy into one
//! shared-memory sample; every actor evaluates it where it lies (no per-actor copy, no
//! serialization) and switches to a newer version only between steps.
use super::messages::{LayerDesc, MAX_LAYERS, PROTOCOL_VERSION, Topics, WeightsHeader, now_ns};
use super::ports::{self, Ipc, ix};
use crate::algo::deploy::{DeploySpec, DeployedWeights};
use crate::nn::{GeluKind, LayerShape, MlpLayout};
use anyhow::{Result, ensure};
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::port::update_connections::UpdateConnections;
use iceoryx2::prelude::*;
use iceoryx2::sample::Sample;

pub struct WeightsPublisher {
    publisher: Publisher<Ipc, [f32], WeightsHeader>,
    run_id: u64,
    version: u64,
}

impl WeightsPublisher {
    /// `floats`: size of every sample (the deployed networks never change shape in a
    /// run); `n_agents` sizes the sample pool (see [`ports::weights`]).
    pub fn new(
        node: &Node<Ipc>,
        topics: &Topics,
        run_id: u64,
        floats: usize,
        n_agents: usize,
    ) -> Result<Self> {
        let service = ports::weights(node, topics, n_agents)?;
        let publisher = ix(
            service
                .publisher_builder()
                .initial_max_slice_len(floats)
                .allocation_strategy(AllocationStrategy::Static)
                .create(),
            "weights publisher",
        )?;
        Ok(WeightsPublisher { publisher, run_id, version: 0 })
    }

    /// Continues numbering after `version` (a restarted learner).
    pub fn resume_from(&mut self, version: u64) {
        self.version = version;
    }

    /// Connects subscribers that appeared since the last send (a restarted actor) and
    /// hands them the latest sample from the history; sends do this implicitly.
    pub fn connect_new_subscribers(&self) -> Result<()> {
        ix(self.publisher.update_connections(), "update weights connections")
    }

    /// Publishes `w` as the next version; returns it.
    pub fn publish(&mut self, w: &DeployedWeights, updates: u64) -> Result<u64> {
        let mut sample = ix(self.publisher.loan_slice_uninit(w.flat.len()), "loan weights sample")?;
        self.version += 1;
        *sample.user_header_mut() = header(&w.spec, self.run_id, self.version, updates)?;
        let sample = sample.write_from_slice(&w.flat);
        ix(sample.send(), "send weights")?;
        Ok(self.version)
    }
}

fn header(spec: &DeploySpec, run_id: u64, version: u64, updates: u64) -> Result<WeightsHeader> {
    ensure!(spec.layout.layers.len() <= MAX_LAYERS, "networks deeper than {MAX_LAYERS} layers");
    let mut layers = [LayerDesc::default(); MAX_LAYERS];
    for (d, l) in layers.iter_mut().zip(&spec.layout.layers) {
        *d = LayerDesc { input: l.input as u32, output: l.output as u32, layer_norm: l.layer_norm as u32 };
    }
    Ok(WeightsHeader {
        protocol: PROTOCOL_VERSION,
        n_nets: spec.n_nets as u32,
        run_id,
        version,
        updates,
        published_ns: now_ns(),
        obs_width: spec.obs_width as u32,
        noise_width: spec.noise_width as u32,
        id_width: spec.id_width as u32,
        output_width: spec.output_width as u32,
        discrete: spec.discrete as u32,
        output_tanh: spec.output_tanh as u32,
        gelu: matches!(spec.gelu, GeluKind::Erf) as u32,
        layer_norm_eps: spec.layer_norm_eps,
        additive_noise_std: spec.additive_noise_std,
        temperature: spec.temperature,
        n_layers: spec.layout.layers.len() as u32,
        layers,
    })
}

/// The deployed policies' shape a weights header describes.
pub fn spec_of(h: &WeightsHeader) -> DeploySpec {
    DeploySpec {
        layout: MlpLayout {
            layers: h.layers[..h.n_layers as usize]
                .iter()
                .map(|l| LayerShape {
                    input: l.input as usize,
                    output: l.output as usize,
                    layer_norm: l.layer_norm != 0,
                })
                .collect(),
        },
        gelu: if h.gelu == 1 { GeluKind::Erf } else { GeluKind::Tanh },
        layer_norm_eps: h.layer_norm_eps,
        n_nets: h.n_nets as usize,
        obs_width: h.obs_width as usize,
        noise_width: h.noise_width as usize,
        id_width: h.id_width as usize,
        output_width: h.output_width as usize,
        discrete: h.discrete != 0,
        output_tanh: h.output_tanh != 0,
        additive_noise_std: h.additive_noise_std,
        temperature: h.temperature,
    }
}

/// An actor's view of the weights topic: holds the newest sample it has switched to.
pub struct WeightsSubscriber {
    subscriber: Subscriber<Ipc, [f32], WeightsHeader>,
    current: Option<Sample<Ipc, [f32], WeightsHeader>>,
    run_id: u64,
}

impl WeightsSubscriber {
    pub fn new(node: &Node<Ipc>, topics: &Topics, run_id: u64, n_agents: usize) -> Result<Self> {
        let service = ports::weights(node, topics, n_agents)?;
        let subscriber = ix(service.subscriber_builder().create(), "weights subscriber")?;
        Ok(WeightsSubscriber { subscriber, current: None, run_id })
    }

    /// Switches to the newest published sample, if one arrived; returns whether it
    /// switched. Call between steps only.
    pub fn refresh(&mut self) -> Result<bool> {
        let mut switched = false;
        while let Some(s) = ix(self.subscriber.receive(), "receive weights")? {
            let h = s.user_header();
            ensure!(
                h.protocol == PROTOCOL_VERSION,
                "weights speak protocol {}, expected {PROTOCOL_VERSION}",
                h.protocol
            );
            ensure!(h.run_id == self.run_id, "weights of another run");
            // Samples arrive in publish order, and a restarted learner's are newer than
            // its predecessor's even where its numbering (resumed from its checkpoint)
            // repeats: the newest received wins. Dropping the previous sample hands it
            // back to the learner's pool.
            self.current = Some(s);
            switched = true;
        }
        Ok(switched)
    }

    /// Current version (0 before any weights arrived).
    pub fn version(&self) -> u64 {
        self.current.as_ref().map_or(0, |s| s.user_header().version)
    }

    pub fn current(&self) -> Option<(&WeightsHeader, &[f32])> {
        self.current.as_ref().map(|s| (s.user_header(), s.payload()))
    }
}

/// The last weights a learner published, kept with its checkpoint, so that a resumed run's actors act with the
/// very weights they would have acted with (in lockstep, those of an earlier update than
/// the checkpoint's).
pub struct Published {
    pub version: u64,
    pub updates: u64,
    pub flat: Vec<f32>,
}

impl Published {
    pub fn save(&self, path: &std::path::Path) -> Result<()> {
        use safetensors::tensor::{Dtype, TensorView};
        let bytes: Vec<u8> = self.flat.iter().flat_map(|x| x.to_le_bytes()).collect();
        let view = TensorView::new(Dtype::F32, vec![self.flat.len()], &bytes)?;
        let meta = std::collections::HashMap::from([
            ("version".to_string(), self.version.to_string()),
            ("updates".to_string(), self.updates.to_string()),
        ]);
        let out = safetensors::serialize([("flat", view)], Some(meta))?;
        crate::fsutil::atomic_write(path, &out)
    }

    /// `None` if there is no file at `p`.
    pub fn load(p: &std::path::Path) -> Result<Option<Self>> {
        use anyhow::Context;
        if !p.exists() {
            return Ok(None);
        }
        let bytes = std::fs::read(p).with_context(|| format!("read {}", p.display()))?;
        let bad = || anyhow::anyhow!("{} is not a published-weights file", p.display());
        let (_, header) = safetensors::SafeTensors::read_metadata(&bytes).map_err(|_| bad())?;
        let meta = header.metadata().as_ref().ok_or_else(bad)?;
        let num = |k: &str| meta.get(k).and_then(|v| v.parse::<u64>().ok()).ok_or_else(bad);
        let (version, updates) = (num("version")?, num("updates")?);
        let st = safetensors::SafeTensors::deserialize(&bytes).map_err(|_| bad())?;
        let flat = st.tensor("flat").map_err(|_| bad())?;
        let flat =
            flat.data().chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect();
        Ok(Some(Published { version, updates, flat }))
    }
}
