//! # fuzzynav-tests — the whole system, as users run it
//!
//! Each test file here starts real processes (the `learner` command line, linked into this
//! package as `fuzzynav-learner`, and the actors it supervises), talks to them over real
//! sockets and real shared memory, or checks the deploy files with the real tools:
//!
//! | test | what |
//! | --- | --- |
//! | `cli` | every `learner` command as a user types it, sweeps with restarts and resumes, a routable address without a token refused, SIGKILL during checkpoint saves, a full disk (tmpfs), a validating run's selected policy, a soak with churning actors |
//! | `cluster` | shared-memory and gRPC actor processes training one policy, an actor killed and replaced, a learner restarted under its actors, `/metrics`, hostile raw-HTTP/2 clients, forged log-probabilities refused, which endpoints the token guards, mutual TLS, a partitioned actor (network namespace) |
//! | `grpc` | the `Learner` service over a socket: registration, policies, every reject reason, one actor per upload stream, a chunk queued for a dead learner kept from its successor |
//! | `policy_service` | `learner serve` answering `Act`/`ActBatch`, health and reflection, TLS with a token |
//! | `deploy` | Prometheus, its rules, the dashboards' queries, compose and Kubernetes files |
//! | `compose` | the compose cluster on the Docker Engine with images made from Debian's packages: Prometheus scraping every replica, scaling, an actor killed, crashed and partitioned, the learner killed and resumed, a wrong token, `down -v` leaving nothing |
//! | `shared_build` | `cargo run -p learner` and the test build share one build of burn |
//!
//! Library-level tests stay beside their code (unit tests) and in each crate's own `tests/`.
