//! Actor processes with a real learner process: two supervised shared-memory actors and one
//! gRPC actor train one policy; an actor killed with SIGKILL is restarted and the learner
//! keeps training; nothing of the run is left in /dev/shm afterwards; gRPC and shared-memory
//! actors started by hand find a learner that was killed and started again; an actor without the token is refused; and
//! `/metrics` parses and carries every metric the docs list; the training learner answers
//! policy queries with its newest policy; a policy that does not fit in a full /dev/shm goes
//! out once there is room.

use std::collections::BTreeMap;
use std::path::Path;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

mod common;
use common::{Proc, certificates, free_port, scrape};

const BIN: &str = env!("CARGO_BIN_EXE_fuzzynav-learner");

fn learner(dir: &Path, grpc: u16, metrics: u16, actors: usize, extra: &[&str]) -> Proc {
    Proc(
        learner_command(dir, grpc, metrics, actors, extra)
            .spawn()
            .unwrap(),
    )
}

/// `learner train` in Env 1 for ever (until signalled), quiet, with `actors` local actors.
fn learner_command(dir: &Path, grpc: u16, metrics: u16, actors: usize, extra: &[&str]) -> Command {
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
    cmd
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

/// Chunks accepted over `transport`.
fn received(e: &Exposition, transport: &str) -> f64 {
    value(
        e,
        &format!("fuzzynav_rollouts_received_total{{transport=\"{transport}\"}}"),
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

const METRICS: [&str; 21] = [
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
    "fuzzynav_health_serving",
];

#[test]
fn shm_and_grpc_actors_train_one_policy_and_a_killed_actor_is_replaced() {
    let _learners = beside_other_learners();
    let dir = tempfile::tempdir().unwrap();
    let (grpc, metrics) = (free_port(), free_port());
    let mut learner = learner(dir.path(), grpc, metrics, 2, &[]);
    let learner_pid = learner.0.id();
    let _remote = Proc(grpc_actor(grpc, None).spawn().unwrap());
    let limit = Duration::from_secs(90);

    // All three actors feed the same learner and collect with ever newer policies: while the
    // version advances, no actor of either transport falls more than a version behind.
    let first = wait_for(metrics, limit, "three actors with accepted chunks", |e| {
        all_connected(e) && received(e, "shm") > 0.0 && received(e, "grpc") > 0.0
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
    let _learners = beside_other_learners();
    let (a, b) = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
    let (grpc, m1, m2) = (free_port(), free_port(), free_port());
    let token = ["--token", "s3cret", "--transport", "grpc"];
    let mut first = learner(a.path(), grpc, m1, 0, &token);
    let _actor = Proc(grpc_actor(grpc, Some("s3cret")).spawn().unwrap());
    let _shm_actor = Proc(actor_cmd(grpc, "shm", Some("s3cret")).spawn().unwrap());
    let limit = Duration::from_secs(60);
    wait_for(m1, limit, "both actors' chunks", |e| {
        received(e, "grpc") >= 2.0 && received(e, "shm") >= 2.0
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
            received(e, "grpc") >= 2.0
                && received(e, "shm") >= 2.0
                && value(e, "fuzzynav_actors_connected{transport=\"grpc\"}") == 1.0
                && value(e, "fuzzynav_actors_connected{transport=\"shm\"}") == 1.0
        },
    );
}

#[test]
fn the_next_learner_removes_what_a_killed_learner_left_in_shared_memory() {
    let _alone = without_other_learners();
    let tmp = tempfile::tempdir().unwrap();
    let limit = Duration::from_secs(60);
    let (grpc, metrics) = (free_port(), free_port());
    let mut killed = learner(&tmp.path().join("killed"), grpc, metrics, 1, &[]);
    let pid = killed.0.id();
    wait_for(
        metrics,
        limit,
        "a shared-memory actor with accepted chunks",
        |e| received(e, "shm") > 0.0,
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
        received(e, "shm") > 0.0
    });
    assert_eq!(shm_leftovers(pid), Vec::<String>::new());
    let next_pid = next.0.id();
    signal(next_pid, libc::SIGINT);
    assert!(next.0.wait().unwrap().success());
    assert_eq!(shm_leftovers(next_pid), Vec::<String>::new());
}

/// A learner whose /dev/shm (a tmpfs of its own mount namespace) is too small for its first
/// policy: the broadcast fails, is counted and turns the learner's health `NOT_SERVING`, and
/// the synchronous actor waits; once the tmpfs is grown from outside, the pending policy
/// goes out at the next try and training goes on.
#[test]
fn a_policy_that_does_not_fit_in_shared_memory_goes_out_once_there_is_room() {
    let _learners = beside_other_learners();
    let dir = tempfile::tempdir().unwrap();
    let (grpc, metrics) = (free_port(), free_port());
    // A 1024 × 1024 network's blob (≈ 4.3 MB) does not fit in the tmpfs; the run's other
    // segments (≈ 0.2 MB with one actor) do.
    let train = learner_command(dir.path(), grpc, metrics, 1, &["--preset", "1024,1024"]);
    let mut cmd = Command::new("unshare");
    cmd.args(["--mount", "--propagation", "private", "sh", "-c"])
        .arg(format!(
            "mount -t tmpfs -o size={SMALL_SHM} tmpfs /dev/shm && exec \"$0\" \"$@\""
        ))
        .arg(train.get_program())
        .args(train.get_args())
        .env("RUST_LOG", "warn")
        .stdout(Stdio::null());
    let mut run = Proc(cmd.spawn().unwrap());
    let pid = run.0.id();
    let failures = "fuzzynav_policy_broadcast_failures_total{transport=\"shm\"}";
    let serving = "fuzzynav_health_serving{service=\"fuzzynav.v1.Learner\"}";
    let limit = Duration::from_secs(60);
    wait_for(metrics, limit, "a failed broadcast, reported", |e| {
        value(e, failures) >= 1.0 && e.series.get(serving) == Some(&0.0)
    });
    // Tried again and again, but held back: the actor has no policy to collect with.
    std::thread::sleep(Duration::from_secs(2));
    let held = parse(&scrape(metrics).unwrap());
    assert_eq!(received(&held, "shm"), 0.0);
    assert_eq!(value(&held, "fuzzynav_policy_version"), 0.0);
    assert_eq!(
        value(&held, failures),
        1.0,
        "one policy failed, however often it was tried"
    );
    // What a failed try had taken of the tmpfs it gave back: the actor did not die of SIGBUS.
    assert_eq!(value(&held, "fuzzynav_actor_restarts_total"), 0.0);
    let grown = Command::new("nsenter")
        .args([
            "--target",
            &pid.to_string(),
            "--mount",
            "mount",
            "-o",
            "remount,size=256m",
        ])
        .arg("/dev/shm")
        .output()
        .unwrap();
    assert!(
        grown.status.success(),
        "{}",
        String::from_utf8_lossy(&grown.stderr)
    );
    wait_for(metrics, limit, "training once the policy went out", |e| {
        received(e, "shm") > 0.0
            && value(e, "fuzzynav_policy_version") >= 2.0
            && e.series.get(serving) == Some(&1.0)
    });
    signal(pid, libc::SIGINT);
    assert!(run.0.wait().unwrap().success());
}

/// What the test above gives its learner's /dev/shm at first.
const SMALL_SHM: &str = "3m";

/// Every learner removes at start what dead learners left in shared memory, so a test that
/// looks at what a killed learner left must not run beside tests that start learners: they
/// share this lock, it takes it alone.
static LEARNERS: std::sync::RwLock<()> = std::sync::RwLock::new(());

fn beside_other_learners() -> std::sync::RwLockReadGuard<'static, ()> {
    LEARNERS.read().unwrap_or_else(|e| e.into_inner())
}

fn without_other_learners() -> std::sync::RwLockWriteGuard<'static, ()> {
    LEARNERS.write().unwrap_or_else(|e| e.into_inner())
}

/// The resident memory of process `pid` (KiB).
fn rss_kib(pid: u32) -> u64 {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).unwrap();
    status
        .lines()
        .find_map(|l| l.strip_prefix("VmRSS:"))
        .and_then(|v| v.trim().trim_end_matches("kB").trim().parse().ok())
        .unwrap()
}

/// A raw HTTP/2 connection: what a hostile client speaks, below tonic's well-behaved client.
async fn h2_connection(addr: &str) -> h2::client::SendRequest<bytes::Bytes> {
    let tcp = tokio::net::TcpStream::connect(addr).await.unwrap();
    let (send, connection) = h2::client::handshake(tcp).await.unwrap();
    tokio::spawn(async move {
        let _ = connection.await;
    });
    send
}

/// A gRPC call's request headers, with the token.
fn grpc_headers(addr: &str, method: &str, token: &str) -> http::Request<()> {
    http::Request::builder()
        .method("POST")
        .uri(format!("http://{addr}/fuzzynav.v1.Learner/{method}"))
        .header("content-type", "application/grpc")
        .header("te", "trailers")
        .header("authorization", format!("Bearer {token}"))
        .body(())
        .unwrap()
}

/// What a hostile stream holds open: its request body, and its response, never read.
type Held = (h2::SendStream<bytes::Bytes>, http::Response<h2::RecvStream>);

/// Opens `n` streams of `method`, 30 to a connection; each sends `body` and, unless `end`,
/// stalls there. Returns the streams the learner took and how many it refused with
/// `RESOURCE_EXHAUSTED` (a trailers-only answer with grpc-status 8).
async fn hostile_streams(
    addr: &str,
    token: &str,
    method: &str,
    n: usize,
    body: &[u8],
    end: bool,
) -> (Vec<Held>, usize) {
    let (mut held, mut refused) = (Vec::new(), 0);
    let mut connection = h2_connection(addr).await;
    for i in 0..n {
        if i > 0 && i % 30 == 0 {
            connection = h2_connection(addr).await;
        }
        connection = connection.ready().await.unwrap();
        let (response, mut send) = connection
            .send_request(grpc_headers(addr, method, token), false)
            .unwrap();
        // A refused stream may be closed before its body goes out: its answer says so.
        let _ = send.send_data(bytes::Bytes::copy_from_slice(body), end);
        match tokio::time::timeout(Duration::from_secs(5), response).await {
            Ok(Ok(r)) if r.headers().get("grpc-status").is_some_and(|s| s == "8") => refused += 1,
            Ok(Ok(r)) => {
                assert_eq!(r.status(), 200, "stream {i} of {method}");
                held.push((send, r));
            }
            other => panic!("stream {i} of {method}: {other:?}"),
        }
    }
    (held, refused)
}

/// Hostile clients against a training learner over its real socket: 300 upload streams that
/// each send the first 256 KiB of a chunk announced just under the run's message bound (1 MiB:
/// one announced larger is refused at its length prefix) and stall (those past the
/// learner's bound on streams refused), 100 policy subscriptions never read, a registration flood and
/// an oversize name. The learner keeps training — versions advance, losses stay finite,
/// health says SERVING — and its resident memory grows by less than the bound set from
/// measurement; once the streams close, training goes on.
#[test]
fn hostile_clients_neither_stop_nor_exhaust_a_training_learner() {
    let _learners = beside_other_learners();
    use proto::pb::learner_client::LearnerClient;
    use tonic_health::pb::health_check_response::ServingStatus;
    let dir = tempfile::tempdir().unwrap();
    let (grpc, metrics) = (free_port(), free_port());
    let token = "t0ken";
    let learner = learner(dir.path(), grpc, metrics, 1, &["--token", token]);
    let limit = Duration::from_secs(60);
    let before = wait_for(metrics, limit, "training", |e| {
        value(e, "fuzzynav_policy_version") >= 2.0
    });
    let rss_before = rss_kib(learner.0.id());
    let addr = format!("127.0.0.1:{grpc}");
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .unwrap();

    let mut announced = vec![0u8; 5 + (256 << 10)];
    announced[1..5].copy_from_slice(&((1u32 << 20) - 1).to_be_bytes());
    let (uploads, refused_uploads) = runtime.block_on(hostile_streams(
        &addr,
        token,
        "UploadRollouts",
        300,
        &announced,
        false,
    ));
    assert_eq!(uploads.len(), learner::grpc::MAX_UPLOAD_STREAMS);
    assert_eq!(refused_uploads, 300 - learner::grpc::MAX_UPLOAD_STREAMS);
    // An empty SubscribePolicyRequest (have_version 0), then never a read.
    let (subscribers, refused_subscribers) = runtime.block_on(hostile_streams(
        &addr,
        token,
        "SubscribePolicy",
        100,
        &[0, 0, 0, 0, 0],
        true,
    ));
    assert_eq!((subscribers.len(), refused_subscribers), (100, 0));

    let (flood, seconds, oversize) = runtime.block_on(async {
        let channel = tonic::transport::Channel::from_shared(format!("http://{addr}"))
            .unwrap()
            .connect()
            .await
            .unwrap();
        let mut client = LearnerClient::new(channel);
        let register = |name: String| request(register_request(&name), Some(token));
        let mut flood = Vec::new();
        let start = Instant::now();
        for i in 0..500 {
            flood.push(
                client
                    .register(register(format!("flood-{i}")))
                    .await
                    .map(|_| ()),
            );
        }
        let seconds = start.elapsed().as_secs_f64();
        // Under the run's message bound, so that the name check itself answers.
        let oversize = client.register(register("x".repeat(64 << 10))).await;
        (flood, seconds, oversize)
    });
    let taken = flood.iter().filter(|r| r.is_ok()).count();
    let busy = flood
        .iter()
        .filter(|r| {
            r.as_ref()
                .is_err_and(|s| s.code() == tonic::Code::ResourceExhausted)
        })
        .count();
    assert_eq!(taken + busy, 500);
    let allowed =
        learner::hub::REGISTRATION_BURST + learner::hub::REGISTRATIONS_PER_SECOND * seconds;
    assert!(
        (taken as f64) <= allowed + 1.0,
        "{taken} of 500 registrations in {seconds:.2} s taken; the bucket allows {allowed:.0}"
    );
    assert_eq!(
        oversize.unwrap_err().code(),
        tonic::Code::InvalidArgument,
        "a 64 KiB name"
    );

    let version = value(&before, "fuzzynav_policy_version");
    let during = wait_for(metrics, limit, "training under attack", |e| {
        value(e, "fuzzynav_policy_version") >= version + 3.0
    });
    assert!(value(&during, "fuzzynav_ppo_value_loss").is_finite());
    assert!(value(&during, "fuzzynav_ppo_policy_loss").is_finite());
    let grown = rss_kib(learner.0.id()).saturating_sub(rss_before);
    println!(
        "RSS before {rss_before} KiB, grown by {grown} KiB under {} stalled uploads and {} \
         unread subscriptions",
        uploads.len(),
        subscribers.len()
    );
    assert!(grown < 256 << 10, "RSS grew by {grown} KiB");
    let serving = runtime.block_on(async {
        let channel = tonic::transport::Channel::from_shared(format!("http://{addr}"))
            .unwrap()
            .connect()
            .await
            .unwrap();
        let mut health = tonic_health::pb::health_client::HealthClient::new(channel);
        health
            .check(tonic_health::pb::HealthCheckRequest {
                service: String::new(),
            })
            .await
            .unwrap()
            .into_inner()
            .status
    });
    assert_eq!(serving, ServingStatus::Serving as i32);

    drop((uploads, subscribers));
    let version = value(&during, "fuzzynav_policy_version");
    wait_for(metrics, limit, "training after the attack", |e| {
        value(e, "fuzzynav_policy_version") >= version + 2.0
    });
}

/// A registered client that uploads a chunk of the current policy with plausible states and
/// rewards but forged log-probabilities (−10 000: a PPO ratio of e^10 000) gets it refused
/// as implausible by the trainer, which never trains on it; an honest actor then trains.
/// The learner has no local actor, so the forged chunk is the only one of its version.
#[test]
fn forged_log_probabilities_of_the_current_policy_are_refused() {
    let _learners = beside_other_learners();
    use proto::pb::learner_client::LearnerClient;
    let dir = tempfile::tempdir().unwrap();
    let (grpc, metrics) = (free_port(), free_port());
    let _learner = learner(dir.path(), grpc, metrics, 0, &[]);
    let limit = Duration::from_secs(60);
    wait_for(metrics, limit, "the learner's metrics", |e| {
        e.series.contains_key("fuzzynav_policy_version")
    });
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .unwrap();
    runtime.block_on(async {
        // The exporter answers before the gRPC server listens.
        let endpoint =
            tonic::transport::Channel::from_shared(format!("http://127.0.0.1:{grpc}")).unwrap();
        let start = Instant::now();
        let channel = loop {
            match endpoint.connect().await {
                Ok(c) => break c,
                Err(_) if start.elapsed() < limit => {
                    tokio::time::sleep(Duration::from_millis(50)).await;
                }
                Err(e) => panic!("the learner's gRPC server: {e}"),
            }
        };
        let mut client = LearnerClient::new(channel);
        let registered = client
            .register(request(register_request("forger"), None))
            .await
            .unwrap()
            .into_inner();
        let mut chunk = learner::bench_transport::synthetic_chunk(4, 32);
        chunk.actor_id = registered.actor_id;
        chunk.policy_version = registered.policy_version;
        chunk.learner_session = registered.learner_session;
        chunk.log_probs.fill(-1e4);
        let stream = tokio_stream::iter([proto::pb::RolloutChunk::from(chunk)]);
        let acks = client.upload_rollouts(request(stream, None)).await.unwrap();
        // Admitted by the hub (its states and rewards are plausible) …
        let ack = acks.into_inner().message().await.unwrap().unwrap();
        assert!(ack.accepted, "{ack:?}");
    });
    // … and refused by the trainer, which trains on nothing.
    let e = wait_for(metrics, limit, "the forged chunk refused", |e| {
        value(
            e,
            "fuzzynav_rollouts_rejected_total{reason=\"implausible\"}",
        ) >= 1.0
    });
    assert_eq!(value(&e, "fuzzynav_policy_version"), 0.0);
    let _honest = Proc(grpc_actor(grpc, None).spawn().unwrap());
    let after = wait_for(metrics, limit, "training by an honest actor", |e| {
        value(e, "fuzzynav_policy_version") >= 3.0
    });
    assert_eq!(
        value(&after, "fuzzynav_ppo_skipped_steps_total"),
        0.0,
        "nothing forged reached the update"
    );
}

/// A gRPC actor's registration with the shape of the runs `learner` starts (Env 1, 4 × 32).
fn register_request(name: &str) -> proto::pb::RegisterRequest {
    proto::pb::RegisterRequest {
        format_version: proto::FORMAT_VERSION,
        name: name.into(),
        env: Some(proto::pb::EnvConfig {
            env: 1,
            num_envs: 4,
            horizon: 32,
            seed: 1,
        }),
        previous_actor_id: None,
        transport: "grpc".into(),
    }
}

/// `msg` with `authorization: Bearer <token>` when there is a token.
fn request<T>(msg: T, token: Option<&str>) -> tonic::Request<T> {
    let mut r = tonic::Request::new(msg);
    if let Some(t) = token {
        r.metadata_mut()
            .insert("authorization", format!("Bearer {t}").parse().unwrap());
    }
    r
}

/// The status code of a call's answer (`Ok` when it was answered).
fn code<T>(answer: Result<tonic::Response<T>, tonic::Status>) -> tonic::Code {
    answer.map_or_else(|s| s.code(), |_| tonic::Code::Ok)
}

/// Which endpoints of a training learner with a token are open: every `Learner` method
/// refuses a call without the token (UNAUTHENTICATED) and takes one with it; `Policy` is
/// open unless `--guard-policy`; health and `/metrics` are always open.
#[test]
fn the_token_guards_the_learner_service_and_with_guard_policy_the_policy_service() {
    let _learners = beside_other_learners();
    use proto::pb;
    use tonic::Code;
    let token = "t0ken";
    for guard_policy in [false, true] {
        let dir = tempfile::tempdir().unwrap();
        let (grpc, metrics) = (free_port(), free_port());
        let mut extra = vec!["--token", token, "--transport", "grpc"];
        if guard_policy {
            extra.push("--guard-policy");
        }
        let _learner = learner(dir.path(), grpc, metrics, 0, &extra);
        let runtime = tokio::runtime::Runtime::new().unwrap();
        let codes = runtime.block_on(async {
            let url = format!("http://127.0.0.1:{grpc}");
            let channel = loop {
                match tonic::transport::Channel::from_shared(url.clone())
                    .unwrap()
                    .connect()
                    .await
                {
                    Ok(c) => break c,
                    Err(_) => tokio::time::sleep(Duration::from_millis(100)).await,
                }
            };
            // Probe once the learner says it serves: its first policy is loaded.
            let mut health = tonic_health::pb::health_client::HealthClient::new(channel.clone());
            let serving = tonic_health::pb::health_check_response::ServingStatus::Serving as i32;
            let start = Instant::now();
            while health
                .check(tonic_health::pb::HealthCheckRequest::default())
                .await
                .map_or(true, |r| r.into_inner().status != serving)
            {
                assert!(start.elapsed() < Duration::from_secs(30), "never SERVING");
                tokio::time::sleep(Duration::from_millis(100)).await;
            }
            let mut codes = BTreeMap::new();
            for authed in [false, true] {
                let t = authed.then_some(token);
                let mut learner = pb::learner_client::LearnerClient::new(channel.clone());
                let mut policy = pb::policy_client::PolicyClient::new(channel.clone());
                let register = register_request("probe");
                let state = vec![0.5; 11];
                let no_chunks = tokio_stream::iter(Vec::<pb::RolloutChunk>::new());
                let act = pb::ActRequest {
                    state: state.clone(),
                    robot_id: None,
                    sample: false,
                };
                let batch = pb::ActBatchRequest {
                    states: state,
                    count: 1,
                    sample: false,
                };
                let probe = tonic_health::pb::HealthCheckRequest::default();
                let results = [
                    (
                        "Register",
                        code(learner.register(request(register, t)).await),
                    ),
                    (
                        "Heartbeat",
                        code(learner.heartbeat(request(Default::default(), t)).await),
                    ),
                    (
                        "UploadRollouts",
                        code(learner.upload_rollouts(request(no_chunks, t)).await),
                    ),
                    (
                        "SubscribePolicy",
                        code(
                            learner
                                .subscribe_policy(request(Default::default(), t))
                                .await,
                        ),
                    ),
                    ("Act", code(policy.act(request(act, t)).await)),
                    ("ActBatch", code(policy.act_batch(request(batch, t)).await)),
                    ("Health", code(health.check(request(probe, t)).await)),
                ];
                for (name, c) in results {
                    codes.insert((name, authed), c);
                }
            }
            codes
        });
        let open = |name: &str| codes[&(name, false)] != Code::Unauthenticated;
        for name in ["Register", "Heartbeat", "UploadRollouts", "SubscribePolicy"] {
            assert!(!open(name), "{name} without the token: {codes:?}");
        }
        for name in ["Act", "ActBatch"] {
            assert_eq!(open(name), !guard_policy, "{name}: {codes:?}");
        }
        assert!(open("Health"), "{codes:?}");
        for ((name, authed), c) in &codes {
            if *authed {
                assert_ne!(*c, Code::Unauthenticated, "{name} with the token");
            }
        }
        assert_eq!(codes[&("Register", true)], Code::Ok);
        assert_eq!(codes[&("Act", true)], Code::Ok);
        let (status, _) = common::http_get(metrics, "/metrics").expect("/metrics answers");
        assert_eq!(status, 200, "/metrics is open");
    }
}

/// TLS with a CA generated here: a learner that asks for mutual TLS keeps training with its
/// local actor (which dials a plaintext loopback listener), a remote actor with a client
/// certificate joins over `https://` and delivers; a client without a certificate, one that
/// does not trust the CA and one that speaks plaintext are all refused.
#[test]
fn over_mutual_tls_a_remote_actor_delivers_and_clients_without_a_certificate_are_refused() {
    let _learners = beside_other_learners();
    use tonic::transport::{Certificate, ClientTlsConfig, Identity};
    let certs = tempfile::tempdir().unwrap();
    let dir = certs.path();
    certificates(dir, &["learner", "actor"]);
    let run = tempfile::tempdir().unwrap();
    let (grpc, metrics) = (free_port(), free_port());
    let path = |f: &str| dir.join(f).to_str().unwrap().to_string();
    let tls = [
        "--tls-cert".to_string(),
        path("learner.pem"),
        "--tls-key".into(),
        path("learner.key"),
        "--tls-client-ca".into(),
        path("ca.pem"),
    ];
    let tls: Vec<&str> = tls.iter().map(String::as_str).collect();
    let _learner = learner(run.path(), grpc, metrics, 1, &tls);
    let _remote = Proc(
        Command::new(BIN)
            .args(["actor", "--learner", &format!("https://localhost:{grpc}")])
            .args(["--transport", "grpc", "--envs", "4", "--horizon", "32"])
            .args(["--tls-ca", &path("ca.pem")])
            .args([
                "--tls-cert",
                &path("actor.pem"),
                "--tls-key",
                &path("actor.key"),
            ])
            .env("RUST_LOG", "warn")
            .env_remove("FUZZYNAV_TOKEN")
            .stdout(Stdio::null())
            .spawn()
            .unwrap(),
    );
    let limit = Duration::from_secs(60);
    let first = wait_for(
        metrics,
        limit,
        "chunks over TLS and over shared memory",
        |e| received(e, "grpc") >= 2.0 && received(e, "shm") >= 2.0,
    );
    let version = value(&first, "fuzzynav_policy_version");
    wait_for(metrics, limit, "training over TLS", |e| {
        value(e, "fuzzynav_policy_version") >= version + 2.0
    });

    let runtime = tokio::runtime::Runtime::new().unwrap();
    let ca = Certificate::from_pem(std::fs::read(dir.join("ca.pem")).unwrap());
    let identity = |name: &str| {
        Identity::from_pem(
            std::fs::read(dir.join(format!("{name}.pem"))).unwrap(),
            std::fs::read(dir.join(format!("{name}.key"))).unwrap(),
        )
    };
    let register = |url: String, tls: Option<ClientTlsConfig>| {
        runtime.block_on(async move {
            let mut endpoint = tonic::transport::Endpoint::from_shared(url).unwrap();
            if let Some(tls) = tls {
                endpoint = endpoint.tls_config(tls).unwrap();
            }
            let channel = endpoint.connect().await.map_err(|e| format!("{e:?}"))?;
            proto::pb::learner_client::LearnerClient::new(channel)
                .register(register_request("tls-probe"))
                .await
                .map(|_| ())
                .map_err(|s| format!("{s:?}"))
        })
    };
    let https = format!("https://localhost:{grpc}");
    let trusted = ClientTlsConfig::new().ca_certificate(ca.clone());
    assert_eq!(
        register(
            https.clone(),
            Some(trusted.clone().identity(identity("actor")))
        ),
        Ok(()),
        "a client with a certificate the CA signed"
    );
    assert!(
        register(https.clone(), Some(trusted)).is_err(),
        "a client without a certificate"
    );
    let other_ca = tempfile::tempdir().unwrap();
    certificates(other_ca.path(), &[]);
    let untrusted = ClientTlsConfig::new()
        .ca_certificate(Certificate::from_pem(
            std::fs::read(other_ca.path().join("ca.pem")).unwrap(),
        ))
        .identity(identity("actor"));
    assert!(
        register(https, Some(untrusted)).is_err(),
        "a client that does not trust the learner's CA"
    );
    assert!(
        register(format!("http://127.0.0.1:{grpc}"), None).is_err(),
        "plaintext"
    );
}

/// A network namespace with a veth link to this one, removed (with the link) when dropped —
/// also when the test fails. The learner side is `HOST`, the namespace side `PEER`.
struct Netns {
    name: String,
    host_link: String,
}

impl Netns {
    const HOST: &str = "10.213.0.1";
    const PEER: &str = "10.213.0.2";

    fn new() -> Self {
        let id = std::process::id() % 100_000;
        let ns = Self {
            name: format!("fzn{id}"),
            host_link: format!("fzh{id}"),
        };
        let peer_link = format!("fzp{id}");
        let ip = |args: &[&str]| {
            let out = Command::new("ip").args(args).output().unwrap();
            assert!(
                out.status.success(),
                "ip {args:?} (the test runs as root, as scripts/test does): {}",
                String::from_utf8_lossy(&out.stderr)
            );
        };
        let _ = Command::new("ip").args(["netns", "del", &ns.name]).output();
        ip(&["netns", "add", &ns.name]);
        ip(&[
            "link",
            "add",
            &ns.host_link,
            "type",
            "veth",
            "peer",
            "name",
            &peer_link,
        ]);
        ip(&["link", "set", &peer_link, "netns", &ns.name]);
        ip(&[
            "addr",
            "add",
            &format!("{}/30", Self::HOST),
            "dev",
            &ns.host_link,
        ]);
        ip(&["link", "set", &ns.host_link, "up"]);
        for args in [
            vec![
                "addr",
                "add",
                &format!("{}/30", Self::PEER),
                "dev",
                &peer_link,
            ],
            vec!["link", "set", &peer_link, "up"],
            vec!["link", "set", "lo", "up"],
        ] {
            ip(&[&["netns", "exec", &ns.name, "ip"], &args[..]].concat());
        }
        ns
    }

    /// Cuts (`false`) or restores (`true`) the link.
    fn link(&self, up: bool) {
        let state = if up { "up" } else { "down" };
        let status = Command::new("ip")
            .args(["link", "set", &self.host_link, state])
            .status()
            .unwrap();
        assert!(status.success());
    }

    /// `program` run inside the namespace.
    fn command(&self, program: &str) -> Command {
        let mut cmd = Command::new("ip");
        cmd.args(["netns", "exec", &self.name, program]);
        cmd
    }
}

impl Drop for Netns {
    fn drop(&mut self) {
        let _ = Command::new("ip")
            .args(["link", "del", &self.host_link])
            .output();
        let _ = Command::new("ip")
            .args(["netns", "del", &self.name])
            .output();
    }
}

/// A remote actor in its own network namespace, the link cut before it could register and
/// again while it streams: it registers once the link is back, the learner forgets it during
/// the cut (10 s of silence), and after the second repair it registers again and delivers —
/// the only actor, so the policy advances only through it.
#[test]
fn a_partitioned_remote_actor_registers_and_delivers_once_the_link_is_back() {
    let _learners = beside_other_learners();
    let net = Netns::new();
    let dir = tempfile::tempdir().unwrap();
    let (grpc, metrics) = (free_port(), free_port());
    let _learner = Proc(
        Command::new(BIN)
            .args(["train", "--env", "1", "--steps", "100000000", "--quiet"])
            .args(["--actors", "0", "--transport", "grpc", "--token", "t0ken"])
            .args(["--envs-per-actor", "4", "--horizon", "32"])
            .args(["--grpc", &format!("{}:{grpc}", Netns::HOST)])
            .args(["--metrics", &format!("127.0.0.1:{metrics}")])
            .arg("--run-dir")
            .arg(dir.path())
            .env("RUST_LOG", "warn")
            .stdout(Stdio::null())
            .spawn()
            .unwrap(),
    );
    wait_for(metrics, Duration::from_secs(30), "the learner", |_| true);
    net.link(false);
    let _actor = Proc(
        net.command(BIN)
            .args(["actor", "--learner", &format!("{}:{grpc}", Netns::HOST)])
            .args([
                "--transport",
                "grpc",
                "--envs",
                "4",
                "--horizon",
                "32",
                "--token",
                "t0ken",
            ])
            .env("RUST_LOG", "warn")
            .stdout(Stdio::null())
            .spawn()
            .unwrap(),
    );
    std::thread::sleep(Duration::from_secs(3));
    let cut = parse(&scrape(metrics).unwrap());
    assert_eq!(received(&cut, "grpc"), 0.0, "a chunk crossed a cut link");

    let start = Instant::now();
    net.link(true);
    let joined = wait_for(
        metrics,
        Duration::from_secs(30),
        "registration after the repair",
        |e| received(e, "grpc") >= 2.0,
    );
    println!(
        "registered and delivering {:.1} s after the first repair",
        start.elapsed().as_secs_f64()
    );

    net.link(false);
    let start = Instant::now();
    let forgotten = wait_for(
        metrics,
        Duration::from_secs(40),
        "the cut actor forgotten",
        |e| value(e, "fuzzynav_actors_connected{transport=\"grpc\"}") == 0.0,
    );
    println!(
        "forgotten {:.1} s into the second cut",
        start.elapsed().as_secs_f64()
    );
    assert!(
        value(&forgotten, "fuzzynav_policy_version") >= value(&joined, "fuzzynav_policy_version")
    );

    let start = Instant::now();
    net.link(true);
    let version = value(&forgotten, "fuzzynav_policy_version");
    let chunks = received(&forgotten, "grpc");
    wait_for(
        metrics,
        Duration::from_secs(40),
        "delivery after the second repair",
        |e| {
            value(e, "fuzzynav_actors_connected{transport=\"grpc\"}") == 1.0
                && received(e, "grpc") >= chunks + 2.0
                && value(e, "fuzzynav_policy_version") > version
        },
    );
    println!(
        "delivering again {:.1} s after the second repair",
        start.elapsed().as_secs_f64()
    );
}
