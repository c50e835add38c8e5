//! `docker compose up` for real: deploy/docker-compose.yml started on the Docker Engine with
//! images deploy/images makes from Debian's packages and this build's binaries (no registry
//! is reached), then scaled, killed and partitioned. Prometheus, inside the cluster, must
//! scrape the learner and every actor replica; the learner must train on, take back actors
//! that were killed or cut off, and continue its run from the checkpoint volume after its
//! own container is killed. Grafana has no Debian package, so the cluster here runs without
//! it (its dashboard is checked against a real Prometheus in `deploy.rs`).
//!
//! Every compose project here is taken down with `down -v` when its guard drops — also when
//! a step fails — and the tests check that no container, network or volume is left. They
//! need the engine and root (debootstrap): `scripts/test` runs them so, and a missing tool
//! fails them with what to install.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::OnceLock;
use std::time::{Duration, Instant};

mod common;
use common::{free_port, metric, query, scrape};

const LEARNER: &str = env!("CARGO_BIN_EXE_fuzzynav-learner");
const ACTOR: &str = env!("CARGO_BIN_EXE_fuzzynav-actor");
/// What the learner forgets a silent actor after (`learner::hub`), plus a margin.
const PARTITION: Duration = Duration::from_secs(15);

fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .unwrap()
        .to_path_buf()
}

/// Runs `cmd`; stdout if it succeeds, else stdout and stderr in the error.
fn output(cmd: &mut Command) -> Result<String, String> {
    let out = cmd
        .output()
        .map_err(|e| format!("{cmd:?} did not start: {e}"))?;
    let stdout = String::from_utf8_lossy(&out.stdout).into_owned();
    if out.status.success() {
        Ok(stdout)
    } else {
        Err(format!(
            "{cmd:?} failed ({}):\n{stdout}{}",
            out.status,
            String::from_utf8_lossy(&out.stderr)
        ))
    }
}

fn docker(args: &[&str]) -> String {
    output(Command::new("docker").args(args)).unwrap_or_else(|e| panic!("{e}"))
}

/// The compose projects of these tests whose test process is gone: a run killed before its
/// guards dropped (a CI timeout, SIGKILL) leaves its project behind, and the next run takes
/// it down.
fn take_down_stale_projects() {
    let mut projects: Vec<String> = compose_resources(&[
        "--filter",
        "label=com.docker.compose.project",
        "--format",
        "{{.Label \"com.docker.compose.project\"}}",
    ])
    .into_iter()
    .map(|(_, project)| project)
    .collect();
    projects.sort_unstable();
    projects.dedup();
    for project in projects {
        let pid = ["fuzzynavci", "fuzzynavfail"]
            .iter()
            .find_map(|p| project.strip_prefix(p)?.parse::<u32>().ok());
        let Some(pid) = pid else { continue };
        if pid == std::process::id() || Path::new(&format!("/proc/{pid}")).exists() {
            continue;
        }
        eprintln!("taking down {project}, left by an earlier run");
        let _ = Command::new("docker-compose")
            .args(["-p", &project, "-f"])
            .arg(repo().join("deploy/docker-compose.yml"))
            .args(["down", "-v", "--remove-orphans", "--timeout", "5"])
            .env("FUZZYNAV_TOKEN", "stale")
            .output();
    }
}

/// The image names deploy/images printed, made once per test process: `NAME=image` pairs.
fn images() -> &'static [(String, String)] {
    static IMAGES: OnceLock<Vec<(String, String)>> = OnceLock::new();
    IMAGES.get_or_init(|| {
        take_down_stale_projects();
        let bins = tempfile::tempdir().unwrap();
        std::fs::copy(LEARNER, bins.path().join("learner")).unwrap();
        std::fs::copy(ACTOR, bins.path().join("actor")).unwrap();
        let start = Instant::now();
        let out = output(Command::new(repo().join("deploy/images")).arg(bins.path()))
            .unwrap_or_else(|e| {
                panic!("{e}\n(needs the Docker Engine, debootstrap and root; scripts/test)")
            });
        println!("images: {:.1} s", start.elapsed().as_secs_f64());
        out.lines()
            .filter_map(|l| l.split_once('='))
            .map(|(k, v)| (k.to_string(), v.to_string()))
            .collect()
    })
}

/// A compose project of deploy/docker-compose.yml on free loopback ports, taken down with
/// its volumes when dropped.
struct Cluster {
    project: String,
    env: Vec<(String, String)>,
    override_file: PathBuf,
    grpc: u16,
    metrics: u16,
    prometheus: u16,
    _dir: tempfile::TempDir,
}

impl Cluster {
    /// The project `name` (made unique to this process) with `token`, the learner training
    /// the shipped deploy/run.toml checkpointed every `checkpoint_every` updates.
    fn new(name: &str, token: &str, checkpoint_every: u32) -> Cluster {
        let (grpc, metrics, prometheus) = (free_port(), free_port(), free_port());
        let dir = tempfile::tempdir().unwrap();
        let shipped = std::fs::read_to_string(repo().join("deploy/run.toml")).unwrap();
        let run: String = shipped
            .lines()
            .map(|l| {
                if l.starts_with("checkpoint_every") {
                    format!("checkpoint_every = {checkpoint_every}")
                } else {
                    l.to_string()
                }
            })
            .collect::<Vec<_>>()
            .join("\n");
        let run_toml = dir.path().join("run.toml");
        std::fs::write(&run_toml, run).unwrap();
        let override_file = dir.path().join("ci.yml");
        std::fs::write(
            &override_file,
            format!(
                "services:\n  learner:\n    volumes:\n      - {}:/etc/fuzzynav/run.toml:ro\n",
                run_toml.display()
            ),
        )
        .unwrap();
        // The container's unprivileged user reads the mounted config.
        use std::os::unix::fs::PermissionsExt;
        std::fs::set_permissions(dir.path(), std::fs::Permissions::from_mode(0o755)).unwrap();
        std::fs::set_permissions(&run_toml, std::fs::Permissions::from_mode(0o644)).unwrap();
        let mut env: Vec<(String, String)> = images().to_vec();
        env.extend([
            ("FUZZYNAV_TOKEN".into(), token.into()),
            ("FUZZYNAV_GRPC_PORT".into(), grpc.to_string()),
            ("FUZZYNAV_METRICS_PORT".into(), metrics.to_string()),
            ("PROMETHEUS_PORT".into(), prometheus.to_string()),
        ]);
        Cluster {
            project: format!("fuzzynav{name}{}", std::process::id()),
            env,
            override_file,
            grpc,
            metrics,
            prometheus,
            _dir: dir,
        }
    }

    fn command(&self, args: &[&str]) -> Command {
        let mut c = Command::new("docker-compose");
        c.arg("-p")
            .arg(&self.project)
            .arg("-f")
            .arg(repo().join("deploy/docker-compose.yml"))
            .arg("-f")
            .arg(&self.override_file)
            .args(args)
            .envs(self.env.iter().map(|(k, v)| (k, v)));
        c
    }

    fn compose(&self, args: &[&str]) -> String {
        output(&mut self.command(args)).unwrap_or_else(|e| panic!("{e}"))
    }

    /// `up -d` the learner, `actors` actor replicas and Prometheus (Grafana left out).
    fn up(&self, actors: usize) {
        let scale = format!("actor={actors}");
        self.compose(&[
            "up",
            "-d",
            "--no-build",
            "--no-recreate",
            "--scale",
            &scale,
            "learner",
            "actor",
            "prometheus",
        ]);
    }

    /// The ids of the service's containers, running or not.
    fn containers(&self, service: &str) -> Vec<String> {
        self.compose(&["ps", "-a", "-q", service])
            .lines()
            .map(str::to_string)
            .collect()
    }

    fn network(&self) -> String {
        format!("{}_default", self.project)
    }

    /// The learner's own metrics, over its published port.
    fn learner_metrics(&self) -> Option<String> {
        scrape(self.metrics)
    }

    fn logs(&self, container: &str) -> String {
        let out = Command::new("docker")
            .args(["logs", container])
            .output()
            .unwrap();
        format!(
            "{}{}",
            String::from_utf8_lossy(&out.stdout),
            String::from_utf8_lossy(&out.stderr)
        )
    }
}

impl Drop for Cluster {
    fn drop(&mut self) {
        let down = self
            .command(&["down", "-v", "--remove-orphans", "--timeout", "10"])
            .output();
        if !matches!(&down, Ok(o) if o.status.success()) {
            eprintln!(
                "docker-compose down -v of {} failed: {down:?}",
                self.project
            );
        }
    }
}

/// What of the project is left: containers, networks and volumes carrying its label.
fn leftovers(project: &str) -> Vec<String> {
    let label = format!("label=com.docker.compose.project={project}");
    compose_resources(&["-q", "--filter", &label])
        .into_iter()
        .map(|(what, id)| format!("{what}: {id}"))
        .collect()
}

/// Each line `docker ps -a` / `network ls` / `volume ls` print with `args`, and which list
/// it came from.
fn compose_resources(args: &[&str]) -> Vec<(&'static str, String)> {
    ["ps -a", "network ls", "volume ls"]
        .into_iter()
        .flat_map(|what| {
            let mut cmd: Vec<&str> = what.split(' ').collect();
            cmd.extend(args);
            docker(&cmd)
                .lines()
                .map(|line| (what, line.to_string()))
                .collect::<Vec<_>>()
        })
        .collect()
}

/// Polls `probe` every half second until it gives a value or `timeout` passes (then fails
/// with `what` and the probe's last complaint).
fn eventually<T>(timeout: Duration, what: &str, mut probe: impl FnMut() -> Result<T, String>) -> T {
    let start = Instant::now();
    loop {
        match probe() {
            Ok(v) => return v,
            Err(e) if start.elapsed() > timeout => {
                panic!("timed out after {timeout:?} waiting for {what}: {e}")
            }
            Err(_) => std::thread::sleep(Duration::from_millis(500)),
        }
    }
}

/// The learner's series `series`, once its metrics answer and `ok` holds for them.
fn learner_until(c: &Cluster, timeout: Duration, what: &str, ok: impl Fn(&str) -> bool) -> String {
    eventually(timeout, what, || {
        let text = c
            .learner_metrics()
            .ok_or_else(|| "the learner's metrics do not answer".to_string())?;
        if ok(&text) {
            Ok(text)
        } else {
            Err(text
                .lines()
                .filter(|l| {
                    l.starts_with("fuzzynav_actors_connected")
                        || l.starts_with("fuzzynav_policy_version")
                })
                .collect::<Vec<_>>()
                .join("; "))
        }
    })
}

fn version(text: &str) -> f64 {
    metric(text, "fuzzynav_policy_version")
}

fn grpc_actors(text: &str) -> f64 {
    metric(text, "fuzzynav_actors_connected{transport=\"grpc\"}")
}

/// The vector of an instant Prometheus query as (labels, value) pairs.
fn vector(port: u16, expr: &str) -> Result<Vec<(serde_json::Value, f64)>, String> {
    let data = query(port, expr)?;
    Ok(data["result"]
        .as_array()
        .ok_or_else(|| format!("not a vector: {data}"))?
        .iter()
        .map(|r| {
            let v = r["value"][1]
                .as_str()
                .unwrap_or("NaN")
                .parse()
                .unwrap_or(f64::NAN);
            (r["metric"].clone(), v)
        })
        .collect())
}

/// Prometheus's `up` of each job: how many targets it has and how many are up.
fn targets_up(port: u16) -> Result<(usize, usize, usize, usize), String> {
    let up = vector(port, "up")?;
    let count = |job: &str, only_up: bool| {
        up.iter()
            .filter(|(m, v)| m["job"] == job && (!only_up || *v == 1.0))
            .count()
    };
    Ok((
        count("fuzzynav-learner", false),
        count("fuzzynav-learner", true),
        count("fuzzynav-actor", false),
        count("fuzzynav-actor", true),
    ))
}

/// Waits until Prometheus has `actors` actor targets and the learner's, all up.
fn all_scraped(c: &Cluster, actors: usize, timeout: Duration) {
    eventually(timeout, "Prometheus scraping every target", || {
        let t = targets_up(c.prometheus)?;
        if t == (1, 1, actors, actors) {
            Ok(())
        } else {
            Err(format!("(learner targets, up, actor targets, up) = {t:?}"))
        }
    })
}

/// A policy query over the learner's published gRPC port: the version that answered and
/// the mean action for a plausible state.
fn policy_query(port: u16) -> Result<(u64, Vec<f32>), String> {
    use proto::pb;
    use proto::pb::policy_client::PolicyClient;
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .unwrap();
    rt.block_on(async {
        let channel = tonic::transport::Channel::from_shared(format!("http://127.0.0.1:{port}"))
            .unwrap()
            .connect_timeout(Duration::from_secs(5))
            .connect()
            .await
            .map_err(|e| e.to_string())?;
        let state: Vec<f32> = (0..11).map(|i| (i % 5) as f32 * 0.2 - 0.4).collect();
        let answer = PolicyClient::new(channel)
            .act(pb::ActRequest {
                state,
                robot_id: None,
                sample: false,
            })
            .await
            .map_err(|e| e.to_string())?
            .into_inner();
        Ok((answer.policy_version, answer.action))
    })
}

/// Marks the time a step took.
struct Steps(Instant);

impl Steps {
    fn done(&mut self, what: &str) {
        println!("{what}: {:.1} s", self.0.elapsed().as_secs_f64());
        self.0 = Instant::now();
    }
}

/// The whole life of a cluster: up with two actors, scraped and training, queried; an actor
/// with the wrong token refused; scaled to four; an actor `docker kill`ed (a user's stop:
/// training goes on, `up` starts it again) and one crashed (its process SIGKILLed: the
/// restart policy brings it back); one cut off its network past the heartbeat timeout and
/// reconnected; the learner killed and started again from its checkpoint volume; `down -v`.
#[test]
fn the_compose_cluster_trains_scales_and_survives_kills_partitions_and_a_learner_kill() {
    let token = format!("ci-{:x}", std::process::id() as u64 * 2_654_435_761);
    let c = Cluster::new("ci", &token, 2);
    let mut steps = Steps(Instant::now());
    images();
    steps.done("images");

    c.up(2);
    let first = learner_until(
        &c,
        Duration::from_secs(120),
        "two actors and a first update",
        |t| grpc_actors(t) == 2.0 && version(t) >= 1.0,
    );
    all_scraped(&c, 2, Duration::from_secs(90));
    steps.done("up, 2 actors connected, learner and both replicas scraped");

    // The training series, read by the cluster's own Prometheus.
    let series = eventually(
        Duration::from_secs(120),
        "the arrival and crash rates",
        || {
            let arrival = vector(c.prometheus, "fuzzynav_arrival_rate")?;
            let crash = vector(c.prometheus, "fuzzynav_crash_rate")?;
            let steps = vector(c.prometheus, "rate(fuzzynav_env_steps_total[30s])")?;
            let actor_steps = vector(
                c.prometheus,
                "sum(rate(fuzzynav_actor_env_steps_total[30s]))",
            )?;
            match (&arrival[..], &crash[..], &steps[..], &actor_steps[..]) {
                ([a], [c], [s], [r]) if s.1 > 0.0 && r.1 > 0.0 => Ok((a.1, c.1, s.1, r.1)),
                _ => Err(format!("{arrival:?} {crash:?} {steps:?} {actor_steps:?}")),
            }
        },
    );
    println!(
        "Prometheus: arrival rate {:.2}, crash rate {:.2}, learner env-steps/s {:.0}, \
         actors' env-steps/s {:.0}",
        series.0, series.1, series.2, series.3
    );
    let later = learner_until(
        &c,
        Duration::from_secs(120),
        "the policy version to advance",
        |t| version(t) > version(&first),
    );
    println!("policy version {} → {}", version(&first), version(&later));
    let (answered_by, action) = eventually(Duration::from_secs(30), "a policy query", || {
        policy_query(c.grpc)
    });
    assert!(
        answered_by >= 1,
        "the policy service answered with version {answered_by}"
    );
    assert!(
        action.len() == 2 && action.iter().all(|a| a.is_finite() && a.abs() <= 1.0),
        "{action:?}"
    );
    steps.done("series present, version advancing, policy query answered");

    // An actor with someone else's token is refused, and says so.
    let wrong = output(
        c.command(&[
            "run",
            "--rm",
            "--no-deps",
            "-T",
            "-e",
            "FUZZYNAV_TOKEN=not-the-token",
            "actor",
        ])
        .env("COMPOSE_INTERACTIVE_NO_CLI", "1"),
    );
    let refusal = wrong.expect_err("an actor with a wrong token ran on");
    assert!(refusal.contains("refused this actor"), "{refusal}");
    assert_eq!(grpc_actors(&c.learner_metrics().unwrap()), 2.0);
    steps.done("an actor with a wrong token refused");

    c.up(4);
    learner_until(&c, Duration::from_secs(90), "four actors", |t| {
        grpc_actors(t) == 4.0
    });
    all_scraped(&c, 4, Duration::from_secs(90));
    steps.done("scaled to 4 actors, all scraped");

    // A user's `docker kill`: the learner forgets the actor and trains on with three.
    let actors = c.containers("actor");
    assert_eq!(actors.len(), 4, "{actors:?}");
    docker(&["kill", &actors[0]]);
    let three = learner_until(
        &c,
        Duration::from_secs(60),
        "the killed actor forgotten",
        |t| grpc_actors(t) == 3.0,
    );
    learner_until(&c, Duration::from_secs(60), "training on with three", |t| {
        version(t) > version(&three)
    });
    c.up(4);
    learner_until(&c, Duration::from_secs(90), "the killed actor back", |t| {
        grpc_actors(t) == 4.0
    });
    steps.done("docker kill of an actor: trained on with 3, `up` brought it back");

    // A crash: the kernel kills the container's process; the restart policy restarts it.
    let registered = |id: &str| c.logs(id).matches("registered with the learner").count();
    let sessions_before = registered(&actors[1]);
    let pid = docker(&["inspect", "-f", "{{.State.Pid}}", &actors[1]]);
    output(Command::new("kill").args(["-KILL", pid.trim()])).unwrap();
    let crashed_at = Instant::now();
    eventually(
        Duration::from_secs(60),
        "the crashed actor restarted",
        || {
            let count = docker(&[
                "inspect",
                "-f",
                "{{.RestartCount}} {{.State.Running}}",
                &actors[1],
            ]);
            (count.trim() == "1 true").then_some(()).ok_or(count)
        },
    );
    // Its logs span both runs: the restarted process has registered anew.
    eventually(
        Duration::from_secs(60),
        "the restarted actor registered",
        || {
            let n = registered(&actors[1]);
            (n > sessions_before)
                .then_some(())
                .ok_or(format!("{n} sessions"))
        },
    );
    println!(
        "crash: restarted and registered again {:.1} s after the SIGKILL",
        crashed_at.elapsed().as_secs_f64()
    );
    learner_until(&c, Duration::from_secs(90), "four actors again", |t| {
        grpc_actors(t) == 4.0
    });
    steps.done("crash of an actor: restarted by the restart policy, registered again");

    // A partition longer than the heartbeat timeout.
    let cut = &actors[2];
    let sessions_before = registered(cut);
    docker(&["network", "disconnect", &c.network(), cut]);
    let cut_at = Instant::now();
    learner_until(
        &c,
        PARTITION + Duration::from_secs(30),
        "the cut actor forgotten",
        |t| grpc_actors(t) == 3.0,
    );
    let forgotten_after = cut_at.elapsed();
    std::thread::sleep(PARTITION.saturating_sub(forgotten_after));
    let before = learner_until(&c, Duration::from_secs(5), "the learner", |_| true);
    let repaired_at = Instant::now();
    // Compose's alias, so that Prometheus finds the replica under `actor` again.
    docker(&["network", "connect", "--alias", "actor", &c.network(), cut]);
    let rejoined = learner_until(&c, Duration::from_secs(90), "the cut actor back", |t| {
        grpc_actors(t) == 4.0
            && metric(t, "fuzzynav_rollouts_received_total{transport=\"grpc\"}")
                > metric(
                    &before,
                    "fuzzynav_rollouts_received_total{transport=\"grpc\"}",
                )
    });
    eventually(
        Duration::from_secs(60),
        "the cut actor registered again",
        || {
            let n = registered(cut);
            (n > sessions_before)
                .then_some(())
                .ok_or(format!("{n} sessions"))
        },
    );
    let back_after = repaired_at.elapsed();
    all_scraped(&c, 4, Duration::from_secs(90));
    println!(
        "partition of {:.1} s: forgotten after {:.1} s; registered and delivering {:.1} s after \
         the repair; version {} at the repair, {} once it delivered",
        (repaired_at - cut_at).as_secs_f64(),
        forgotten_after.as_secs_f64(),
        back_after.as_secs_f64(),
        version(&before),
        version(&rejoined)
    );
    steps.done("partition of an actor: forgotten, registered and delivering again");

    // The learner killed: started again, it continues its run from the checkpoint volume.
    let killed_at = version(&learner_until(
        &c,
        Duration::from_secs(60),
        "a checkpoint",
        |t| version(t) >= 4.0,
    ));
    let learner = c.containers("learner").remove(0);
    docker(&["kill", &learner]);
    c.up(4);
    let resumed = learner_until(&c, Duration::from_secs(120), "the learner back", |_| true);
    let logs = c.logs(&learner);
    let from = logs
        .lines()
        .filter(|l| l.contains("resuming the run from its checkpoint"))
        .find_map(|l| {
            l.split("policy_version=")
                .nth(1)?
                .split_whitespace()
                .next()?
                .parse::<f64>()
                .ok()
        })
        .unwrap_or_else(|| panic!("the restarted learner did not resume:\n{logs}"));
    println!(
        "learner kill: version {killed_at} read before the kill, resumed from the checkpoint \
         of version {from}, {} at its first scrape",
        version(&resumed)
    );
    assert!(
        version(&resumed) >= from,
        "the resumed learner reports version {}",
        version(&resumed)
    );
    // checkpoint_every = 2: at most two updates are lost, never the run.
    assert!(
        from >= killed_at - 2.0,
        "resumed at {from} after being killed at {killed_at}"
    );
    learner_until(
        &c,
        Duration::from_secs(120),
        "training on after the restart",
        |t| version(t) > killed_at && grpc_actors(t) == 4.0,
    );
    steps.done("learner kill: resumed from the checkpoint, actors back, version advancing");

    let project = c.project.clone();
    drop(c);
    let left = leftovers(&project);
    assert!(left.is_empty(), "down -v left {left:?}");
    steps.done("down -v, nothing left");
}

/// A step that fails in the middle of a test still takes the project down with its volumes.
#[test]
fn a_failing_step_still_leaves_no_container_network_or_volume() {
    let c = Cluster::new("fail", "a-token", 2);
    let project = c.project.clone();
    let failed = std::panic::catch_unwind(std::panic::AssertUnwindSafe(move || {
        c.compose(&["up", "-d", "--no-build", "--no-deps", "prometheus"]);
        assert!(!leftovers(&c.project).is_empty(), "nothing was started");
        panic!("a deliberate failure: the guard must still take the project down");
    }));
    assert!(failed.is_err());
    let left = leftovers(&project);
    assert!(left.is_empty(), "left behind after a failure: {left:?}");
}
