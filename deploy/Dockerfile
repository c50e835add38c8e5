# fuzzynav: the learner (train, serve, eval, …) and the actor in one slim image.
#   docker build -f deploy/Dockerfile -t fuzzynav .        (from the repository root)
# Build stage: the workspace in release mode. BuildKit cache mounts keep the registry and
# the target directory between builds, so a code change rebuilds our crates only.
FROM rust:1.95-slim-bookworm AS build
# iceoryx2's POSIX layer generates its bindings with bindgen, which needs libclang. Debian
# point releases drop old package versions, so pinning them would break the build (DL3008);
# the base image's tag pins the release.
# hadolint ignore=DL3008
RUN apt-get update \
 && apt-get install -y --no-install-recommends clang libclang-dev pkg-config \
 && rm -rf /var/lib/apt/lists/*
WORKDIR /src
COPY . .
RUN --mount=type=cache,target=/usr/local/cargo/registry \
    --mount=type=cache,target=/src/target \
    cargo build --release --locked --bin learner --bin actor \
 && install -D -m 0755 target/release/learner target/release/actor -t /out

# Runtime stage: the two binaries, the shipped configs and an unprivileged user.
FROM debian:bookworm-slim
RUN useradd --uid 10001 --user-group --create-home --home-dir /home/fuzzynav fuzzynav \
 && install -d -o fuzzynav -g fuzzynav /data
COPY --from=build /out/learner /out/actor /usr/local/bin/
COPY configs /usr/share/fuzzynav/configs
COPY deploy/run.toml /etc/fuzzynav/run.toml
USER 10001:10001
WORKDIR /data
# 50051: gRPC (Learner for actors, Policy for queries, health, reflection); 9464: metrics.
EXPOSE 50051 9464
ENTRYPOINT ["learner"]
CMD ["train", "--config", "/etc/fuzzynav/run.toml", "--grpc", "0.0.0.0:50051", "--metrics", "0.0.0.0:9464", "--run-dir", "/data/run", "--quiet"]
