# Scrapes the service's metrics endpoint (OPE_METRICS_ADDR) in deploy/compose.yaml.
scrape_configs:
  - job_name: bridge-ope
    scrape_interval: 15s
    static_configs:
      - targets: ["bridge-ope:9464"]
