# The run config (deploy/run.toml) and the token the learner and actors share. Put the token
# in a Secret of your own in production: `kubectl create secret generic fuzzynav-token
# --from-literal=token=$(openssl rand -hex 16)` (the Deployments read that Secret).
apiVersion: v1
kind: ConfigMap
metadata:
  name: fuzzynav-run
  labels:
    app.kubernetes.io/name: fuzzynav
data:
  run.toml: |
    env = 4
    episodes = 0
    steps = 50_000_000
    preset = "cpu"
    actors = 1
    transport = "shm"
    envs_per_actor = 16
    horizon = 64
    seed = 1
    max_policy_lag = 8
    checkpoint_every = 25
