# Scrapes every service of the compose cluster; actors are found by DNS, so scaled-up
# actors are picked up without a change here.
global:
  scrape_interval: 5s
scrape_configs:
  - job_name: learner
    static_configs: [{targets: ["learner:9100"]}]
  - job_name: curriculum
    static_configs: [{targets: ["curriculum:9101"]}]
  - job_name: actor
    dns_sd_configs:
      - names: ["actor"]
        type: A
        port: 9102
