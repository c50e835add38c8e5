# fuzzynav's runtime image from binaries built outside Docker: what deploy/images makes on
# machines without a registry (CI), on a Debian base it imports. The runtime stage of
# deploy/Dockerfile, the same user, paths and entrypoint; the context holds bin/learner,
# bin/actor, configs/ and run.toml.
ARG BASE=debian:bookworm-slim
FROM ${BASE}
RUN useradd --uid 10001 --user-group --create-home --home-dir /home/fuzzynav fuzzynav \
 && install -d -o fuzzynav -g fuzzynav /data
COPY bin/learner bin/actor /usr/local/bin/
COPY configs /usr/share/fuzzynav/configs
COPY run.toml /etc/fuzzynav/run.toml
USER 10001:10001
WORKDIR /data
# 50051: gRPC (Learner for actors, Policy for queries, health, reflection); 9464: metrics.
EXPOSE 50051 9464
ENTRYPOINT ["learner"]
CMD ["train", "--config", "/etc/fuzzynav/run.toml", "--grpc", "0.0.0.0:50051", "--metrics", "0.0.0.0:9464", "--run-dir", "/data/run", "--quiet"]
