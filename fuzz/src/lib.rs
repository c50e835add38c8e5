//! # fuzzynav-fuzz — every byte a peer or a user hands fuzzynav, fuzzed
//!
//! One function per target, each taking arbitrary bytes through a decoder or parser the
//! way the system does and then through what would act on the result; none may panic,
//! hang or allocate without bound, whatever the bytes:
//!
//! | target | bytes | then |
//! | --- | --- | --- |
//! | [`rollout_chunk`] | a protobuf `RolloutChunk` (gRPC upload) | conversion and validation |
//! | [`shm_frames`] | a shared-memory rollout or policy frame | validation |
//! | [`policy_blob`] | a policy blob (checkpoint, `serve --checkpoint`, a broadcast) | the actor built from it, and `LoadedPolicy` |
//! | [`checkpoint`] | a checkpoint's `learner.json` | a trainer resumed from it |
//! | [`train_config`] | a run config (TOML) | its validation |
//! | [`scenario`] | a `navsim replay` scenario (JSON) | — |
//! | [`fuzzy_spec`] | a fuzzy reward spec, a Mamdani system, a world config (TOML) | — |
//! | [`hub_ingest`] | a protobuf chunk from a registered actor | the hub's admission |
//!
//! `cargo fuzz run fuzz_<target>` (nightly, `--features libfuzzer` is implied by the
//! targets' `required-features`) fuzzes one with coverage guidance from the corpus in
//! `fuzz/corpus/<target>/`; `cargo run -p fuzzynav-fuzz --example seed_corpus` writes the
//! [`seeds`] there. On stable, `fuzz/tests/replay.rs` (part of the suite) replays the corpus
//! and a seeded run of mutations of every seed through every target.

use std::sync::{Arc, OnceLock};

use prost::Message;

use learner::hub::{Hub, HubConfig, Via};
use learner::{Checkpoint, LearnerState, TrainConfig, Trainer};
use policy::{Device, LoadedPolicy, PolicyBlob};
use proto::shm::{decode_policy, decode_rollout};
use proto::{RolloutChunk, pb};
use sim_core::{ACTION_DIM, FuzzyReward, MamdaniEngine, STATE_DIM, Scenario, SimConfig};

/// A fuzz target: arbitrary bytes in, nothing out, never a panic.
pub type Target = fn(&[u8]);

/// Every target, by name, for the replay and the corpus writer.
pub const TARGETS: [(&str, Target); 8] = [
    ("rollout_chunk", rollout_chunk),
    ("shm_frames", shm_frames),
    ("policy_blob", policy_blob),
    ("checkpoint", checkpoint),
    ("train_config", train_config),
    ("scenario", scenario),
    ("fuzzy_spec", fuzzy_spec),
    ("hub_ingest", hub_ingest),
];

/// A protobuf rollout chunk, converted and validated as the gRPC service does.
pub fn rollout_chunk(data: &[u8]) {
    if let Some(chunk) = decode_chunk(data) {
        let _ = chunk.validate();
    }
}

/// A shared-memory rollout frame, validated as the shm hub does, and a policy frame.
pub fn shm_frames(data: &[u8]) {
    if let Ok(chunk) = decode_rollout(data) {
        let _ = chunk.validate();
    }
    let _ = decode_policy(data);
}

/// A policy blob, decoded, its actor built, and loaded for inference as actors and
/// `learner serve` load one; a loaded policy then answers a state.
pub fn policy_blob(data: &[u8]) {
    let device = Device::default();
    if let Ok(blob) = PolicyBlob::decode(data) {
        let _ = blob.actor(&device);
    }
    if let Ok(policy) = LoadedPolicy::from_blob(data, STATE_DIM, ACTION_DIM, &device) {
        let _ = policy.means(&[0.5; STATE_DIM], &device);
    }
}

/// A checkpoint's `learner.json` beside a valid model, optimiser and policy, resumed into
/// a trainer as `learner train --resume` does.
pub fn checkpoint(data: &[u8]) {
    let Ok(state) = serde_json::from_slice::<LearnerState>(data) else {
        return;
    };
    let base = base_checkpoint();
    let _ = Trainer::resume(
        Checkpoint {
            state,
            ..base.clone()
        },
        None,
        None,
    );
}

/// A run config, parsed and validated as `learner train --config` does.
pub fn train_config(data: &[u8]) {
    if let Some(cfg) = text(data).and_then(|t| toml::from_str::<TrainConfig>(t).ok()) {
        let _ = cfg.validate();
    }
}

/// A replay scenario, parsed as `navsim replay` does.
pub fn scenario(data: &[u8]) {
    if let Some(t) = text(data) {
        let _ = Scenario::from_json(t);
    }
}

/// A fuzzy reward spec, a bare Mamdani system and a world config, parsed and validated.
pub fn fuzzy_spec(data: &[u8]) {
    if let Some(t) = text(data) {
        let _ = FuzzyReward::from_toml(t);
        let _ = MamdaniEngine::from_toml(t);
        let _ = SimConfig::from_toml(t);
    }
}

/// A protobuf chunk admitted by a hub that knows its sender, as every transport's chunks
/// are: nothing it holds may panic it.
pub fn hub_ingest(data: &[u8]) {
    static HUB: OnceLock<Arc<Hub>> = OnceLock::new();
    let hub = HUB.get_or_init(|| {
        let cfg = HubConfig::for_run(&TrainConfig::default(), 1).expect("the default run");
        let hub = Hub::new(cfg);
        hub.register_in_process(0);
        hub
    });
    if let Some(mut chunk) = decode_chunk(data) {
        // The hub's session is random; a chunk naming none (the seed's) is given it, so that
        // the checks behind the session are reached.
        if chunk.learner_session == 0 {
            chunk.learner_session = hub.session();
        }
        let _ = hub.admit(chunk, Via::Grpc);
    }
}

/// Valid inputs of `target`, from which fuzzing and the replay start.
pub fn seeds(target: &str) -> Vec<Vec<u8>> {
    match target {
        "rollout_chunk" | "hub_ingest" => vec![pb::RolloutChunk::from(sample_chunk()).encode_to_vec()],
        "shm_frames" => {
            let chunk = sample_chunk();
            let mut frame = vec![0u8; proto::shm::rollout_frame_len(&chunk)];
            proto::shm::write_rollout(&chunk, &mut frame);
            vec![frame]
        }
        "policy_blob" => vec![base_checkpoint().policy.clone()],
        "checkpoint" => {
            vec![serde_json::to_vec(&base_checkpoint().state).expect("a state serialises")]
        }
        "train_config" => vec![
            toml::to_string(&TrainConfig::default())
                .expect("the default config serialises")
                .into_bytes(),
            include_bytes!("../../configs/default.toml").to_vec(),
        ],
        "scenario" => vec![
            br#"{"env": 4, "robot": [0.5, -1.0, 0.3], "goal": [2.0, 2.5], "dynamic": [[0.7, 1], [0.9, -1]], "noise": 0.0, "seed": 3, "actions": [[1.0, 0.0], [0.5, -0.5]]}"#.to_vec(),
        ],
        "fuzzy_spec" => vec![
            include_bytes!("../../configs/fuzzy/progress.toml").to_vec(),
            include_bytes!("../../configs/fuzzy/paper.toml").to_vec(),
        ],
        other => panic!("no fuzz target `{other}`"),
    }
}

fn decode_chunk(data: &[u8]) -> Option<RolloutChunk> {
    RolloutChunk::try_from(pb::RolloutChunk::decode(data).ok()?).ok()
}

fn text(data: &[u8]) -> Option<&str> {
    std::str::from_utf8(data).ok()
}

/// A small trainer's checkpoint: the model, optimiser and policy the `checkpoint` target's
/// states are resumed with.
fn base_checkpoint() -> &'static Checkpoint {
    static BASE: OnceLock<Checkpoint> = OnceLock::new();
    BASE.get_or_init(|| {
        let trainer = Trainer::new(TrainConfig {
            preset: "8".into(),
            ..TrainConfig::default()
        })
        .expect("a small trainer");
        trainer.checkpoint().expect("a fresh trainer's checkpoint")
    })
}

/// A valid chunk of actor 0 (the transport benchmark's), two environments × three steps,
/// the second environment's episode crashing at its last step — so that the seed carries
/// an episode report.
fn sample_chunk() -> RolloutChunk {
    let mut chunk = learner::bench_transport::synthetic_chunk(2, 3);
    chunk.rewards[5] = -1000.0;
    chunk.terminated[5] = 1;
    chunk.episodes.push(proto::EpisodeReport {
        env: 1,
        outcome: proto::EpisodeOutcome::Crashed,
        crash_cause: Some("contact".into()),
        episode_return: -998.0,
        length: 3,
        arrival_time: None,
        distance_travelled: 0.05,
    });
    chunk
}
