# promtool test rules alerts_test.yml — each alert fires on a series that should trip it and
# stays quiet on one that should not.
rule_files:
  - alerts.yml

evaluation_interval: 15s

tests:
  - name: a learner that trains keeps every alert quiet
    interval: 15s
    input_series:
      - series: 'up{job="fuzzynav-learner", instance="learner:9464"}'
        values: "1x120"
      - series: 'fuzzynav_policy_version{job="fuzzynav-learner", instance="learner:9464"}'
        values: "0+1x120"
      - series: 'fuzzynav_actors_connected{job="fuzzynav-learner", instance="learner:9464", transport="grpc"}'
        values: "4x120"
      - series: 'fuzzynav_actors_connected{job="fuzzynav-learner", instance="learner:9464", transport="shm"}'
        values: "1x120"
      - series: 'fuzzynav_crash_rate{job="fuzzynav-learner", instance="learner:9464", env="4"}'
        values: "0.2x120"
      - series: 'fuzzynav_episodes_total{job="fuzzynav-learner", instance="learner:9464", env="4", outcome="crashed"}'
        values: "0+2x120"
      - series: 'fuzzynav_rollouts_rejected_total{job="fuzzynav-learner", instance="learner:9464", reason="stale"}'
        values: "0+5x120"
    alert_rule_test:
      - { eval_time: 30m, alertname: FuzzynavLearnerDown, exp_alerts: [] }
      - { eval_time: 30m, alertname: FuzzynavNoPolicyUpdate, exp_alerts: [] }
      - { eval_time: 30m, alertname: FuzzynavNoActors, exp_alerts: [] }
      - { eval_time: 30m, alertname: FuzzynavCrashRateHigh, exp_alerts: [] }
      - { eval_time: 30m, alertname: FuzzynavRolloutsRejected, exp_alerts: [] }

  - name: a stalled learner without actors
    interval: 1m
    input_series:
      - series: 'fuzzynav_policy_version{job="fuzzynav-learner", instance="learner:9464"}'
        values: "0+1x5 5x30"
      - series: 'fuzzynav_actors_connected{job="fuzzynav-learner", instance="learner:9464", transport="grpc"}'
        values: "1x5 0x30"
      - series: 'fuzzynav_actors_connected{job="fuzzynav-learner", instance="learner:9464", transport="shm"}'
        values: "0x35"
      - series: 'up{job="fuzzynav-learner", instance="learner:9464"}'
        values: "1x20 0x15"
    alert_rule_test:
      - eval_time: 10m
        alertname: FuzzynavNoPolicyUpdate
        exp_alerts: []
      - eval_time: 17m
        alertname: FuzzynavNoPolicyUpdate
        exp_alerts:
          - exp_labels: { severity: critical, job: fuzzynav-learner, instance: "learner:9464" }
            exp_annotations:
              summary: "No policy update for 10 minutes on learner:9464."
              description: "The learner is up but not training: no actor chunks arriving (see FuzzynavNoActors), or stuck."
      - eval_time: 9m
        alertname: FuzzynavNoActors
        exp_alerts:
          - exp_labels: { severity: critical, job: fuzzynav-learner, instance: "learner:9464" }
            exp_annotations:
              summary: "No actor has been heard from for 2 minutes."
      - eval_time: 20m
        alertname: FuzzynavLearnerDown
        exp_alerts: []
      - eval_time: 23m
        alertname: FuzzynavLearnerDown
        exp_alerts:
          - exp_labels: { severity: critical, job: fuzzynav-learner, instance: "learner:9464" }
            exp_annotations:
              summary: "The learner's metrics endpoint learner:9464 is not answering."

  - name: a run that keeps crashing, and a broken actor
    interval: 1m
    input_series:
      - series: 'fuzzynav_crash_rate{job="fuzzynav-learner", instance="learner:9464", env="2"}'
        values: "0.8x60"
      - series: 'fuzzynav_episodes_total{job="fuzzynav-learner", instance="learner:9464", env="2", outcome="crashed"}'
        values: "100+5x60"
      - series: 'fuzzynav_crash_rate{job="fuzzynav-learner", instance="learner:9464", env="3"}'
        values: "0.9x60"
      - series: 'fuzzynav_episodes_total{job="fuzzynav-learner", instance="learner:9464", env="3", outcome="crashed"}'
        values: "10x60"
      - series: 'fuzzynav_rollouts_rejected_total{job="fuzzynav-learner", instance="learner:9464", reason="shape"}'
        values: "0+3x60"
    alert_rule_test:
      - eval_time: 20m
        alertname: FuzzynavCrashRateHigh
        exp_alerts: []
      - eval_time: 40m
        alertname: FuzzynavCrashRateHigh
        exp_alerts:
          - exp_labels: { severity: warning, job: fuzzynav-learner, instance: "learner:9464", env: "2" }
            exp_annotations:
              summary: "Env 2 crashes in 80% of its last 100 episodes, for 30 minutes."
      - eval_time: 15m
        alertname: FuzzynavRolloutsRejected
        exp_alerts:
          - exp_labels: { severity: warning, job: fuzzynav-learner, instance: "learner:9464", reason: shape }
            exp_annotations:
              summary: "The learner refuses rollout chunks (shape)."
