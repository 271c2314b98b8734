# Scrapes the server and every worker replica of deploy/compose-scale-out.yaml: compose's DNS
# answers the service name `worker` with the address of each replica.
scrape_configs:
  - job_name: bridge-ope
    scrape_interval: 15s
    static_configs:
      - targets: ["bridge-ope:9464"]
  - job_name: bridge-ope-worker
    scrape_interval: 15s
    dns_sd_configs:
      - names: ["worker"]
        type: A
        port: 9464
