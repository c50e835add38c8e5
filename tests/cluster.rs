//! Actor processes with a real learner process: two supervised shared-memory actors and one
//! gRPC actor train one policy; an actor killed with SIGKILL is restarted and the learner
//! keeps training; nothing of the run is left in /dev/shm afterwards; gRPC and shared-memory
//! actors started by hand find a learner that was killed and started again; an actor without the token is refused; and
//! `/metrics` parses and carries every metric the docs list; the training learner answers
//! policy queries with its newest policy.

use std::collections::BTreeMap;
use std::path::Path;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

mod common;
use common::{Proc, free_port, scrape};

const BIN: &str = env!("CARGO_BIN_EXE_fuzzynav-learner");

fn learner(dir: &Path, grpc: u16, metrics: u16, actors: usize, extra: &[&str]) -> Proc {
    let mut cmd = Command::new(BIN);
    cmd.args(["train", "--env", "1", "--steps", "100000000", "--quiet"])
        .args(["--actors", &actors.to_string()])
        .args(["--envs-per-actor", "4", "--horizon", "32"])
        .args(["--grpc", &format!("127.0.0.1:{grpc}")])
        .args(["--metrics", &format!("127.0.0.1:{metrics}")])
        .arg("--run-dir")
        .arg(dir)
        .args(extra)
        .env("RUST_LOG", "warn")
        .stdout(Stdio::null());
    Proc(cmd.spawn().unwrap())
}

fn grpc_actor(grpc: u16, token: Option<&str>) -> Command {
    actor_cmd(grpc, "grpc", token)
}

/// An actor started by hand (not supervised by the learner).
fn actor_cmd(grpc: u16, transport: &str, token: Option<&str>) -> Command {
    let mut cmd = Command::new(BIN);
    cmd.args(["actor", "--learner", &format!("127.0.0.1:{grpc}")])
        .args(["--transport", transport])
        .args(["--envs", "4", "--horizon", "32", "--seed", "77"])
        .env("RUST_LOG", "warn")
        .env_remove("FUZZYNAV_TOKEN")
        .stdout(Stdio::null());
    if let Some(t) = token {
        cmd.args(["--token", t]);
    }
    cmd
}

/// A parsed exposition: series (name with labels) → value, and the names with HELP text.
struct Exposition {
    series: BTreeMap<String, f64>,
    help: Vec<String>,
}

/// Parses the Prometheus text format strictly enough to catch a malformed line.
fn parse(text: &str) -> Exposition {
    let mut series = BTreeMap::new();
    let mut help = Vec::new();
    for line in text.lines().filter(|l| !l.trim().is_empty()) {
        if let Some(rest) = line.strip_prefix("# HELP ") {
            let (name, text) = rest.split_once(' ').expect("HELP has a name and a text");
            assert!(!text.trim().is_empty(), "empty HELP for {name}");
            help.push(name.to_string());
            continue;
        }
        if line.starts_with("# TYPE ") {
            let kind = line.rsplit(' ').next().unwrap();
            assert!(
                ["counter", "gauge", "histogram", "summary"].contains(&kind),
                "{line}"
            );
            continue;
        }
        assert!(!line.starts_with('#'), "unexpected comment: {line}");
        let (key, value) = line.rsplit_once(' ').expect("a sample has a value");
        let name_end = key.find('{').unwrap_or(key.len());
        let name = &key[..name_end];
        assert!(
            name.chars()
                .all(|c| c.is_ascii_alphanumeric() || c == '_' || c == ':'),
            "bad metric name in {line}"
        );
        if name_end < key.len() {
            assert!(key.ends_with('}'), "unterminated labels in {line}");
        }
        let v: f64 = match value {
            "+Inf" => f64::INFINITY,
            "-Inf" => f64::NEG_INFINITY,
            v => v.parse().unwrap_or_else(|_| panic!("bad value in {line}")),
        };
        series.insert(key.to_string(), v);
    }
    Exposition { series, help }
}

fn value(e: &Exposition, key: &str) -> f64 {
    e.series.get(key).copied().unwrap_or(0.0)
}

/// Versions the furthest-behind registered actor of `transport` is behind the newest policy.
fn lag(e: &Exposition, transport: &str) -> f64 {
    value(
        e,
        &format!("fuzzynav_actors_policy_lag_max{{transport=\"{transport}\"}}"),
    )
}

/// Both local shared-memory actors and the remote gRPC one are registered and heard from.
fn all_connected(e: &Exposition) -> bool {
    value(e, "fuzzynav_actors_connected{transport=\"shm\"}") == 2.0
        && value(e, "fuzzynav_actors_connected{transport=\"grpc\"}") == 1.0
}

/// Polls `/metrics` until `done` holds (or panics after `limit`, with the last scrape).
fn wait_for(
    port: u16,
    limit: Duration,
    what: &str,
    done: impl Fn(&Exposition) -> bool,
) -> Exposition {
    let start = Instant::now();
    let mut last = String::new();
    while start.elapsed() < limit {
        if let Some(text) = scrape(port) {
            let e = parse(&text);
            if done(&e) {
                return e;
            }
            last = text;
        }
        std::thread::sleep(Duration::from_millis(200));
    }
    panic!("timed out waiting for {what}; last scrape:\n{last}");
}

/// Live child processes of `pid` (any of its threads may have started them).
fn children(pid: u32) -> Vec<u32> {
    let mut kids = Vec::new();
    for task in std::fs::read_dir(format!("/proc/{pid}/task"))
        .unwrap()
        .flatten()
    {
        let list = std::fs::read_to_string(task.path().join("children")).unwrap_or_default();
        kids.extend(list.split_whitespace().map(|p| p.parse::<u32>().unwrap()));
    }
    kids.sort_unstable();
    kids
}

fn signal(pid: u32, sig: i32) {
    // SAFETY: kill(2) on a process this test started (or its child).
    assert_eq!(unsafe { libc::kill(pid as libc::pid_t, sig) }, 0);
}

/// Files of the run whose learner has process id `pid` under /dev/shm and iceoryx2's root.
fn shm_leftovers(pid: u32) -> Vec<String> {
    let prefix = format!("fuzzynav_{pid:x}");
    let mut found = Vec::new();
    for dir in [
        "/dev/shm",
        "/tmp/iceoryx2",
        "/tmp/iceoryx2/nodes",
        "/tmp/iceoryx2/services",
    ] {
        if let Ok(entries) = std::fs::read_dir(dir) {
            for e in entries.flatten() {
                let name = e.file_name().to_string_lossy().into_owned();
                if name.starts_with(&prefix) {
                    found.push(format!("{dir}/{name}"));
                }
            }
        }
    }
    found
}

const METRICS: [&str; 20] = [
    "fuzzynav_episodes_total",
    "fuzzynav_arrival_rate",
    "fuzzynav_crash_rate",
    "fuzzynav_score_last100",
    "fuzzynav_env_steps_total",
    "fuzzynav_env_steps_per_second",
    "fuzzynav_policy_version",
    "fuzzynav_policy_lag",
    "fuzzynav_rollouts_received_total",
    "fuzzynav_rollouts_rejected_total",
    "fuzzynav_actors_connected",
    "fuzzynav_actors_policy_lag_max",
    "fuzzynav_ppo_policy_loss",
    "fuzzynav_ppo_value_loss",
    "fuzzynav_ppo_entropy",
    "fuzzynav_ppo_approx_kl",
    "fuzzynav_ppo_clip_fraction",
    "fuzzynav_update_seconds",
    "fuzzynav_episode_return",
    "fuzzynav_actor_restarts_total",
];

#[test]
fn shm_and_grpc_actors_train_one_policy_and_a_killed_actor_is_replaced() {
    let dir = tempfile::tempdir().unwrap();
    let (grpc, metrics) = (free_port(), free_port());
    let mut learner = learner(dir.path(), grpc, metrics, 2, &[]);
    let learner_pid = learner.0.id();
    let _remote = Proc(grpc_actor(grpc, None).spawn().unwrap());
    let limit = Duration::from_secs(90);

    // All three actors feed the same learner and collect with ever newer policies: while the
    // version advances, no actor of either transport falls more than a version behind.
    let first = wait_for(metrics, limit, "three actors with accepted chunks", |e| {
        all_connected(e)
            && value(e, "fuzzynav_rollouts_received_total{transport=\"shm\"}") > 0.0
            && value(e, "fuzzynav_rollouts_received_total{transport=\"grpc\"}") > 0.0
    });
    let start_version = value(&first, "fuzzynav_policy_version");
    wait_for(
        metrics,
        limit,
        "every actor to keep up with an advancing policy",
        |e| {
            value(e, "fuzzynav_policy_version") >= start_version + 3.0
                && all_connected(e)
                && lag(e, "shm") <= 1.0
                && lag(e, "grpc") <= 1.0
        },
    );

    // The training learner answers policy queries with its newest policy.
    let version_now = value(&parse(&scrape(metrics).unwrap()), "fuzzynav_policy_version") as u64;
    let answered = tokio::runtime::Runtime::new().unwrap().block_on(async {
        let mut client =
            proto::pb::policy_client::PolicyClient::connect(format!("http://127.0.0.1:{grpc}"))
                .await
                .unwrap();
        client
            .act(proto::pb::ActRequest {
                state: vec![0.5; 11],
                robot_id: None,
                sample: false,
            })
            .await
            .unwrap()
            .into_inner()
    });
    assert_eq!(answered.action.len(), 2);
    assert!(answered.policy_version >= version_now, "{answered:?}");

    // SIGKILL one shared-memory actor (mid-chunk: they are always collecting or sending).
    let kids = children(learner_pid);
    assert_eq!(kids.len(), 2, "the learner supervises two actors: {kids:?}");
    signal(kids[0], libc::SIGKILL);
    let version = value(&first, "fuzzynav_policy_version");
    // The dead actor is forgotten once silent; its replacement then keeps up like the rest.
    let after = wait_for(metrics, limit, "the killed actor's replacement", |e| {
        value(e, "fuzzynav_actor_restarts_total") >= 1.0 && all_connected(e) && lag(e, "shm") <= 1.0
    });
    wait_for(metrics, limit, "training to go on", |e| {
        value(e, "fuzzynav_policy_version") >= value(&after, "fuzzynav_policy_version") + 3.0
            && all_connected(e)
            && lag(e, "shm") <= 1.0
    });
    assert!(value(&after, "fuzzynav_policy_version") > version);
    let replaced = children(learner_pid);
    assert_eq!(replaced.len(), 2, "{replaced:?}");
    assert!(!replaced.contains(&kids[0]));

    // Every documented metric is there with HELP text, and the exposition parses.
    let e = parse(&scrape(metrics).unwrap());
    for name in METRICS {
        assert!(e.help.iter().any(|h| h == name), "no HELP for {name}");
        assert!(
            e.series.keys().any(|k| k.starts_with(name)),
            "no series for {name}"
        );
    }
    assert!(value(&e, "fuzzynav_rollouts_received_total{transport=\"shm\"}") > 0.0);
    assert!(value(&e, "fuzzynav_rollouts_received_total{transport=\"grpc\"}") > 0.0);
    assert!(e.series.contains_key("fuzzynav_arrival_rate{env=\"1\"}"));
    assert!(e.series.contains_key("fuzzynav_crash_rate{env=\"1\"}"));
    assert!(
        e.series
            .keys()
            .any(|k| k.starts_with("fuzzynav_policy_lag_bucket{le="))
    );

    // Ctrl-C stops the learner and every child; nothing of the run is left in /dev/shm.
    signal(learner_pid, libc::SIGINT);
    let start = Instant::now();
    let status = loop {
        if let Some(s) = learner.0.try_wait().unwrap() {
            break s;
        }
        assert!(
            start.elapsed() < Duration::from_secs(30),
            "the learner did not stop"
        );
        std::thread::sleep(Duration::from_millis(100));
    };
    assert!(status.success(), "{status:?}");
    for kid in replaced {
        assert!(
            !Path::new(&format!("/proc/{kid}")).exists()
                || std::fs::read_to_string(format!("/proc/{kid}/stat"))
                    .is_ok_and(|s| s.contains(") Z ")),
            "actor {kid} outlived the learner"
        );
    }
    assert_eq!(shm_leftovers(learner_pid), Vec::<String>::new());
    assert!(dir.path().join("checkpoint/learner.json").exists());
}

#[test]
fn actors_find_a_restarted_learner_and_a_wrong_token_is_refused() {
    let (a, b) = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
    let (grpc, m1, m2) = (free_port(), free_port(), free_port());
    let token = ["--token", "s3cret", "--transport", "grpc"];
    let mut first = learner(a.path(), grpc, m1, 0, &token);
    let _actor = Proc(grpc_actor(grpc, Some("s3cret")).spawn().unwrap());
    let _shm_actor = Proc(actor_cmd(grpc, "shm", Some("s3cret")).spawn().unwrap());
    let limit = Duration::from_secs(60);
    wait_for(m1, limit, "both actors' chunks", |e| {
        value(e, "fuzzynav_rollouts_received_total{transport=\"grpc\"}") >= 2.0
            && value(e, "fuzzynav_rollouts_received_total{transport=\"shm\"}") >= 2.0
    });

    // A wrong token: the actor stops at once and says why.
    let out = grpc_actor(grpc, Some("wrong"))
        .stderr(Stdio::piped())
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("refused") && err.contains("wrong token"),
        "{err}"
    );

    // Kill the learner outright, start another on the same address: both actors reconnect
    // (the shared-memory one under the new learner's namespace).
    signal(first.0.id(), libc::SIGKILL);
    first.0.wait().unwrap();
    let _second = learner(b.path(), grpc, m2, 0, &token);
    wait_for(
        m2,
        limit,
        "both actors to reconnect to the new learner, each under its own id",
        |e| {
            value(e, "fuzzynav_rollouts_received_total{transport=\"grpc\"}") >= 2.0
                && value(e, "fuzzynav_rollouts_received_total{transport=\"shm\"}") >= 2.0
                && value(e, "fuzzynav_actors_connected{transport=\"grpc\"}") == 1.0
                && value(e, "fuzzynav_actors_connected{transport=\"shm\"}") == 1.0
        },
    );
}

#[test]
fn the_next_learner_removes_what_a_killed_learner_left_in_shared_memory() {
    let tmp = tempfile::tempdir().unwrap();
    let limit = Duration::from_secs(60);
    let (grpc, metrics) = (free_port(), free_port());
    let mut killed = learner(&tmp.path().join("killed"), grpc, metrics, 1, &[]);
    let pid = killed.0.id();
    wait_for(
        metrics,
        limit,
        "a shared-memory actor with accepted chunks",
        |e| value(e, "fuzzynav_rollouts_received_total{transport=\"shm\"}") > 0.0,
    );
    let kids = children(pid);
    signal(pid, libc::SIGKILL);
    killed.0.wait().unwrap();
    // Its actor sees its parent gone and exits (without cleaning up) within a few seconds.
    let start = Instant::now();
    while kids
        .iter()
        .any(|k| Path::new(&format!("/proc/{k}/cmdline")).exists())
    {
        assert!(start.elapsed() < limit, "the orphaned actor did not exit");
        std::thread::sleep(Duration::from_millis(100));
    }
    assert!(
        !shm_leftovers(pid).is_empty(),
        "a SIGKILLed learner leaves its shared memory behind"
    );
    let (grpc, metrics) = (free_port(), free_port());
    let mut next = learner(&tmp.path().join("next"), grpc, metrics, 1, &[]);
    wait_for(metrics, limit, "the next learner's actor", |e| {
        value(e, "fuzzynav_rollouts_received_total{transport=\"shm\"}") > 0.0
    });
    assert_eq!(shm_leftovers(pid), Vec::<String>::new());
    let next_pid = next.0.id();
    signal(next_pid, libc::SIGINT);
    assert!(next.0.wait().unwrap().success());
    assert_eq!(shm_leftovers(next_pid), Vec::<String>::new());
}
