# Local cluster: a Zenoh router, the learner, the curriculum service, actors, Prometheus and
# Grafana. `docker compose up --scale actor=4` runs four actors; actors on other machines
# join with `python -m services.actor --run cts-moe-compact --router tcp/<this host>:7447`.
name: cts-moe
x-service: &service
  build:
    context: ../..
    dockerfile: deploy/compose/Dockerfile
  environment:
    CTS_ROUTER: tcp/router:7447
    CTS_CONFIG: configs/compact_cpu.yaml
    CTS_RUN_DIR: /runs/cts-moe-compact
  volumes:
    - runs:/runs
services:
  router:
    <<: *service
    command: ["python", "-m", "services.router", "--listen", "tcp/0.0.0.0:7447"]
    ports: ["7447:7447"]
  learner:
    <<: *service
    command: ["python", "-m", "services.learner", "--metrics-port", "9100"]
    depends_on: [router]
  curriculum:
    <<: *service
    command: ["python", "-m", "services.curriculum", "--config", "configs/compact_cpu.yaml",
              "--metrics-port", "9101"]
    depends_on: [router]
  actor:
    <<: *service
    command: ["python", "-m", "services.actor", "--run", "cts-moe-compact",
              "--metrics-port", "9102"]
    depends_on: [learner, curriculum]
  prometheus:
    image: prom/prometheus:v2.53.0
    volumes:
      - ./prometheus/prometheus.yml:/etc/prometheus/prometheus.yml:ro
    ports: ["9090:9090"]
  grafana:
    image: grafana/grafana:11.1.0
    environment:
      GF_AUTH_ANONYMOUS_ENABLED: "true"
      GF_AUTH_ANONYMOUS_ORG_ROLE: Viewer
    volumes:
      - ./grafana/provisioning:/etc/grafana/provisioning:ro
      - ./grafana/dashboards:/var/lib/grafana/dashboards:ro
    ports: ["3000:3000"]
    depends_on: [prometheus]
volumes:
  runs:
