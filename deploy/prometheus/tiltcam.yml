# Prometheus scrape config for a fleet of tiltcam cells. Each appliance serves
# /metrics (OpenMetrics) where `[web] listen` says (e.g. "0.0.0.0:8080").
# Add one target per cell; the `cell` label names it on the dashboard
# (deploy/grafana/tiltcam-fleet.json).
#
#   promtool check config deploy/prometheus/tiltcam.yml
global:
  scrape_interval: 5s
  evaluation_interval: 5s

scrape_configs:
  - job_name: tiltcam
    scrape_interval: 1s      # the tilt and the PLC link change within a second
    scrape_timeout: 1s
    metrics_path: /metrics
    static_configs:
      - targets: ["cell-01.plant.example:8080"]
        labels:
          cell: "cell-01"
      - targets: ["cell-02.plant.example:8080"]
        labels:
          cell: "cell-02"

rule_files:
  - tiltcam-alerts.yml
