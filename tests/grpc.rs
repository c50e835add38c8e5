//! The gRPC `Learner` service over a real socket: register, subscribe to policies, upload
//! rollouts, and every bad chunk refused with the right reason and counted; a call without
//! the token is refused with UNAUTHENTICATED; a heartbeat from another learner's session is
//! refused with NOT_FOUND, a chunk of another learner process's policy as `another_learner`;
//! the actor's transport keeps a chunk queued for a learner that died from the learner that
//! took its address; surplus and silent connections are closed.

use std::sync::Arc;

use learner::TrainConfig;
use learner::grpc::{LearnerService, POLICY_PIECE_BYTES, token_interceptor};
use learner::hub::{Hub, HubConfig, RejectReason};
use proto::pb::learner_client::LearnerClient;
use proto::{FORMAT_VERSION, PolicyUpdate, RolloutChunk, pb};
use tokio_stream::StreamExt;
use tonic::transport::Channel;

const TOKEN: &str = "s3cret";

/// The Learner service for `hub` on `listener`, behind the token, until dropped.
async fn learner_service(hub: Arc<Hub>, listener: tokio::net::TcpListener) {
    let svc = LearnerService::new(hub).into_server();
    learner::grpc::server()
        .add_service(tonic::service::interceptor::InterceptedService::new(
            svc,
            token_interceptor(Some(TOKEN.into())),
        ))
        .serve_with_incoming(learner::grpc::incoming(listener))
        .await
        .unwrap();
}

async fn serve(hub: Arc<Hub>) -> String {
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let addr = listener.local_addr().unwrap();
    tokio::spawn(learner_service(hub, listener));
    format!("http://{addr}")
}

/// A gRPC actor's registration for the Env-4 run of [`env4_hub`], 2 × 2 per chunk.
fn register(name: &str) -> pb::RegisterRequest {
    pb::RegisterRequest {
        format_version: FORMAT_VERSION,
        name: name.into(),
        env: Some(pb::EnvConfig {
            env: 4,
            num_envs: 2,
            horizon: 2,
            seed: 1,
        }),
        previous_actor_id: None,
        transport: "grpc".into(),
    }
}

fn authed<T>(msg: T) -> tonic::Request<T> {
    let mut req = tonic::Request::new(msg);
    req.metadata_mut()
        .insert("authorization", format!("Bearer {TOKEN}").parse().unwrap());
    req
}

/// The hub of an Env-4 run that drops chunks more than one version behind; remote ids from 4.
fn env4_hub() -> (Arc<Hub>, tokio::sync::mpsc::Receiver<RolloutChunk>) {
    let cfg = TrainConfig {
        env: 4,
        max_policy_lag: 1,
        ..TrainConfig::default()
    };
    Hub::with_queue(HubConfig::for_run(&cfg, 4).unwrap(), 8)
}

/// ΔEx, ΔEy, ΔE (m), Θ1, Θ2 (rad), Vx (m/s), Wz (rad/s), the four sectors (m).
const STATE: [f32; 11] = [1.0, -0.5, 1.118, -0.46, 0.3, 0.1, 0.05, 0.5, 0.5, 0.4, 0.5];

/// A valid chunk of `actor_id`, collected with policy `policy_version` of the learner
/// process whose `RegisterResponse.learner_session` is `session`; each one the next of the
/// test's sequence, as an actor numbers its chunks.
fn chunk(actor_id: u32, policy_version: u64, session: u64) -> pb::RolloutChunk {
    static NEXT: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);
    let (n, h, d) = (2usize, 2usize, 11usize);
    pb::RolloutChunk::from(RolloutChunk {
        format_version: FORMAT_VERSION,
        actor_id,
        sequence: NEXT.fetch_add(1, std::sync::atomic::Ordering::Relaxed),
        policy_version,
        learner_session: session,
        num_envs: n as u32,
        horizon: h as u32,
        obs_dim: d as u32,
        action_dim: 2,
        observations: STATE.repeat(n * h),
        actions: vec![0.1; n * h * 2],
        log_probs: vec![-1.0; n * h],
        rewards: vec![0.25; n * h],
        terminated: vec![0; n * h],
        truncated: vec![0; n * h],
        truncation_index: vec![],
        truncation_observations: vec![],
        last_observations: STATE.repeat(n),
        episodes: vec![],
    })
}

async fn upload(
    client: &mut LearnerClient<Channel>,
    chunks: Vec<pb::RolloutChunk>,
) -> Vec<pb::ChunkAck> {
    let n = chunks.len();
    let acks = client
        .upload_rollouts(authed(tokio_stream::iter(chunks)))
        .await
        .unwrap()
        .into_inner();
    let acks: Vec<_> = acks.take(n).collect::<Result<_, _>>().await.unwrap();
    assert_eq!(acks.len(), n);
    acks
}

#[tokio::test]
async fn the_learner_service_registers_streams_policies_and_validates_chunks() {
    let (hub, mut trainer_end) = env4_hub();
    hub.publish(PolicyUpdate {
        version: 3,
        blob: Arc::new(vec![7u8; POLICY_PIECE_BYTES + 10]),
    });
    let addr = serve(hub.clone()).await;
    let mut client = LearnerClient::connect(addr.clone()).await.unwrap();

    // Without the token: refused.
    let err = client
        .heartbeat(pb::HeartbeatRequest::default())
        .await
        .unwrap_err();
    assert_eq!(err.code(), tonic::Code::Unauthenticated);
    let mut wrong = tonic::Request::new(pb::HeartbeatRequest::default());
    wrong
        .metadata_mut()
        .insert("authorization", "Bearer nope".parse().unwrap());
    assert_eq!(
        client.heartbeat(wrong).await.unwrap_err().code(),
        tonic::Code::Unauthenticated
    );

    // Register: ids after the local actors, the run config and the policy version.
    let env = register("test").env;
    let reg = client
        .register(authed(register("test")))
        .await
        .unwrap()
        .into_inner();
    assert_eq!(reg.actor_id, 4);
    assert_eq!(reg.policy_version, 3);
    let s = reg.learner_session;
    let run: TrainConfig = toml::from_str(&reg.run_config_toml).unwrap();
    assert_eq!((run.env, run.max_policy_lag), (4, 1));
    let bad = client
        .register(authed(pb::RegisterRequest {
            format_version: FORMAT_VERSION + 1,
            env,
            ..Default::default()
        }))
        .await
        .unwrap_err();
    assert_eq!(bad.code(), tonic::Code::FailedPrecondition);

    // The newest policy at once, in pieces under the limit; then the next one.
    let mut policies = client
        .subscribe_policy(authed(pb::SubscribePolicyRequest {
            actor_id: 4,
            have_version: 0,
        }))
        .await
        .unwrap()
        .into_inner();
    let first: Vec<pb::PolicyChunk> = (&mut policies)
        .take(2)
        .collect::<Result<_, _>>()
        .await
        .unwrap();
    assert_eq!(
        first.iter().map(|p| p.data.len()).sum::<usize>(),
        POLICY_PIECE_BYTES + 10
    );
    assert!(first.iter().all(|p| p.version == 3 && p.count == 2));
    hub.publish(PolicyUpdate {
        version: 4,
        blob: Arc::new(vec![1, 2, 3]),
    });
    let next = policies.next().await.unwrap().unwrap();
    assert_eq!((next.version, next.data), (4, vec![1, 2, 3]));

    // Chunks: one good, then one of each kind of bad.
    let mut nan = chunk(4, 4, s);
    nan.rewards[1] = f32::NAN;
    let mut version = chunk(4, 4, s);
    version.format_version = 99;
    let mut shape = chunk(4, 4, s);
    shape.observations.pop();
    let mut implausible = chunk(4, 4, s);
    implausible.observations[5] = 7.0;
    let mut no_outcome = chunk(4, 4, s);
    no_outcome.episodes.push(pb::EpisodeReport {
        env: 4,
        ..Default::default()
    });
    let acks = upload(
        &mut client,
        vec![
            chunk(4, 4, s),
            nan,
            version,
            shape,
            chunk(4, 2, s),
            chunk(4, 7, s),
            no_outcome,
            implausible,
            chunk(4, 4, s ^ 1),
        ],
    )
    .await;
    let reasons: Vec<&str> = acks.iter().map(|a| a.reject_reason.as_str()).collect();
    assert_eq!(
        reasons,
        [
            "",
            "non_finite",
            "version",
            "shape",
            "stale",
            "future_version",
            "episodes",
            "implausible",
            "another_learner"
        ]
    );
    assert!(acks[0].accepted && acks[1..].iter().all(|a| !a.accepted));
    // An unregistered actor's chunk is refused; a stream speaks for one actor only: a chunk
    // for another ends it.
    let mut stream = client
        .upload_rollouts(authed(tokio_stream::iter([chunk(9, 4, s), chunk(4, 4, s)])))
        .await
        .unwrap()
        .into_inner();
    let ack = stream.next().await.unwrap().unwrap();
    assert_eq!(ack.reject_reason, "unknown_actor");
    let err = stream.next().await.unwrap().unwrap_err();
    assert_eq!(err.code(), tonic::Code::PermissionDenied, "{err}");
    let got = trainer_end.recv().await.unwrap();
    assert_eq!((got.actor_id, got.policy_version), (4, 4));
    assert!(
        trainer_end.try_recv().is_err(),
        "only the good chunk is queued"
    );
    let rejected = hub.rejected();
    assert_eq!(rejected.values().sum::<u64>(), 9);
    assert_eq!(rejected[&RejectReason::Stale], 1);
    assert_eq!(rejected[&RejectReason::AnotherLearner], 1);

    // An oversized message is refused by the server, not buffered.
    let mut huge = chunk(4, 4, s);
    huge.observations = vec![0.0; (learner::grpc::MAX_MESSAGE_BYTES / 4) + 1];
    let status = client
        .upload_rollouts(authed(tokio_stream::iter(vec![huge])))
        .await;
    let err = match status {
        Err(e) => e,
        Ok(resp) => resp
            .into_inner()
            .next()
            .await
            .expect("an answer")
            .expect_err("oversized must fail"),
    };
    assert_eq!(err.code(), tonic::Code::OutOfRange, "{err}");
    assert_eq!(hub.accepted(), 1);

    // Heartbeat reports the newest version.
    let beat = pb::HeartbeatRequest {
        actor_id: 4,
        policy_version: 4,
        env_steps_per_second: 1.0,
        learner_session: reg.learner_session,
    };
    let hb = client.heartbeat(authed(beat)).await.unwrap().into_inner();
    assert_eq!(hb.policy_version, 4);

    // A learner restarted on the same address hands the old id to someone else: the old
    // holder's heartbeat (whose channel reconnects by itself) names the old learner's
    // session, so it is refused rather than taken as the new holder's.
    let (restarted, _trainer_end) = env4_hub();
    assert_ne!(restarted.session(), hub.session());
    let mut other = LearnerClient::connect(serve(restarted).await)
        .await
        .unwrap();
    let newcomer = other
        .register(authed(register("newcomer")))
        .await
        .unwrap()
        .into_inner();
    assert_eq!(newcomer.actor_id, beat.actor_id);
    let err = other.heartbeat(authed(beat)).await.unwrap_err();
    assert_eq!(err.code(), tonic::Code::NotFound, "{err}");
    assert!(err.message().contains("another learner"), "{err}");
    let ok = pb::HeartbeatRequest {
        learner_session: newcomer.learner_session,
        ..beat
    };
    assert!(other.heartbeat(authed(ok)).await.is_ok());
}

/// The Learner service for `hub` on `addr` (port 0: any), on a runtime of its own: dropping
/// the runtime ends the learner process's every connection, as its death would. Tokio's
/// listener reuses the address, so a successor binds it at once.
fn learner_process(
    hub: Arc<Hub>,
    addr: std::net::SocketAddr,
) -> (tokio::runtime::Runtime, std::net::SocketAddr) {
    let rt = tokio::runtime::Runtime::new().unwrap();
    let listener = rt.block_on(tokio::net::TcpListener::bind(addr)).unwrap();
    let addr = listener.local_addr().unwrap();
    rt.spawn(learner_service(hub, listener));
    (rt, addr)
}

fn wait_until(what: &str, mut done: impl FnMut() -> bool) {
    let start = std::time::Instant::now();
    while !done() {
        assert!(
            start.elapsed().as_secs() < 20,
            "timed out waiting for {what}"
        );
        std::thread::sleep(std::time::Duration::from_millis(20));
    }
}

/// A learner restarted on the same address (resumed, say) counts its versions again: a
/// chunk an actor queued for the old learner process must not reach the new one, where its
/// version would name another policy. The real actor transport against two real learner
/// services, one after the other on one port.
#[test]
fn a_chunk_queued_for_a_learner_that_is_gone_does_not_reach_its_successor() {
    use actor::{GrpcTransport, RemoteConfig, Transport};
    let policy = |byte| PolicyUpdate {
        version: 3,
        blob: Arc::new(vec![byte; 64]),
    };
    let (first, _first_chunks) = env4_hub();
    first.publish(policy(1));
    let (first_process, addr) = learner_process(first.clone(), "127.0.0.1:0".parse().unwrap());

    let mut cfg = RemoteConfig::new(format!("http://{addr}"), register("a").env.unwrap());
    cfg.token = Some(TOKEN.into());
    cfg.initial_backoff = std::time::Duration::from_millis(50);
    let stopped = Arc::new(std::sync::atomic::AtomicBool::new(false));
    let mut transport = GrpcTransport::connect(cfg, stopped.clone()).unwrap();
    assert_eq!(transport.wait_policy(None).unwrap(), policy(1));

    // The first learner dies; a second one, with its own version 3, takes the address.
    first_process.shutdown_background();
    let (second, mut second_chunks) = env4_hub();
    second.publish(policy(2));
    let _second_process = learner_process(second.clone(), addr);

    // A chunk of the first learner's version 3, sent while or after the session moves over.
    // The transport names the learner session itself, from the policy it collected with.
    let chunk = |id| RolloutChunk::try_from(chunk(id, 3, 0)).unwrap();
    transport.send(chunk(0)).unwrap();
    wait_until("the actor registered with the second learner", || {
        transport
            .remote()
            .current()
            .is_some_and(|r| r.learner_session == second.session())
    });
    std::thread::sleep(std::time::Duration::from_millis(500));
    assert!(
        second_chunks.try_recv().is_err(),
        "the second learner took a chunk of the first one's policy"
    );

    // With the second learner's policy, the same actor's chunks arrive.
    assert_eq!(transport.wait_policy(Some(3)).unwrap(), policy(2));
    transport.send(chunk(0)).unwrap();
    wait_until("the chunk of the second learner's policy", || {
        second_chunks.try_recv().is_ok()
    });
    stopped.store(true, std::sync::atomic::Ordering::Relaxed);
}

/// Connections are bounded below the calls: beyond the server's maximum a new connection is
/// closed at once, a connection that never speaks is closed after the greeting deadline
/// (which frees its slot), and a client that spoke in time keeps its connection past it.
/// Small limits here (4 connections, 1 s) stand in for the defaults (1 024, 10 s).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn silent_and_surplus_connections_are_closed_and_a_speaking_client_keeps_its_own() {
    use std::time::{Duration, Instant};
    use tokio::io::AsyncReadExt;
    let limits = learner::connections::Limits {
        max_connections: 4,
        greeting_deadline: Duration::from_secs(1),
    };
    let (hub, _chunks) = env4_hub();
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let addr = listener.local_addr().unwrap();
    tokio::spawn(
        learner::grpc::server()
            .add_service(tonic::service::interceptor::InterceptedService::new(
                LearnerService::new(hub).into_server(),
                token_interceptor(Some(TOKEN.into())),
            ))
            .serve_with_incoming(learner::connections::accept(listener, limits)),
    );
    // A client that speaks at once: tonic's channel sends the preface when it connects.
    let channel = Channel::from_shared(format!("http://{addr}"))
        .unwrap()
        .connect()
        .await
        .unwrap();
    let mut speaking = LearnerClient::new(channel);
    speaking.register(authed(register("first"))).await.unwrap();
    // Three silent connections fill the server; a fifth is closed as soon as it is accepted.
    let mut silent = Vec::new();
    for _ in 0..3 {
        silent.push(tokio::net::TcpStream::connect(addr).await.unwrap());
    }
    // What the server sends (its HTTP/2 SETTINGS) is read and dropped until it closes.
    async fn closed_within(s: &mut tokio::net::TcpStream, limit: Duration) -> bool {
        let mut buf = [0; 256];
        let until_closed = async {
            while let Ok(n) = s.read(&mut buf).await {
                if n == 0 {
                    break;
                }
            }
        };
        tokio::time::timeout(limit, until_closed).await.is_ok()
    }
    let mut surplus = tokio::net::TcpStream::connect(addr).await.unwrap();
    assert!(
        closed_within(&mut surplus, Duration::from_millis(500)).await,
        "the connection beyond the maximum was not closed"
    );
    // The silent ones are closed once the deadline has passed, and not before.
    let start = Instant::now();
    for s in &mut silent {
        assert!(
            closed_within(s, Duration::from_secs(5)).await,
            "a silent connection stayed open"
        );
    }
    let waited = start.elapsed();
    assert!(
        waited > Duration::from_millis(500),
        "closed after {waited:?}"
    );
    // Their slots are free again, and the speaking client's connection outlived the deadline.
    speaking.register(authed(register("second"))).await.unwrap();
    let fresh = Channel::from_shared(format!("http://{addr}"))
        .unwrap()
        .connect()
        .await
        .unwrap();
    LearnerClient::new(fresh)
        .register(authed(register("third")))
        .await
        .unwrap();
}

/// A synchronous run's server decodes no message larger than its chunks need (1 MiB for the
/// default 16 × 64): a 2 MiB upload fails with `OUT_OF_RANGE` before the hub sees it, while a
/// chunk of the run's size is decoded (and refused here only because nobody registered).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_synchronous_run_decodes_no_message_larger_than_its_chunks() {
    let (hub, _chunks) =
        Hub::with_queue(HubConfig::for_run(&TrainConfig::default(), 4).unwrap(), 4);
    assert_eq!(hub.config().max_message_bytes(), 1 << 20);
    let mut client = LearnerClient::connect(serve(hub.clone()).await)
        .await
        .unwrap();
    let mut fits = learner::bench_transport::synthetic_chunk(16, 64);
    (fits.actor_id, fits.learner_session) = (4, hub.session());
    let mut acks = client
        .upload_rollouts(authed(tokio_stream::iter([pb::RolloutChunk::from(fits)])))
        .await
        .unwrap()
        .into_inner();
    assert_eq!(
        acks.next().await.unwrap().unwrap().reject_reason,
        "unknown_actor"
    );
    let mut huge = learner::bench_transport::synthetic_chunk(16, 64);
    huge.observations = vec![0.0; (2 << 20) / 4];
    let answer = client
        .upload_rollouts(authed(tokio_stream::iter([pb::RolloutChunk::from(huge)])))
        .await;
    let err = match answer {
        Err(e) => e,
        Ok(resp) => resp.into_inner().next().await.unwrap().unwrap_err(),
    };
    assert_eq!(err.code(), tonic::Code::OutOfRange, "{err}");
    assert_eq!(hub.rejected().values().sum::<u64>(), 1);
}

/// A TCP proxy between an actor and a learner that can drop what the actor sends (`hold`)
/// and break every connection it carries (`cut`): a partition, made on one host.
struct Proxy {
    addr: std::net::SocketAddr,
    hold: Arc<std::sync::atomic::AtomicBool>,
    /// Bytes dropped while holding.
    dropped: Arc<std::sync::atomic::AtomicUsize>,
    cuts: tokio::sync::watch::Sender<u64>,
    /// The cut generation each open connection started in, one entry per connection.
    open: Arc<std::sync::Mutex<Vec<u64>>>,
}

impl Proxy {
    fn start(rt: &tokio::runtime::Runtime, to: std::net::SocketAddr) -> Self {
        use tokio::io::{AsyncReadExt, AsyncWriteExt};
        let listener = rt
            .block_on(tokio::net::TcpListener::bind("127.0.0.1:0"))
            .unwrap();
        let addr = listener.local_addr().unwrap();
        let hold = Arc::new(std::sync::atomic::AtomicBool::new(false));
        let dropped = Arc::new(std::sync::atomic::AtomicUsize::new(0));
        let (cuts, _) = tokio::sync::watch::channel(0u64);
        let open = Arc::new(std::sync::Mutex::new(Vec::new()));
        let (held, lost, cut, live) = (hold.clone(), dropped.clone(), cuts.clone(), open.clone());
        rt.spawn(async move {
            while let Ok((actor, _)) = listener.accept().await {
                let Ok(learner) = tokio::net::TcpStream::connect(to).await else {
                    continue;
                };
                let mut cut = cut.subscribe();
                let generation = *cut.borrow_and_update();
                live.lock().unwrap().push(generation);
                let (held, lost, live) = (held.clone(), lost.clone(), live.clone());
                tokio::spawn(async move {
                    let (mut ar, mut aw) = actor.into_split();
                    let (mut lr, mut lw) = learner.into_split();
                    let up = async {
                        let mut buf = vec![0; 64 << 10];
                        while let Ok(n @ 1..) = ar.read(&mut buf).await {
                            if held.load(std::sync::atomic::Ordering::Relaxed) {
                                lost.fetch_add(n, std::sync::atomic::Ordering::Relaxed);
                            } else if lw.write_all(&buf[..n]).await.is_err() {
                                break;
                            }
                        }
                    };
                    let down = async {
                        let mut buf = vec![0; 64 << 10];
                        while let Ok(n @ 1..) = lr.read(&mut buf).await {
                            if aw.write_all(&buf[..n]).await.is_err() {
                                break;
                            }
                        }
                    };
                    // Both directions end, and both sockets close, at the first cut.
                    tokio::select! {
                        _ = up => {}
                        _ = down => {}
                        _ = cut.changed() => {}
                    }
                    drop((ar, aw, lr, lw));
                    let mut live = live.lock().unwrap();
                    let at = live.iter().position(|&g| g == generation).unwrap();
                    live.swap_remove(at);
                });
            }
        });
        Self {
            addr,
            hold,
            dropped,
            cuts,
            open,
        }
    }

    /// Breaks every connection open now, and returns once each is closed (so nothing sent
    /// after the cut crosses it); new ones are carried again.
    fn cut(&self) {
        let mut generation = 0;
        self.cuts.send_modify(|n| {
            *n += 1;
            generation = *n;
        });
        wait_until("the proxy's connections closed", || {
            self.open.lock().unwrap().iter().all(|&g| g >= generation)
        });
    }
}

/// A broken connection loses neither a chunk nor its count: a chunk whose ack was lost is
/// sent again and refused as `duplicate` (it had arrived), and a chunk lost on the way is
/// sent again and arrives. The real actor transport and learner service, a proxy between
/// them cutting the connection.
#[test]
fn chunks_a_broken_connection_lost_are_sent_again_and_taken_once() {
    use actor::{GrpcTransport, RemoteConfig, Transport};
    use std::time::Duration;
    let cfg = TrainConfig {
        env: 4,
        max_policy_lag: 1,
        ..TrainConfig::default()
    };
    // A trainer queue of one: the learner holds the second chunk, unacknowledged, until the
    // first is taken.
    let (hub, mut trainer_end) = Hub::with_queue(HubConfig::for_run(&cfg, 4).unwrap(), 1);
    hub.publish(PolicyUpdate {
        version: 3,
        blob: Arc::new(vec![7; 64]),
    });
    let (_learner, addr) = learner_process(hub.clone(), "127.0.0.1:0".parse().unwrap());
    let rt = tokio::runtime::Runtime::new().unwrap();
    let proxy = Proxy::start(&rt, addr);
    let mut remote =
        RemoteConfig::new(format!("http://{}", proxy.addr), register("a").env.unwrap());
    remote.token = Some(TOKEN.into());
    remote.initial_backoff = Duration::from_millis(50);
    let stopped = Arc::new(std::sync::atomic::AtomicBool::new(false));
    let mut transport = GrpcTransport::connect(remote, stopped.clone()).unwrap();
    transport.wait_policy(None).unwrap();
    let chunk = || RolloutChunk::try_from(chunk(0, 3, 0)).unwrap();
    let sequence_of = |c: RolloutChunk| c.sequence;

    // The ack lost: the second chunk waits in the learner for the queue when the link breaks.
    let (first, second) = (chunk(), chunk());
    let (first_seq, second_seq) = (first.sequence, second.sequence);
    transport.send(first).unwrap();
    transport.send(second).unwrap();
    wait_until("the first chunk queued", || hub.accepted() == 1);
    wait_until("the second chunk in the learner's hands", || {
        hub.actors()
            .values()
            .any(|a| a.last_sequence == Some(second_seq))
    });
    proxy.cut();
    assert_eq!(sequence_of(trainer_end.blocking_recv().unwrap()), first_seq);
    assert_eq!(
        sequence_of(trainer_end.blocking_recv().unwrap()),
        second_seq
    );
    // Refused each time it comes again (a reconnect can race another and send it twice).
    wait_until("the resent second chunk refused", || {
        hub.rejected().contains_key(&RejectReason::Duplicate)
    });
    assert_eq!(hub.accepted(), 2);

    // The chunk lost: what the actor sends never reaches the learner until the link breaks.
    proxy.hold.store(true, std::sync::atomic::Ordering::Relaxed);
    // Large enough (≈ 20 kB) to tell from heartbeats among the dropped bytes.
    let mut third = learner::bench_transport::synthetic_chunk(4, 64);
    (third.sequence, third.policy_version) = (second_seq + 1, 3);
    let third_seq = third.sequence;
    transport.send(third).unwrap();
    wait_until("the third chunk dropped on the way", || {
        proxy.dropped.load(std::sync::atomic::Ordering::Relaxed) > 16 << 10
    });
    assert!(trainer_end.try_recv().is_err());
    proxy
        .hold
        .store(false, std::sync::atomic::Ordering::Relaxed);
    proxy.cut();
    let resent = rt.block_on(async {
        tokio::time::timeout(Duration::from_secs(20), trainer_end.recv()).await
    });
    assert_eq!(resent.unwrap().map(sequence_of), Some(third_seq));
    // Counted once it is queued: just after the trainer's end could take it.
    wait_until("the resent third chunk counted", || hub.accepted() == 3);
    assert_eq!(
        hub.rejected().keys().collect::<Vec<_>>(),
        [&RejectReason::Duplicate]
    );
    stopped.store(true, std::sync::atomic::Ordering::Relaxed);
}
