# Alerts for a fleet of tiltcam cells (loaded by deploy/prometheus/tiltcam.yml).
#
#   promtool check rules deploy/prometheus/tiltcam-alerts.yml
groups:
  - name: tiltcam
    rules:
      - alert: TiltcamDown
        expr: up{job="tiltcam"} == 0
        for: 30s
        annotations:
          summary: "{{ $labels.cell }}: /metrics does not answer (appliance or network down)"
      - alert: TiltcamAlarm
        expr: tiltcam_alarm_code > 0
        for: 5s
        annotations:
          summary: "{{ $labels.cell }}: alarm {{ $value }} (see the cell's page for what to do)"
      - alert: TiltcamPlcLinkDown
        expr: tiltcam_plc_link_up == 0
        for: 10s
        annotations:
          summary: "{{ $labels.cell }}: the link to the PLC is down"
      - alert: TiltcamInvalidMeasurements
        expr: sum by (cell) (rate(tiltcam_measurements_invalid_total[1m])) > 0.1 * sum by (cell) (rate(tiltcam_frames_captured_total[1m]))
        for: 1m
        annotations:
          summary: "{{ $labels.cell }}: over 10 % of the frames are refused"
      - alert: TiltcamLatencyP99
        expr: histogram_quantile(0.99, sum by (cell, le) (rate(tiltcam_end_to_end_latency_seconds_bucket[1m]))) > 0.010
        for: 1m
        annotations:
          summary: "{{ $labels.cell }}: capture → PLC p99 above 10 ms"
