//! A run stopped at a checkpoint and resumed ends bit for bit where the uninterrupted run
//! ends: same weights, same normaliser, same episodes. Two actor threads, Environment 4 (so
//! dynamic obstacles and LiDAR noise are part of the state), checkpoints written to disk.

use std::sync::atomic::AtomicBool;

use learner::{Checkpoint, PpoConfig, TrainConfig, Trainer};
use policy::{PolicyBlob, flat_parameters};

/// Steps of one update: actors × envs × horizon.
const UPDATE: u64 = 2 * 4 * 32;

fn config(steps: u64) -> TrainConfig {
    TrainConfig {
        env: 4,
        episodes: None,
        steps: Some(steps),
        preset: "16,16".into(),
        actors: 2,
        envs_per_actor: 4,
        horizon: 32,
        seed: 9,
        max_policy_lag: 0,
        checkpoint_every: 2,
        ppo: PpoConfig {
            epochs: 2,
            minibatches: 2,
            // Short enough that the actor learns, and its Adam state is checkpointed, before
            // the stop after 3 updates.
            critic_warmup_updates: 2,
            ..PpoConfig::default()
        },
        ..TrainConfig::default()
    }
}

fn run(trainer: &mut Trainer) {
    trainer.run(&AtomicBool::new(false), |_| {}).unwrap();
}

/// Weights of actor and critic (encodings also carry random parameter ids, so bytes of equal
/// models differ; values must not).
fn weights(trainer: &Trainer) -> Vec<f32> {
    flat_parameters(&trainer.model())
}

#[test]
fn a_seeded_run_is_deterministic() {
    let mut a = Trainer::new(config(4 * UPDATE)).unwrap();
    run(&mut a);
    let mut b = Trainer::new(config(4 * UPDATE)).unwrap();
    run(&mut b);
    assert!(weights(&a) == weights(&b), "same seed, different weights");
    assert_eq!(a.episodes(), b.episodes());
    let mut c = Trainer::new(TrainConfig {
        seed: 10,
        ..config(4 * UPDATE)
    })
    .unwrap();
    run(&mut c);
    assert!(weights(&a) != weights(&c), "the seed must matter");
}

/// Trains `cfg` to the end in one go, and again stopped (Ctrl-C's flag) after 3 updates,
/// checkpointed and resumed with `budget` (None: the same); returns both trainers.
fn whole_and_resumed(
    cfg: TrainConfig,
    first_budget: u64,
    budget: Option<u64>,
) -> (Trainer, Trainer) {
    let mut whole = Trainer::new(TrainConfig {
        steps: Some(budget.unwrap_or(first_budget)),
        ..cfg.clone()
    })
    .unwrap();
    run(&mut whole);

    let saved = stopped_after_three_updates(TrainConfig {
        steps: Some(first_budget),
        ..cfg
    });
    assert_eq!(saved.state.version, 3);
    assert!(saved.state.exact);
    assert_eq!(saved.state.actors.len(), 2);

    let mut second = Trainer::resume(saved, None, budget).unwrap();
    run(&mut second);
    (whole, second)
}

#[test]
fn resume_from_a_checkpoint_equals_the_uninterrupted_run() {
    // The defaults anneal the learning rate over the budget: stopped and resumed with the
    // same budget, the schedule and so the run are the uninterrupted one's.
    let cfg = config(7 * UPDATE);
    assert!(cfg.ppo.anneal_lr);
    let (whole, second) = whole_and_resumed(cfg, 7 * UPDATE, None);
    assert_resumed_equals_whole(&whole, &second);
}

#[test]
fn a_run_stopped_in_the_critics_warm_up_resumes_into_the_actors_first_steps_exactly() {
    // Stopped after 3 updates of a 5-update warm-up: the checkpoint holds no Adam moments for
    // the actor, and the resumed run starts them where the uninterrupted one does.
    let mut cfg = config(7 * UPDATE);
    cfg.ppo.critic_warmup_updates = 5;
    let (whole, second) = whole_and_resumed(cfg, 7 * UPDATE, None);
    assert_resumed_equals_whole(&whole, &second);
}

#[test]
fn a_longer_budget_on_resume_continues_exactly_with_a_constant_learning_rate() {
    // A new budget changes an annealed schedule from that point on, by design; with a
    // constant rate the resumed run is the longer run.
    let mut cfg = config(3 * UPDATE);
    cfg.ppo.anneal_lr = false;
    let (whole, second) = whole_and_resumed(cfg, 3 * UPDATE, Some(7 * UPDATE));
    assert_resumed_equals_whole(&whole, &second);
}

fn assert_resumed_equals_whole(whole: &Trainer, second: &Trainer) {
    assert_eq!(second.checkpoint().unwrap().state.version, 7);
    assert_eq!(whole.episodes(), second.episodes());
    assert!(!whole.episodes().is_empty());
    assert!(
        weights(whole) == weights(second),
        "resumed weights differ from the uninterrupted run"
    );
    let (a, b) = (whole.checkpoint().unwrap(), second.checkpoint().unwrap());
    assert!(
        a.state == b.state,
        "normaliser, scaler, RNG or counters differ"
    );
}

#[test]
fn a_broken_or_foreign_checkpoint_is_a_clear_error() {
    let dir = tempfile::tempdir().unwrap();
    let ckpt = dir.path().join("checkpoint");
    let mut t = Trainer::new(config(UPDATE)).unwrap();
    t.checkpoint_to(&ckpt);
    run(&mut t);

    let json = ckpt.join("learner.json");
    let text = std::fs::read_to_string(&json).unwrap();
    std::fs::write(
        &json,
        text.replace("\"format_version\":2", "\"format_version\":99"),
    )
    .unwrap();
    let err = Checkpoint::load(&ckpt).unwrap_err().to_string();
    assert!(err.contains("format 99"), "{err}");

    std::fs::write(&json, "{\"format_version\":1,\"config\":{}}").unwrap();
    let err = Checkpoint::load(&ckpt).unwrap_err().to_string();
    assert!(err.contains("not a fuzzynav learner state"), "{err}");

    std::fs::write(&json, text).unwrap();
    std::fs::write(ckpt.join("model.bpk"), b"garbage").unwrap();
    let err = Trainer::resume(Checkpoint::load(&ckpt).unwrap(), None, None)
        .err()
        .expect("a corrupt model must not load")
        .to_string();
    assert!(err.contains("model.bpk"), "{err}");

    std::fs::remove_file(ckpt.join("optimizer.bpk")).unwrap();
    let err = Checkpoint::load(&ckpt).unwrap_err().to_string();
    assert!(err.contains("optimizer.bpk"), "{err}");
}

/// Resuming a run that has already spent its budget trains nothing, starts no actor that
/// could fail on a closed channel, and reports where the run stands, not zeros.
#[test]
fn resuming_a_finished_run_reports_it_as_it_stands() {
    let mut a = Trainer::new(config(2 * UPDATE)).unwrap();
    run(&mut a);
    let (version, steps) = (a.version(), a.episodes().len());
    let mut b = Trainer::resume(a.checkpoint().unwrap(), None, None).unwrap();
    for _ in 0..3 {
        let summary = b.run(&AtomicBool::new(false), |_| {}).unwrap();
        assert_eq!(summary.last.version, version);
        assert_eq!(summary.last.env_steps, 2 * UPDATE);
        assert_eq!(summary.last.episodes as usize, steps);
    }
    assert!(weights(&a) == weights(&b));
}

/// A format-1 checkpoint keeps Table 3 as one letter per episode — or, older still, holds
/// every episode and no letters: either resumes with the same Table 3 as the format-2
/// checkpoint of the same run. Letters other than A, C and T, and a format-2 Table 3 whose
/// counters disagree, are refused by name; so is a budget below the episodes trained.
#[test]
fn an_older_checkpoint_resumes_with_the_same_table3_and_a_forged_one_is_refused() {
    let mut a = Trainer::new(config(2 * UPDATE)).unwrap();
    run(&mut a);
    let now = a.checkpoint().unwrap();
    let table3 = now.state.table3.clone().unwrap();
    assert_eq!(table3.episodes(), now.state.episodes.len());
    assert!(now.state.outcomes.is_empty());
    let mut old = now.clone();
    old.state.format_version = 1;
    old.state.table3 = None;
    old.state.outcomes = table3_letters(&now);
    let b = Trainer::resume(old.clone(), None, None).unwrap();
    assert_eq!(b.checkpoint().unwrap().state, now.state);
    old.state.outcomes.clear();
    let b = Trainer::resume(old.clone(), None, None).unwrap();
    assert_eq!(b.checkpoint().unwrap().state, now.state);

    old.state.outcomes = "AXT".into();
    let e = Trainer::resume(old.clone(), None, None)
        .err()
        .unwrap()
        .to_string();
    assert!(e.contains("`X`"), "{e}");

    let mut forged = now.clone();
    let mut json = serde_json::to_value(&forged.state.table3).unwrap();
    json["episodes"] = serde_json::json!(1_000_000);
    forged.state.table3 = serde_json::from_value(json).unwrap();
    let e = Trainer::resume(forged, None, None)
        .err()
        .unwrap()
        .to_string();
    assert!(e.contains("Table 3"), "{e}");

    let trained = table3.episodes() as u64;
    if trained > 1 {
        let e = Trainer::resume(now.clone(), Some(trained - 1), None)
            .err()
            .unwrap()
            .to_string();
        assert!(e.contains(&format!("trained {trained} episodes")), "{e}");
    }

    // A learner.json naming a network its policy does not hold is refused before a model
    // of that size is allocated (16 layers of 65 536 units would be 256 GB).
    old.state.outcomes.clear();
    old.state.config.preset = vec!["65536"; 16].join(",");
    let e = Trainer::resume(old, None, None).err().unwrap().to_string();
    assert!(e.contains("policy.blob holds"), "{e}");
}

/// The run's outcomes as format-1 letters, from the episodes a run without an episode log
/// keeps.
fn table3_letters(c: &Checkpoint) -> String {
    c.state
        .episodes
        .iter()
        .map(|e| match e.outcome {
            proto::EpisodeOutcome::Arrived => 'A',
            proto::EpisodeOutcome::Crashed => 'C',
            proto::EpisodeOutcome::Timeout => 'T',
        })
        .collect()
}

fn validating(cfg: TrainConfig) -> TrainConfig {
    TrainConfig {
        validation_episodes: 3,
        validate_every: 2,
        ..cfg
    }
}

/// A run that validates keeps the policy of its best validation — the latest of the best
/// scores — and reports it; the selection is part of the checkpoint, so a resumed run
/// selects as the uninterrupted one does.
#[test]
fn validation_selects_the_best_scoring_policy_and_resumes_with_it() {
    let mut t = Trainer::new(validating(config(7 * UPDATE))).unwrap();
    let mut seen = Vec::new();
    let summary = t
        .run(&AtomicBool::new(false), |p| {
            seen.extend(p.validation.clone())
        })
        .unwrap();
    // Every second update and the last: versions 2, 4, 6 and 7.
    assert_eq!(
        seen.iter().map(|v| v.version).collect::<Vec<_>>(),
        [2, 4, 6, 7]
    );
    let best = seen.iter().map(|v| v.score()).max().unwrap();
    let want = seen.iter().rev().find(|v| v.score() == best).unwrap();
    assert_eq!(summary.selected.as_ref(), Some(want));
    let blob = policy::PolicyBlob::decode(&t.selected_policy_blob()).unwrap();
    assert_eq!(blob.header.version, want.version);

    let (whole, second) = whole_and_resumed(validating(config(7 * UPDATE)), 7 * UPDATE, None);
    assert_resumed_equals_whole(&whole, &second);
    // By value: blob encodings carry random parameter ids.
    let selected = |t: &Trainer| {
        let blob = policy::PolicyBlob::decode(&t.selected_policy_blob()).unwrap();
        let actor = blob.actor(&policy::Device::default()).unwrap();
        (blob.header.version, flat_parameters(&actor))
    };
    assert!(selected(&whole) == selected(&second));
}

/// A curriculum collects its first episodes in the warm-up environment and the rest in the
/// run's, and a run stopped during the warm-up resumes into the same run.
#[test]
fn a_curriculum_warms_up_in_its_environment_then_moves_on_and_resumes_exactly() {
    let cfg = TrainConfig {
        episodes: Some(40),
        steps: None,
        warmup_env: 1,
        warmup_episodes: 12,
        ..config(0)
    };
    let mut t = Trainer::new(cfg.clone()).unwrap();
    assert_eq!(t.phase_env(), 1);
    run(&mut t);
    assert_eq!(t.phase_env(), 4);
    let envs: Vec<u8> = t.episodes().iter().map(|e| e.env).collect();
    let warm = envs.iter().take_while(|&&e| e == 1).count();
    assert!(warm >= 12, "{envs:?}");
    assert!(
        envs[warm..].iter().all(|&e| e == 4) && envs.len() > warm,
        "{envs:?}"
    );

    let (whole, second) = whole_and_resumed_by_episodes(cfg);
    assert_eq!(whole.episodes(), second.episodes());
    assert!(
        weights(&whole) == weights(&second),
        "resumed weights differ"
    );
    assert!(whole.checkpoint().unwrap().state == second.checkpoint().unwrap().state);
}

/// [`whole_and_resumed`] for an episode budget: stopped after 3 updates, resumed to the end.
fn whole_and_resumed_by_episodes(cfg: TrainConfig) -> (Trainer, Trainer) {
    let mut whole = Trainer::new(cfg.clone()).unwrap();
    run(&mut whole);
    let mut second = Trainer::resume(stopped_after_three_updates(cfg), None, None).unwrap();
    run(&mut second);
    (whole, second)
}

/// The checkpoint a run of `cfg` writes when Ctrl-C's flag stops it after 3 updates.
fn stopped_after_three_updates(cfg: TrainConfig) -> Checkpoint {
    let dir = tempfile::tempdir().unwrap();
    let ckpt = dir.path().join("checkpoint");
    let mut first = Trainer::new(cfg).unwrap();
    first.checkpoint_to(&ckpt);
    let stop = AtomicBool::new(false);
    first
        .run(&stop, |p| {
            if p.version == 3 {
                stop.store(true, std::sync::atomic::Ordering::Relaxed);
            }
        })
        .unwrap();
    Checkpoint::load(&ckpt).unwrap()
}

/// A checkpoint's policy names the revision of the controller under its network; a resumed
/// run learns on top of that one, not the build's newest, and the blobs it writes say so.
#[test]
fn a_resumed_run_keeps_the_controller_revision_it_was_trained_on() {
    use policy::prior::{FIRST_REVISION, PRIOR_REVISION};
    let revision = |blob: &[u8]| PolicyBlob::decode(blob).unwrap().header.prior_revision;
    let mut a = Trainer::new(config(2 * UPDATE)).unwrap();
    run(&mut a);
    let mut ckpt = a.checkpoint().unwrap();
    assert_eq!(revision(&ckpt.policy), PRIOR_REVISION);
    let mut old = PolicyBlob::decode(&ckpt.policy).unwrap();
    old.header.prior_revision = FIRST_REVISION;
    ckpt.policy = old.encode();
    let mut b = Trainer::resume(ckpt, None, Some(3 * UPDATE)).unwrap();
    run(&mut b);
    assert_eq!(revision(&b.policy_blob()), FIRST_REVISION);
    assert_eq!(revision(&b.checkpoint().unwrap().policy), FIRST_REVISION);
    assert_eq!(
        b.checkpoint().unwrap().state.config.prior_revision,
        FIRST_REVISION
    );
    // A fresh run trains on the revision its config names.
    let mut c = Trainer::new(TrainConfig {
        prior_revision: 3,
        ..config(2 * UPDATE)
    })
    .unwrap();
    run(&mut c);
    assert_eq!(revision(&c.checkpoint().unwrap().policy), 3);
}
