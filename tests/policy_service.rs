//! `learner serve` over a real socket: gRPC health says SERVING, reflection lists
//! `fuzzynav.v1.Policy`, `Act` answers what the library computes for the same state, bad
//! states get INVALID_ARGUMENT, and concurrent clients are answered in shared forward passes.

use std::io::{BufRead, BufReader};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use learner::{TrainConfig, Trainer};
use policy::LoadedPolicy;
use proto::pb;
use proto::pb::policy_client::PolicyClient;
use sim_core::{ACTION_DIM, STATE_DIM};
use tokio_stream::StreamExt;
use tonic::transport::Channel;

mod common;
use common::{Proc, certificates, free_port};

const BIN: &str = env!("CARGO_BIN_EXE_fuzzynav-learner");

/// A policy blob with non-trivial weights and normaliser (a fresh orthogonal init).
fn blob(dir: &std::path::Path) -> (std::path::PathBuf, Vec<u8>) {
    let bytes = Trainer::new(TrainConfig::default()).unwrap().policy_blob();
    let path = dir.join("policy.blob");
    std::fs::write(&path, &bytes).unwrap();
    (path, bytes)
}

/// Starts `learner serve` on a free port with `extra` flags; returns it and its address.
fn serve(blob: &std::path::Path, metrics: u16, extra: &[&str]) -> (Proc, String) {
    let mut child = Command::new(BIN)
        .args(["serve", "--grpc", "127.0.0.1:0"])
        .args(["--metrics", &format!("127.0.0.1:{metrics}")])
        .arg("--checkpoint")
        .arg(blob)
        .args(extra)
        .env("RUST_LOG", "warn")
        .env_remove("FUZZYNAV_TOKEN")
        .stdout(Stdio::piped())
        .spawn()
        .unwrap();
    let mut line = String::new();
    BufReader::new(child.stdout.take().unwrap())
        .read_line(&mut line)
        .unwrap();
    let addr = line
        .trim()
        .rsplit(' ')
        .next()
        .unwrap_or_else(|| panic!("no address in {line:?}"))
        .to_string();
    (Proc(child), format!("http://{addr}"))
}

fn metric(text: &str, name: &str) -> f64 {
    text.lines()
        .find_map(|l| l.strip_prefix(name)?.strip_prefix(' ')?.parse().ok())
        .unwrap_or(0.0)
}

/// Actions as the simulator applies them, and as the service answers them.
fn clipped(actions: Vec<f32>) -> Vec<f32> {
    actions.into_iter().map(|a| a.clamp(-1.0, 1.0)).collect()
}

fn state(k: usize) -> Vec<f32> {
    (0..11)
        .map(|i| ((i + 3 * k) % 7) as f32 * 0.3 - 0.5)
        .collect()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_policy_service_answers_like_the_library_and_batches_under_load() {
    let dir = tempfile::tempdir().unwrap();
    let (path, bytes) = blob(dir.path());
    let metrics = free_port();
    let (_server, addr) = serve(&path, metrics, &[]);
    let channel = Channel::from_shared(addr).unwrap().connect().await.unwrap();

    // Health and reflection: what standard tools ask first.
    let mut health = tonic_health::pb::health_client::HealthClient::new(channel.clone());
    let status = health
        .check(tonic_health::pb::HealthCheckRequest {
            service: "fuzzynav.v1.Policy".into(),
        })
        .await
        .unwrap()
        .into_inner()
        .status;
    assert_eq!(
        status,
        tonic_health::pb::health_check_response::ServingStatus::Serving as i32
    );
    use tonic_reflection::pb::v1::server_reflection_client::ServerReflectionClient;
    use tonic_reflection::pb::v1::server_reflection_request::MessageRequest;
    use tonic_reflection::pb::v1::server_reflection_response::MessageResponse;
    let mut reflection = ServerReflectionClient::new(channel.clone());
    let request = tonic_reflection::pb::v1::ServerReflectionRequest {
        host: String::new(),
        message_request: Some(MessageRequest::ListServices(String::new())),
    };
    let mut answers = reflection
        .server_reflection_info(tokio_stream::iter([request]))
        .await
        .unwrap()
        .into_inner();
    let answer = answers.next().await.unwrap().unwrap();
    let Some(MessageResponse::ListServicesResponse(list)) = answer.message_response else {
        panic!("not a service list: {answer:?}");
    };
    let names: Vec<_> = list.service.iter().map(|s| s.name.as_str()).collect();
    assert!(names.contains(&"fuzzynav.v1.Policy"), "{names:?}");

    // Act = the library's mean action for the same raw state.
    let library =
        LoadedPolicy::from_blob(&bytes, STATE_DIM, ACTION_DIM, &policy::Device::default()).unwrap();
    let mut client = PolicyClient::new(channel.clone());
    for k in 0..5 {
        let s = state(k);
        let got = client
            .act(pb::ActRequest {
                state: s.clone(),
                robot_id: Some(7),
                sample: false,
            })
            .await
            .unwrap()
            .into_inner();
        let want = clipped(library.means(&s, &policy::Device::default()));
        assert_eq!(got.robot_id, Some(7));
        assert_eq!(got.policy_version, library.version);
        assert_eq!(got.action.len(), 2);
        for (g, w) in got.action.iter().zip(&want) {
            assert!((g - w).abs() < 1e-5, "{:?} vs {want:?}", got.action);
        }
    }
    // A sampled action differs from the mean; a batch answers row by row.
    let sampled = client
        .act(pb::ActRequest {
            state: state(0),
            robot_id: None,
            sample: true,
        })
        .await
        .unwrap()
        .into_inner();
    assert_ne!(
        sampled.action,
        library.means(&state(0), &policy::Device::default())
    );
    let batch: Vec<f32> = (0..3).flat_map(state).collect();
    let got = client
        .act_batch(pb::ActBatchRequest {
            states: batch.clone(),
            count: 3,
            sample: false,
        })
        .await
        .unwrap()
        .into_inner();
    let want = clipped(library.means(&batch, &policy::Device::default()));
    assert_eq!(got.actions.len(), 6);
    for (g, w) in got.actions.iter().zip(&want) {
        assert!((g - w).abs() < 1e-5);
    }
    // Samples of this untrained policy (σ = 1) often fall outside [-1, 1]; a robot gets
    // them clipped, as the simulator applies them.
    let many: Vec<f32> = (0..64).flat_map(|k| state(k % 5)).collect();
    let sampled = client
        .act_batch(pb::ActBatchRequest {
            states: many,
            count: 64,
            sample: true,
        })
        .await
        .unwrap()
        .into_inner();
    assert!(
        sampled.actions.iter().all(|a| (-1.0..=1.0).contains(a)),
        "{:?}",
        sampled.actions
    );

    // Bad states: INVALID_ARGUMENT, and the server stays up.
    let short = client
        .act(pb::ActRequest {
            state: vec![0.0; 10],
            robot_id: None,
            sample: false,
        })
        .await
        .unwrap_err();
    assert_eq!(short.code(), tonic::Code::InvalidArgument);
    let mut nan = state(1);
    nan[4] = f32::NAN;
    let bad = client
        .act(pb::ActRequest {
            state: nan,
            robot_id: None,
            sample: false,
        })
        .await
        .unwrap_err();
    assert_eq!(bad.code(), tonic::Code::InvalidArgument);
    let mismatch = client
        .act_batch(pb::ActBatchRequest {
            states: vec![0.0; 22],
            count: 3,
            sample: false,
        })
        .await
        .unwrap_err();
    assert_eq!(mismatch.code(), tonic::Code::InvalidArgument);

    // Load: 64 clients × 25 requests at once (bounded in count and time); the inference
    // thread answers them in fewer forward passes than requests.
    let before = common::scrape(metrics).expect("/metrics answers");
    let (rows0, batches0) = (
        metric(&before, "fuzzynav_policy_batch_rows_sum"),
        metric(&before, "fuzzynav_policy_batch_rows_count"),
    );
    let start = Instant::now();
    let mut tasks = Vec::new();
    for c in 0..64 {
        let mut client = PolicyClient::new(channel.clone());
        tasks.push(tokio::spawn(async move {
            for k in 0..25 {
                client
                    .act(pb::ActRequest {
                        state: state(c + k),
                        robot_id: Some(c as u32),
                        sample: false,
                    })
                    .await
                    .unwrap();
            }
        }));
    }
    for t in tasks {
        tokio::time::timeout(Duration::from_secs(60), t)
            .await
            .expect("the load test took over 60 s")
            .unwrap();
    }
    assert!(start.elapsed() < Duration::from_secs(60));
    let after = common::scrape(metrics).expect("/metrics answers");
    let rows = metric(&after, "fuzzynav_policy_batch_rows_sum") - rows0;
    let batches = metric(&after, "fuzzynav_policy_batch_rows_count") - batches0;
    assert_eq!(rows, 1600.0, "every request answered once");
    assert!(
        batches < rows,
        "{batches} forward passes for {rows} requests: no batching"
    );
}

/// `learner serve` over TLS with a token: a caller that trusts the CA and sends the token is
/// answered; without the token it gets UNAUTHENTICATED; plaintext gets nothing.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn over_tls_with_a_token_the_policy_answers_only_callers_with_the_token() {
    use tonic::transport::{Certificate, ClientTlsConfig, Endpoint};
    let dir = tempfile::tempdir().unwrap();
    certificates(dir.path(), &["server"]);
    let (path, _) = blob(dir.path());
    let file = |f: &str| dir.path().join(f).to_str().unwrap().to_string();
    let (cert, key) = (file("server.pem"), file("server.key"));
    let tls = ["--tls-cert", &cert, "--tls-key", &key, "--token", "s3cret"];
    let (_server, addr) = serve(&path, free_port(), &tls);
    let port = addr.rsplit(':').next().unwrap();
    let ca = Certificate::from_pem(std::fs::read(dir.path().join("ca.pem")).unwrap());
    let channel = Endpoint::from_shared(format!("https://localhost:{port}"))
        .unwrap()
        .tls_config(ClientTlsConfig::new().ca_certificate(ca))
        .unwrap()
        .connect()
        .await
        .unwrap();
    let act = || pb::ActRequest {
        state: state(0),
        robot_id: None,
        sample: false,
    };
    let mut client = PolicyClient::new(channel);
    let refused = client.act(act()).await.unwrap_err();
    assert_eq!(refused.code(), tonic::Code::Unauthenticated);
    let mut with_token = tonic::Request::new(act());
    with_token
        .metadata_mut()
        .insert("authorization", "Bearer s3cret".parse().unwrap());
    assert_eq!(
        client
            .act(with_token)
            .await
            .unwrap()
            .into_inner()
            .action
            .len(),
        2
    );
    let plaintext = Channel::from_shared(format!("http://127.0.0.1:{port}")).unwrap();
    let answer = match plaintext.connect().await {
        Ok(c) => PolicyClient::new(c).act(act()).await.map(|_| ()),
        Err(e) => Err(tonic::Status::unavailable(e.to_string())),
    };
    assert!(answer.is_err(), "a plaintext call was answered");
}
