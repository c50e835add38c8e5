# Alerts of a fuzzynav training run. Thresholds are starting points; tune `for:` to your run
# (a `paper`-preset update takes longer than a `cpu` one). Tested by alerts_test.yml
# (`promtool test rules alerts_test.yml`).
groups:
  - name: fuzzynav
    rules:
      - alert: FuzzynavLearnerDown
        expr: up{job="fuzzynav-learner"} == 0
        for: 1m
        labels:
          severity: critical
        annotations:
          summary: "The learner's metrics endpoint {{ $labels.instance }} is not answering."

      - alert: FuzzynavNoPolicyUpdate
        # Training stalled: no new policy in 10 minutes while the learner is up.
        expr: changes(fuzzynav_policy_version[10m]) == 0
        for: 1m
        labels:
          severity: critical
        annotations:
          summary: "No policy update for 10 minutes on {{ $labels.instance }}."
          description: "The learner is up but not training: no actor chunks arriving (see FuzzynavNoActors), or stuck."

      - alert: FuzzynavNoActors
        expr: sum without (transport) (fuzzynav_actors_connected) == 0
        for: 2m
        labels:
          severity: critical
        annotations:
          summary: "No actor has been heard from for 2 minutes."

      - alert: FuzzynavCrashRateHigh
        # Over the last 100 episodes of an env, once it has had 100.
        expr: |
          fuzzynav_crash_rate > 0.5
          and on (instance, job, env)
          sum by (instance, job, env) (fuzzynav_episodes_total) >= 100
        for: 30m
        labels:
          severity: warning
        annotations:
          summary: "Env {{ $labels.env }} crashes in {{ $value | humanizePercentage }} of its last 100 episodes, for 30 minutes."

      - alert: FuzzynavRolloutsRejected
        # Refusals other than staleness mean a broken or mismatched actor.
        expr: sum by (instance, job, reason) (rate(fuzzynav_rollouts_rejected_total{reason!="stale"}[5m])) > 0
        for: 5m
        labels:
          severity: warning
        annotations:
          summary: "The learner refuses rollout chunks ({{ $labels.reason }})."
