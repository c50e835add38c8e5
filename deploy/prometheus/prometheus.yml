# Prometheus for the compose cluster (deploy/docker-compose.yml): the learner and every
# scaled actor replica (Docker's DNS answers `actor` with one address per replica).
global:
  scrape_interval: 5s
  evaluation_interval: 15s

rule_files:
  - alerts.yml

scrape_configs:
  - job_name: fuzzynav-learner
    static_configs:
      - targets: ["learner:9464"]

  - job_name: fuzzynav-actor
    dns_sd_configs:
      - names: ["actor"]
        type: A
        port: 9465
        refresh_interval: 15s
