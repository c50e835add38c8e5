//! # fuzzynav-tests — the whole system, as users run it
//!
//! Each test file here starts real processes (the `learner` command line, linked into this
//! package as `fuzzynav-learner`, and the actors it supervises), talks to them over real
//! sockets and real shared memory, or checks the deploy files with the real tools:
//!
//! | test | what |
//! | --- | --- |
//! | `cli` | every `learner` command as a user types it, sweeps with restarts and resumes |
//! | `cluster` | shared-memory and gRPC actor processes training one policy, an actor killed and replaced, a learner restarted under its actors, `/metrics` |
//! | `grpc` | the `Learner` service over a socket: registration, policies, every reject reason |
//! | `policy_service` | `learner serve` answering `Act`/`ActBatch`, health and reflection |
//! | `deploy` | Prometheus, its rules, the dashboards' queries, compose and Kubernetes files |
//! | `shared_build` | `cargo run -p learner` and the test build share one build of burn |
//!
//! Library-level tests stay beside their code (unit tests) and in each crate's own `tests/`.
