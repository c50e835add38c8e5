//! `learner train` and `learner eval` as a user runs them: real processes, a real run
//! directory, bad input refused, and the faults a run must survive — SIGKILL during a
//! checkpoint save, a full disk.

use std::process::Command;

mod common;

fn learner(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_fuzzynav-learner"))
        .args(args)
        .output()
        .expect("learner runs")
}

#[test]
fn train_writes_a_run_directory_and_eval_reads_it() {
    let dir = std::env::temp_dir().join(format!("learner-cli-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let run = dir.to_str().unwrap();
    let o = learner(&[
        "train",
        "--env",
        "2",
        "--steps",
        "4096",
        "--envs-per-actor",
        "8",
        "--horizon",
        "64",
        "--seed",
        "9",
        "--run-dir",
        run,
        "--quiet",
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let out = String::from_utf8_lossy(&o.stdout);
    assert!(
        out.contains("Table 3") && out.contains("ALL") && out.contains("L100"),
        "{out}"
    );
    for f in [
        "config.toml",
        "updates.jsonl",
        "episodes.csv",
        "policy.blob",
        "summary.json",
    ] {
        assert!(dir.join(f).exists(), "{f} missing");
    }
    let updates = std::fs::read_to_string(dir.join("updates.jsonl")).unwrap();
    assert_eq!(
        updates.lines().count(),
        8,
        "4096 steps / (8 envs × 64 steps) = 8 updates"
    );
    // Without --quiet a user sees the progress bar and the tables, not the local actor's
    // INFO lines.
    let interactive = tempfile::tempdir().unwrap();
    let o = Command::new(env!("CARGO_BIN_EXE_fuzzynav-learner"))
        .args([
            "train",
            "--env",
            "1",
            "--steps",
            "1024",
            "--envs-per-actor",
            "8",
        ])
        .args(["--horizon", "64", "--run-dir"])
        .arg(interactive.path().join("run"))
        .env_remove("RUST_LOG")
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success(), "{err}");
    assert!(!err.contains(" INFO "), "{err}");
    let last: serde_json::Value = serde_json::from_str(updates.lines().last().unwrap()).unwrap();
    assert_eq!(last["version"], 8);
    let saved: toml::Value =
        toml::from_str(&std::fs::read_to_string(dir.join("config.toml")).unwrap()).unwrap();
    assert_eq!(saved["env"].as_integer(), Some(2));

    let o = learner(&[
        "eval",
        "--checkpoint",
        run,
        "--env",
        "2",
        "--episodes",
        "5",
        "--json",
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(v["policy_version"], 8);
    assert_eq!(v["table4"]["episodes"], 5);

    // Resuming continues the same run: 4 more updates appended, the config kept.
    assert!(dir.join("checkpoint/learner.json").exists());
    let o = learner(&["train", "--resume", run, "--steps", "6144", "--quiet"]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let updates = std::fs::read_to_string(dir.join("updates.jsonl")).unwrap();
    assert_eq!(updates.lines().count(), 12);
    let last: serde_json::Value = serde_json::from_str(updates.lines().last().unwrap()).unwrap();
    assert_eq!(last["version"], 12);
    assert_eq!(last["env_steps"], 6144);
    let o = learner(&["train", "--resume", run, "--env", "3", "--steps", "9000"]);
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains("'--resume <RUN_DIR>' cannot be used with '--env <ENV>'"),
        "{err}"
    );
    let o = learner(&["train", "--run-dir", run, "--steps", "512"]);
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("--resume"), "{err}");

    // Figures 5–8 of the run, and one test episode drawn (Figures 10–12).
    let o = learner(&["report", run]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    for f in [
        "fig5_reward.png",
        "fig6_arrival_rate.png",
        "fig7_crash_rate.png",
        "fig8_score.png",
    ] {
        let png = std::fs::read(dir.join("plots").join(f)).unwrap();
        assert!(png.starts_with(b"\x89PNG"), "{f}");
    }
    let stem = dir.join("episode");
    let o = learner(&[
        "render",
        "--checkpoint",
        run,
        "--env",
        "2",
        "--out",
        stem.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(stem.with_extension("png").exists() && stem.with_extension("svg").exists());

    // A damaged blob is refused with a message, not a panic.
    let mut blob = std::fs::read(dir.join("policy.blob")).unwrap();
    let mid = blob.len() / 2;
    blob[mid] ^= 0xFF;
    std::fs::write(dir.join("policy.blob"), &blob).unwrap();
    let o = learner(&["eval", "--checkpoint", run, "--episodes", "1"]);
    assert!(!o.status.success());
    assert!(
        String::from_utf8_lossy(&o.stderr).contains("checksum"),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );

    // So is a damaged config.toml: it decides the test world, so no silent defaults.
    std::fs::write(dir.join("config.toml"), "env = \"four\"\n").unwrap();
    let o = learner(&["eval", "--checkpoint", run, "--episodes", "1"]);
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("config.toml"), "{err}");
}

/// A run that validates writes the policy validation chose as `policy.blob` (what `eval`,
/// `serve` and sweeps read) and its last policy beside it; `summary.json` and
/// `updates.jsonl` say which validations there were. The network alone (no prior, with the
/// egocentric encoding it needs) at the paper's learning rate and without the critic's
/// warm-up, so that every update moves the policy: with this seed its best validation is an
/// earlier policy than its last, which the test needs.
#[test]
fn a_validating_run_writes_the_selected_policy_and_the_last_one() {
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("run");
    let config = dir.path().join("run.toml");
    std::fs::write(
        &config,
        "env = 1\nsteps = 4096\nenvs_per_actor = 8\nhorizon = 64\npreset = \"16\"\n\
         transport = \"inproc\"\nvalidation_episodes = 4\nvalidate_every = 3\nseed = 5\n\
         prior = \"none\"\nencoding = \"egocentric\"\n[ppo]\nlearning_rate = 1e-4\n\
         critic_warmup_updates = 0\n",
    )
    .unwrap();
    let o = learner(&[
        "train",
        "--quiet",
        "--config",
        config.to_str().unwrap(),
        "--run-dir",
        run.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let summary: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(run.join("summary.json")).unwrap()).unwrap();
    let chosen = summary["selected"]["version"].as_u64().unwrap();
    let updates = std::fs::read_to_string(run.join("updates.jsonl")).unwrap();
    let validated: Vec<u64> = updates
        .lines()
        .map(|l| serde_json::from_str::<serde_json::Value>(l).unwrap())
        .filter_map(|u| u["validation"]["version"].as_u64())
        .collect();
    assert_eq!(validated, [3, 6, 8], "every third update and the last of 8");
    assert!(validated.contains(&chosen));
    assert_ne!(
        chosen, 8,
        "this seed's best validation is an earlier policy than its last"
    );
    let version = |file: &str| {
        let o = learner(&[
            "eval",
            "--checkpoint",
            run.join(file).to_str().unwrap(),
            "--episodes",
            "1",
            "--json",
        ]);
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        serde_json::from_slice::<serde_json::Value>(&o.stdout).unwrap()["policy_version"]
            .as_u64()
            .unwrap()
    };
    assert_eq!(version("policy.blob"), chosen);
    assert_eq!(version("policy-final.blob"), 8);
}

/// `learner soak` for half a minute with a remote actor SIGKILLed every 3 s: training goes
/// on through the churn, and nothing a departed actor held stays behind — open files,
/// threads and metric series are what they were after the warm-up (within the one or two
/// series a slow start can add late, far below one per churned actor), the checkpoint grows
/// by no more than the digits of its growing numbers, and resident memory stays within a bound set from measurement
/// (+1.7 % over 40 s and +1.4 % over 60 s here; an hour's figures are in docs/operations.md).
#[test]
fn a_soak_with_churning_actors_leaks_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("soak");
    let o = learner(&[
        "soak",
        "--seconds",
        "30",
        "--churn-seconds",
        "3",
        "--sample-seconds",
        "2",
        "--remote-actors",
        "2",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let s: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("soak.json")).unwrap()).unwrap();
    let (warm, last) = (&s["warm"], &s["last"]);
    let n = |v: &serde_json::Value, k: &str| v[k].as_u64().unwrap();
    assert!(n(&s, "actors_killed") >= 5, "{s}");
    assert!(
        n(last, "version") > n(warm, "version") + 10,
        "training stalled: {s}"
    );
    assert!(n(last, "fds") <= n(warm, "fds") + 4, "open files grew: {s}");
    assert!(
        n(last, "threads") <= n(warm, "threads") + 2,
        "threads grew: {s}"
    );
    // A series or two may first appear after the warm-up on a loaded machine (the first
    // checkpoint's timing); series of each actor would add one per churned actor.
    assert!(
        n(last, "series") <= n(warm, "series") + 2,
        "metric series grew: {s}"
    );
    // 1 KiB for numbers printed a digit longer and Table 3's last 100 outcomes, which fill
    // up once; the running return of every actor ever seen (≈ 300 bytes each) and one
    // outcome letter per episode were what grew before.
    assert!(
        n(last, "checkpoint_bytes") <= n(warm, "checkpoint_bytes") + 1024,
        "the checkpoint grew with the run: {s}"
    );
    // The fused update's write-back once leaked ≈ 18 KB an update: +56 % in these 30 s on
    // a fast machine, ≈ +20 % on one five times slower.
    assert!(s["rss_growth_percent"].as_f64().unwrap() < 10.0, "{s}");
    let samples = std::fs::read_to_string(out.join("soak.jsonl")).unwrap();
    assert!(samples.lines().count() >= 10, "{samples}");
    // A second soak into the same directory is refused: nothing stored is overwritten.
    let o = learner(&["soak", "--seconds", "10", "--out", out.to_str().unwrap()]);
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("already holds"));
}

#[test]
fn bench_reports_the_breakdown_as_json() {
    let o = learner(&[
        "bench",
        "--preset",
        "8",
        "--envs-per-actor",
        "2",
        "--horizon",
        "8",
        "--updates",
        "1",
        "--no-loop",
        "--json",
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(v["batch"], 16);
    assert!(v["breakdown_env_steps_per_second"].as_f64().unwrap() > 0.0);
    for phase in ["simulation", "inference", "assemble", "update", "broadcast"] {
        assert!(v["share"][phase].as_f64().is_some(), "{phase}");
    }
    assert!(v["loop_env_steps_per_second"].is_null());

    // Without shape flags the bench times the update a training run performs.
    let o = learner(&["bench", "--updates", "1", "--no-loop", "--json"]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    let train = learner::config::TrainConfig::default();
    assert_eq!(v["envs"], train.envs_per_actor);
    assert_eq!(v["horizon"], train.horizon);
    assert_eq!(v["batch"], train.envs_per_actor * train.horizon);
}

#[test]
fn bad_flags_and_configs_are_refused() {
    let o = learner(&["train", "--env", "7"]);
    assert_eq!(o.status.code(), Some(2));
    let o = learner(&[
        "train",
        "--preset",
        "huge",
        "--steps",
        "10",
        "--run-dir",
        std::env::temp_dir().join("learner-bad").to_str().unwrap(),
    ]);
    assert!(!o.status.success());
    assert!(
        String::from_utf8_lossy(&o.stderr).contains("preset"),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
    let cfg = std::env::temp_dir().join(format!("learner-bad-{}.toml", std::process::id()));
    std::fs::write(&cfg, "[ppo]\nlearning_rat = 1.0\n").unwrap();
    let o = learner(&["train", "--config", cfg.to_str().unwrap()]);
    assert!(!o.status.success());
    assert!(
        String::from_utf8_lossy(&o.stderr).contains("learning_rat"),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
    // A curriculum over actor processes is refused before a run directory is made.
    let run = std::env::temp_dir().join(format!("learner-bad-run-{}", std::process::id()));
    std::fs::write(&cfg, "warmup_episodes = 10\n").unwrap();
    let o = learner(&[
        "train",
        "--config",
        cfg.to_str().unwrap(),
        "--run-dir",
        run.to_str().unwrap(),
    ]);
    assert!(!o.status.success());
    assert!(
        String::from_utf8_lossy(&o.stderr).contains("inproc"),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
    assert!(!run.exists(), "a refused run leaves nothing behind");
    // A backend this build does not have is refused before anything starts, naming the
    // feature that builds it.
    for device in ["cuda", "blas"] {
        let o = learner(&[
            "--device",
            device,
            "train",
            "--run-dir",
            run.to_str().unwrap(),
        ]);
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(!o.status.success());
        assert!(err.contains(&format!("--features {device}")), "{err}");
        assert!(!run.exists(), "a refused run leaves nothing behind");
    }
    // An update needs a thread.
    for threads in ["0", "two"] {
        let o = learner(&[
            "--threads",
            threads,
            "train",
            "--run-dir",
            run.to_str().unwrap(),
        ]);
        let err = String::from_utf8_lossy(&o.stderr);
        assert_eq!(o.status.code(), Some(2), "{err}");
        assert!(err.contains("--threads"), "{err}");
        assert!(!run.exists(), "a refused run leaves nothing behind");
    }
}

#[test]
fn a_routable_address_without_a_token_is_refused_unless_insecure() {
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("run");
    let run = run.to_str().unwrap();
    let refused = |args: &[&str]| {
        let o = Command::new(env!("CARGO_BIN_EXE_fuzzynav-learner"))
            .args(args)
            .env_remove("FUZZYNAV_TOKEN")
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&o.stderr).into_owned();
        assert!(!o.status.success(), "{args:?} started");
        err
    };
    let train = [
        "train",
        "--transport",
        "grpc",
        "--actors",
        "0",
        "--steps",
        "10",
        "--run-dir",
        run,
        "--grpc",
        "0.0.0.0:0",
    ];
    let err = refused(&train);
    assert!(
        err.contains("0.0.0.0:0") && err.contains("--token") && err.contains("--insecure"),
        "{err}"
    );
    assert!(
        !dir.path().join("run").exists(),
        "a refused run writes nothing"
    );
    let err = refused(&[&train[..], &["--token", ""]].concat());
    assert!(err.contains("visible ASCII"), "{err}");
    let err = refused(&["serve", "--checkpoint", run, "--grpc", "[::]:0"]);
    assert!(err.contains("--insecure"), "{err}");
    // TLS files that cannot be read are named before anything starts.
    let err = refused(
        &[
            &train[..],
            &[
                "--token",
                "t",
                "--tls-cert",
                "/nonexistent/cert.pem",
                "--tls-key",
                "k.pem",
            ],
        ]
        .concat(),
    );
    assert!(err.contains("/nonexistent/cert.pem"), "{err}");
    // --insecure and a token contradict each other.
    let o = learner(&[&train[..], &["--insecure", "--token", "t"]].concat());
    assert_eq!(o.status.code(), Some(2));
}

#[test]
fn ctrl_c_stops_cleanly_with_a_final_checkpoint() {
    let dir = std::env::temp_dir().join(format!("learner-sigint-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let child = Command::new(env!("CARGO_BIN_EXE_fuzzynav-learner"))
        .args([
            "train",
            "--env",
            "1",
            "--steps",
            "100000000",
            "--envs-per-actor",
            "4",
            "--horizon",
            "16",
            "--preset",
            "16",
            "--quiet",
            "--run-dir",
            dir.to_str().unwrap(),
        ])
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let updates = dir.join("updates.jsonl");
    let deadline = std::time::Instant::now() + std::time::Duration::from_secs(60);
    while std::fs::read_to_string(&updates).map_or(true, |t| t.lines().count() < 3) {
        assert!(std::time::Instant::now() < deadline, "no updates in 60 s");
        std::thread::sleep(std::time::Duration::from_millis(50));
    }
    let kill = Command::new("kill")
        .args(["-INT", &child.id().to_string()])
        .status()
        .unwrap();
    assert!(kill.success());
    let out = child.wait_with_output().unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let ckpt = learner::Checkpoint::load(&dir.join("checkpoint")).unwrap();
    assert!(ckpt.state.version >= 3);
    assert!(dir.join("policy.blob").exists() && dir.join("summary.json").exists());
    let _ = std::fs::remove_dir_all(&dir);
}

/// A report-only command whose reader has gone ends as Unix tools do, not with a panic.
#[test]
fn a_report_into_a_pipe_whose_reader_has_gone_ends_quietly() {
    use std::os::unix::process::ExitStatusExt;
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("sweep.toml");
    std::fs::write(
        &file,
        "[sweep]\nseeds = [1, 2, 3]\n[base]\nenv = 1\nsteps = 1024\n",
    )
    .unwrap();
    // `learner sweep FILE --plan | head -0`: the reader is gone before the first line.
    let (reader, writer) = std::io::pipe().unwrap();
    drop(reader);
    let child = Command::new(env!("CARGO_BIN_EXE_fuzzynav-learner"))
        .args(["sweep", file.to_str().unwrap(), "--plan"])
        .stdout(writer)
        .stderr(std::process::Stdio::piped())
        .spawn()
        .expect("learner runs");
    let o = child.wait_with_output().unwrap();
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(!stderr.contains("panicked"), "{stderr}");
    assert_eq!(
        o.status.signal(),
        Some(libc::SIGPIPE),
        "{:?} {stderr}",
        o.status
    );
}

/// `learner sweep` as a user runs it: two tiny trials as child processes, the result files,
/// a restart that runs nothing and takes the labels of the edited file, and `learner
/// summarize` over the output with a baseline beside it.
#[test]
fn a_sweep_runs_its_trials_restarts_without_rerunning_them_and_summarizes() {
    let dir = std::env::temp_dir().join(format!("learner-sweep-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let file = dir.join("sweep.toml");
    let sweep = |name: &str| {
        format!(
            "[sweep]\nseeds = [1, 2]\njobs = 2\ntest_episodes = 4\ntest_seed = 5\n\
             [base]\nenv = 1\nsteps = 1024\nenvs_per_actor = 4\nhorizon = 64\n\
             transport = \"inproc\"\n[[variant]]\nname = \"{name}\"\n"
        )
    };
    std::fs::write(&file, sweep("first name")).unwrap();
    let out = dir.join("out");
    let run = |what: &str| {
        let o = learner(&[
            "sweep",
            file.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
        ]);
        assert!(
            o.status.success(),
            "{what}: {}",
            String::from_utf8_lossy(&o.stderr)
        );
        String::from_utf8_lossy(&o.stderr).into_owned()
    };
    let first = run("first run");
    assert!(first.contains("[2/2]"), "{first}");
    for f in ["results.csv", "results.json", "summary.md", "curves.png"] {
        assert!(out.join(f).exists(), "{f} missing");
    }
    let results: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("results.json")).unwrap()).unwrap();
    let results = results.as_array().unwrap();
    assert_eq!(results.len(), 2);
    for r in results {
        assert_eq!(r["setting"], "first name");
        assert_eq!(r["test"]["episodes"], 4);
        assert_eq!(r["test"]["outcomes"].as_str().unwrap().len(), 4);
        assert_eq!(r["test_seed"], 5);
    }

    std::fs::write(&file, sweep("renamed")).unwrap();
    let again = run("restart");
    assert!(
        !again.contains("[1/2]"),
        "a finished trial ran again: {again}"
    );
    let results = std::fs::read_to_string(out.join("results.json")).unwrap();
    assert!(
        results.contains("\"renamed\"") && !results.contains("first name"),
        "{results}"
    );

    // A run stopped by a signal writes its summary too; the sweep tells it from a finished
    // one by the budget, resumes it from its checkpoint, and only then tests it.
    let trials: Vec<_> = std::fs::read_dir(out.join("trials"))
        .unwrap()
        .map(|d| d.unwrap().path())
        .collect();
    let summary_of = |trial: &std::path::Path| -> serde_json::Value {
        serde_json::from_str(&std::fs::read_to_string(trial.join("run/summary.json")).unwrap())
            .unwrap()
    };
    for trial in &trials {
        let mut summary = summary_of(trial);
        assert!(summary["last"]["env_steps"].as_u64().unwrap() >= 1024);
        summary["last"]["env_steps"] = 512.into();
        std::fs::write(trial.join("run/summary.json"), summary.to_string()).unwrap();
        std::fs::remove_file(trial.join("result.json")).unwrap();
    }
    // Their checkpoints have spent the budget already: the resumed runs stop at once.
    let resumed = run("resume of stopped trials");
    assert_eq!(
        resumed.lines().filter(|l| l.starts_with('[')).count(),
        2,
        "both trials resumed: {resumed}"
    );
    for trial in &trials {
        let summary = summary_of(trial);
        assert!(
            summary["last"]["env_steps"].as_u64().unwrap() >= 1024,
            "{summary}"
        );
    }

    std::fs::write(
        out.join("baseline-env1.json"),
        r#"{"table4":{"episodes":4,"arrived":4,"crashed":0,"outcomes":"AAAA"}}"#,
    )
    .unwrap();
    let o = learner(&["summarize", out.to_str().unwrap()]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let table = String::from_utf8_lossy(&o.stdout);
    assert!(
        table.contains("| 1 | renamed | 2 |") && table.contains("| 100 / 0 | 100 / 0 |"),
        "{table}"
    );
    assert!(
        table.contains("Env 1, renamed: 0 of the test layouts (none)"),
        "{table}"
    );
    let o = learner(&["summarize", out.to_str().unwrap(), "--table3"]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let t3 = String::from_utf8_lossy(&o.stdout);
    assert!(
        t3.contains("| 1 | renamed | 2 |") && t3.contains("110 / 748 / 638"),
        "{t3}"
    );
    let _ = std::fs::remove_dir_all(&dir);
}

/// SIGKILL at spread-out moments of a run that checkpoints after every (one-step) update —
/// so that saving is most of what it does — until five
/// kills have landed inside a save (between its writes, syncs and renames: `checkpoint.tmp`
/// left behind, or no `checkpoint/`): every time, a checkpoint loads, its version never goes
/// back, and `--resume` carries on from it.
#[test]
fn a_run_killed_at_any_point_of_a_checkpoint_save_resumes() {
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("run");
    let config = dir.path().join("run.toml");
    std::fs::write(
        &config,
        "env = 1\nsteps = 100000000\nactors = 1\nenvs_per_actor = 4\nhorizon = 16\n\
         preset = \"16\"\ntransport = \"inproc\"\ncheckpoint_every = 1\n\
         [ppo]\nepochs = 1\nminibatches = 1\n",
    )
    .unwrap();
    let bin = env!("CARGO_BIN_EXE_fuzzynav-learner");
    let checkpoint = run.join("checkpoint");
    let mut loaded = 0;
    let mut inside_a_save = 0;
    let mut attempt = 0u64;
    while inside_a_save < 5 {
        assert!(
            attempt < 300,
            "{inside_a_save} of {attempt} kills landed inside a save"
        );
        // Delays (ms) spread over a save's few milliseconds and the update between two.
        let delay = (attempt * 7) % 23;
        let mut cmd = Command::new(bin);
        cmd.arg("train").arg("--quiet").env("RUST_LOG", "error");
        if attempt == 0 {
            cmd.arg("--config").arg(&config).arg("--run-dir").arg(&run);
        } else {
            cmd.arg("--resume").arg(&run);
        }
        let mut child = cmd
            .stdout(std::process::Stdio::null())
            .stderr(std::process::Stdio::null())
            .spawn()
            .unwrap();
        // Let it save at least once past what it resumed from, then kill it mid-flight.
        let start = std::time::Instant::now();
        while learner::Checkpoint::load(&checkpoint).map_or(true, |c| c.state.version <= loaded) {
            assert!(
                start.elapsed() < std::time::Duration::from_secs(60),
                "attempt {attempt}: no new checkpoint in 60 s"
            );
            assert!(
                child.try_wait().unwrap().is_none(),
                "attempt {attempt}: it exited"
            );
            std::thread::sleep(std::time::Duration::from_millis(5));
        }
        std::thread::sleep(std::time::Duration::from_millis(delay));
        child.kill().unwrap();
        child.wait().unwrap();
        if run.join("checkpoint.tmp").exists() || !checkpoint.exists() {
            inside_a_save += 1;
        }
        let ckpt = learner::Checkpoint::load(&checkpoint)
            .unwrap_or_else(|e| panic!("attempt {attempt}: no checkpoint loads: {e}"));
        assert!(
            ckpt.state.version >= loaded,
            "attempt {attempt}: version {} after {loaded}",
            ckpt.state.version
        );
        loaded = ckpt.state.version;
        assert_episodes_csv_continues_the_checkpoint(&run, &ckpt.state);
        attempt += 1;
    }
    println!("{inside_a_save} of {attempt} kills landed inside a save; last version {loaded}");
}

/// `episodes.csv` after a kill: rows numbered 1, 2, … without a gap or a repeat (a resume
/// cuts the rows written after its checkpoint), the checkpoint's Table 3 that of its first
/// rows, and no episode kept in `learner.json`.
fn assert_episodes_csv_continues_the_checkpoint(
    run: &std::path::Path,
    state: &learner::LearnerState,
) {
    assert!(state.episodes.is_empty(), "episodes kept in learner.json");
    let text = std::fs::read_to_string(run.join("episodes.csv")).unwrap();
    let complete = &text[..text.rfind('\n').map_or(0, |i| i + 1)];
    let rows: Vec<Vec<&str>> = complete
        .lines()
        .skip(1)
        .map(|l| l.split(',').collect())
        .collect();
    for (i, row) in rows.iter().enumerate() {
        assert_eq!(row[0], (i + 1).to_string(), "row {} of episodes.csv", i + 1);
    }
    assert!(
        state.outcomes.is_empty(),
        "outcome letters kept in learner.json"
    );
    let table3 = state.table3.as_ref().expect("Table 3 in learner.json");
    assert!(
        rows.len() >= table3.episodes(),
        "{} rows, {} episodes in Table 3",
        rows.len(),
        table3.episodes()
    );
    let outcomes: Vec<sim_core::Outcome> = rows[..table3.episodes()]
        .iter()
        .map(|r| {
            let letter = r[2].chars().next().unwrap().to_ascii_uppercase();
            sim_core::Outcome::from_letter(letter).unwrap()
        })
        .collect();
    assert_eq!(table3.table(), sim_core::table3(&outcomes, 100));
}

/// A tmpfs mounted for one test, unmounted (lazily, so a process still in it cannot keep it)
/// when dropped — also when the test fails.
struct Tmpfs(std::path::PathBuf);

impl Tmpfs {
    fn mount(dir: &std::path::Path, size: &str) -> Self {
        std::fs::create_dir_all(dir).unwrap();
        let out = Command::new("mount")
            .args(["-t", "tmpfs", "-o", &format!("size={size}"), "tmpfs"])
            .arg(dir)
            .output()
            .unwrap();
        assert!(
            out.status.success(),
            "mounting a tmpfs (the test runs as root, as scripts/test does): {}",
            String::from_utf8_lossy(&out.stderr)
        );
        Self(dir.to_path_buf())
    }
}

impl Drop for Tmpfs {
    fn drop(&mut self) {
        let _ = Command::new("umount").arg("-l").arg(&self.0).status();
    }
}

/// A run whose disk fills up: periodic checkpoints fail, are counted, and training goes on
/// with the last good checkpoint intact and loadable; once there is room again, checkpoints
/// are written again.
#[test]
fn a_full_disk_during_checkpoints_neither_ends_the_run_nor_loses_the_last_checkpoint() {
    let dir = tempfile::tempdir().unwrap();
    let disk = Tmpfs::mount(&dir.path().join("disk"), "8m");
    let run = disk.0.join("run");
    let config = dir.path().join("run.toml");
    std::fs::write(
        &config,
        "env = 1\nsteps = 100000000\nactors = 1\nenvs_per_actor = 4\nhorizon = 16\n\
         preset = \"16\"\ntransport = \"inproc\"\ncheckpoint_every = 1\n",
    )
    .unwrap();
    let metrics = common::free_port();
    let _learner = common::Proc(
        Command::new(env!("CARGO_BIN_EXE_fuzzynav-learner"))
            .args([
                "train",
                "--quiet",
                "--metrics",
                &format!("127.0.0.1:{metrics}"),
            ])
            .arg("--config")
            .arg(&config)
            .arg("--run-dir")
            .arg(&run)
            .env("RUST_LOG", "error")
            .stdout(std::process::Stdio::null())
            .stderr(std::process::Stdio::null())
            .spawn()
            .unwrap(),
    );
    let checkpoint = run.join("checkpoint");
    let metric = |name: &str| {
        common::scrape(metrics).and_then(|t| {
            t.lines()
                .find_map(|l| l.strip_prefix(name)?.strip_prefix(' ')?.parse::<f64>().ok())
        })
    };
    let wait = |what: &str, done: &dyn Fn() -> bool| {
        let start = std::time::Instant::now();
        while !done() {
            assert!(
                start.elapsed() < std::time::Duration::from_secs(60),
                "{what}"
            );
            std::thread::sleep(std::time::Duration::from_millis(20));
        }
    };
    wait("a first checkpoint", &|| {
        learner::Checkpoint::load(&checkpoint).is_ok()
    });

    // Fill the disk to the last byte.
    let mut filler = std::fs::File::create(disk.0.join("filler")).unwrap();
    let block = vec![7u8; 64 << 10];
    while std::io::Write::write_all(&mut filler, &block).is_ok() {}
    let _ = std::io::Write::write_all(&mut filler, &[7u8; 1]);
    let version_full = metric("fuzzynav_policy_version").unwrap();
    wait("failed checkpoints counted while training goes on", &|| {
        metric("fuzzynav_checkpoint_failures_total").unwrap_or(0.0) >= 3.0
            && metric("fuzzynav_policy_version").unwrap_or(0.0) >= version_full + 5.0
    });
    let kept = learner::Checkpoint::load(&checkpoint).expect("the last good checkpoint loads");

    drop(filler);
    std::fs::remove_file(disk.0.join("filler")).unwrap();
    wait("checkpoints written again once there is room", &|| {
        learner::Checkpoint::load(&checkpoint)
            .is_ok_and(|c| c.state.version > kept.state.version + 2)
    });
}
