# A training cluster on one host: the learner (with one local actor over shared memory inside
# its container), remote actors over gRPC that scale (`--scale actor=4`), Prometheus with the
# alert rules and Grafana with the dashboard provisioned.
#
#   docker compose -f deploy/docker-compose.yml up --build --scale actor=4
#   open http://127.0.0.1:3000   (dashboard "fuzzynav training"; anonymous viewer access)
#
# Actors in their own containers talk gRPC, not shared memory: a container stands for a host
# here (the same files run actors on other machines), and iceoryx2 across containers would
# need one IPC namespace, a shared /tmp/iceoryx2 and one UID — coupling that undoes what
# separate containers are for. gRPC on a bridge network carries far more
# than actors produce (docs/transports.md: ≈ 1 800 chunks/s against ≈ 2.5 per actor).
# Shared memory is used where it pays, between the learner and its local actor in one container.
#
# Images: `fuzzynav:latest` is built from deploy/Dockerfile (`--build`); Prometheus and
# Grafana are the public images. FUZZYNAV_IMAGE, PROMETHEUS_IMAGE and GRAFANA_IMAGE name
# others: on machines without a registry, deploy/images makes the first two from Debian's
# packages (docs/operations.md).
#
# Every port is published on loopback only, on the ports below unless FUZZYNAV_GRPC_PORT,
# FUZZYNAV_METRICS_PORT, PROMETHEUS_PORT or GRAFANA_PORT say otherwise. FUZZYNAV_TOKEN must
# be set (in the environment or an .env file): the learner listens on 0.0.0.0 inside its
# network and refuses to do so without a token, and there is no well-known default.
#
# Restarts: a container whose process dies (a crash, the OOM killer) is restarted, and the
# learner continues from its checkpoint volume. `docker kill` and `docker stop` are a user's
# stop, which Docker's restart policy respects; `docker compose up -d` starts it again.

x-image: &image
  image: ${FUZZYNAV_IMAGE:-fuzzynav:latest}
  build:
    context: ..
    dockerfile: deploy/Dockerfile

services:
  learner:
    <<: *image
    init: true
    restart: unless-stopped
    # A restarted container continues its run from the checkpoint in the volume.
    entrypoint: ["/bin/sh", "-c"]
    command:
      - >-
        if [ -f /data/run/checkpoint/learner.json ] || [ -f /data/run/checkpoint.old/learner.json ];
        then exec learner train --resume /data/run --grpc 0.0.0.0:50051 --metrics 0.0.0.0:9464 --quiet;
        else exec learner train --config /etc/fuzzynav/run.toml --run-dir /data/run --grpc 0.0.0.0:50051 --metrics 0.0.0.0:9464 --quiet;
        fi
    environment:
      FUZZYNAV_TOKEN: ${FUZZYNAV_TOKEN:?set FUZZYNAV_TOKEN to a secret of your own, e.g. from openssl rand -hex 16}
      RUST_LOG: info
    # iceoryx2 keeps rollouts and policies in /dev/shm; Docker's default is 64 MB.
    shm_size: 1gb
    volumes:
      - runs:/data
    ports:
      - "127.0.0.1:${FUZZYNAV_GRPC_PORT:-50051}:50051"   # gRPC: actors, policy queries, health, reflection
      - "127.0.0.1:${FUZZYNAV_METRICS_PORT:-9464}:9464"    # Prometheus metrics
    stop_grace_period: 30s        # SIGTERM: checkpoint, stop the local actor

  actor:
    <<: *image
    init: true
    restart: unless-stopped
    entrypoint: ["actor"]
    # Replicas share this command; each mixes its seed with the id the learner assigns.
    command:
      - --learner
      - http://learner:50051
      - --transport
      - grpc
      - --env
      - "4"
      - --envs
      - "16"
      - --horizon
      - "64"
      - --seed
      - "11"
      - --metrics
      - 0.0.0.0:9465
    environment:
      FUZZYNAV_TOKEN: ${FUZZYNAV_TOKEN:?set FUZZYNAV_TOKEN to a secret of your own, e.g. from openssl rand -hex 16}
      RUST_LOG: info
    depends_on:
      - learner

  prometheus:
    image: ${PROMETHEUS_IMAGE:-prom/prometheus:v2.53.2}
    restart: unless-stopped
    command:
      - --config.file=/etc/prometheus/prometheus.yml
      - --storage.tsdb.path=/prometheus
      - --storage.tsdb.retention.time=30d
    volumes:
      - ./prometheus:/etc/prometheus:ro
      - prometheus:/prometheus
    ports:
      - "127.0.0.1:${PROMETHEUS_PORT:-9090}:9090"
    depends_on:
      - learner

  grafana:
    image: ${GRAFANA_IMAGE:-grafana/grafana-oss:11.2.2}
    restart: unless-stopped
    environment:
      GF_AUTH_ANONYMOUS_ENABLED: "true"
      GF_AUTH_ANONYMOUS_ORG_ROLE: Viewer
      GF_SECURITY_ADMIN_PASSWORD: ${GRAFANA_ADMIN_PASSWORD:-admin}
      GF_DASHBOARDS_DEFAULT_HOME_DASHBOARD_PATH: /etc/grafana/dashboards/fuzzynav.json
    volumes:
      - ./grafana/provisioning:/etc/grafana/provisioning:ro
      - ./grafana/dashboards:/etc/grafana/dashboards:ro
      - grafana:/var/lib/grafana
    ports:
      - "127.0.0.1:${GRAFANA_PORT:-3000}:3000"
    depends_on:
      - prometheus

volumes:
  runs:
  prometheus:
  grafana:
