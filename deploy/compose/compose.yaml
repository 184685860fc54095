# Local cluster: a Zenoh router, the learner, the curriculum service, actors, Prometheus and
# Grafana. First make the cluster's credentials (mutual TLS; `--host` is the name or address
# remote actors use to reach this machine):
#   python -m common.credentials runs/credentials --host <this host>
# then `GRAFANA_ADMIN_PASSWORD=... docker compose up --scale actor=4` runs four actors.
# Every service reads the run's config from CTS_CONFIG (the run name, and so the keys and
# the run folder runs/<name> in the `runs` volume, come from it). Only the router's port
# (TLS) is published beyond this machine; Prometheus and Grafana listen on 127.0.0.1.
# Actors on other machines join with the actor bundle:
#   python -m services.actor --run <name> --router tls/<this host>:7447 \
#     --credentials runs/credentials/actor-bundle
name: cts-moe
# One image for every project service. The router's `build` makes it; the others use it
# and never pull it (`pull_policy: never`; `up` builds before it creates any container),
# so a build runs once.
x-service: &service
  image: ${CTS_IMAGE:-cts-moe:latest}
  restart: unless-stopped
  environment:
    CTS_ROUTER: tls/router:7447
    CTS_CONFIG: ${CTS_CONFIG:-configs/compact_cpu.yaml}
    CTS_CREDENTIALS: /credentials
    CTS_METRICS_ADDR: 0.0.0.0  # compose's own network: Prometheus scrapes it, nothing else
# Each service mounts, read-only, the CA's certificate and its own role's identity only
# (never ca.key or another role's key), and has a healthcheck on its metrics endpoint (the
# router: its TLS port); the others start once what they need is healthy.
services:
  router:
    <<: *service
    build:
      context: ../..
      dockerfile: deploy/compose/Dockerfile
    command: ["python", "-m", "services.router", "--listen", "tls/0.0.0.0:7447"]
    ports: ["${CTS_ROUTER_PORT:-7447}:7447"]
    healthcheck:
      test: ["CMD", "python", "-c", "import socket; socket.create_connection(('127.0.0.1', 7447), 3)"]
      interval: 10s
      timeout: 5s
      retries: 3
      start_period: 10s
    volumes:
      - ${CTS_CREDENTIALS_DIR:-../../runs/credentials}/ca.pem:/credentials/ca.pem:ro
      - ${CTS_CREDENTIALS_DIR:-../../runs/credentials}/router.pem:/credentials/router.pem:ro
      - ${CTS_CREDENTIALS_DIR:-../../runs/credentials}/router.key:/credentials/router.key:ro
  learner:
    <<: *service
    pull_policy: never
    command: ["python", "-m", "services.learner", "--metrics-port", "9100"]
    stop_grace_period: 60s  # it checkpoints on the way out
    depends_on:
      router: {condition: service_healthy}
    healthcheck:
      test: ["CMD", "python", "-c", "import urllib.request as u; u.urlopen('http://127.0.0.1:9100/metrics', timeout=3)"]
      interval: 10s
      timeout: 5s
      retries: 3
      start_period: 60s
    volumes:
      - runs:/app/runs
      - ${CTS_CREDENTIALS_DIR:-../../runs/credentials}/ca.pem:/credentials/ca.pem:ro
      - ${CTS_CREDENTIALS_DIR:-../../runs/credentials}/learner.pem:/credentials/learner.pem:ro
      - ${CTS_CREDENTIALS_DIR:-../../runs/credentials}/learner.key:/credentials/learner.key:ro
  curriculum:
    <<: *service
    pull_policy: never
    command: ["python", "-m", "services.curriculum", "--metrics-port", "9101"]
    stop_grace_period: 30s  # it saves its state on the way out
    depends_on:
      router: {condition: service_healthy}
    healthcheck:
      test: ["CMD", "python", "-c", "import urllib.request as u; u.urlopen('http://127.0.0.1:9101/metrics', timeout=3)"]
      interval: 10s
      timeout: 5s
      retries: 3
      start_period: 30s
    volumes:
      - runs:/app/runs
      - ${CTS_CREDENTIALS_DIR:-../../runs/credentials}/ca.pem:/credentials/ca.pem:ro
      - ${CTS_CREDENTIALS_DIR:-../../runs/credentials}/curriculum.pem:/credentials/curriculum.pem:ro
      - ${CTS_CREDENTIALS_DIR:-../../runs/credentials}/curriculum.key:/credentials/curriculum.key:ro
  actor:
    <<: *service
    pull_policy: never
    command: ["python", "-m", "services.actor", "--metrics-port", "9102"]
    depends_on:
      learner: {condition: service_healthy}
      curriculum: {condition: service_healthy}
    healthcheck:
      test: ["CMD", "python", "-c", "import urllib.request as u; u.urlopen('http://127.0.0.1:9102/metrics', timeout=3)"]
      interval: 10s
      timeout: 5s
      retries: 3
      start_period: 120s
    volumes:
      - ${CTS_CREDENTIALS_DIR:-../../runs/credentials}/actor-bundle:/credentials:ro
  prometheus:
    image: prom/prometheus:v2.53.0
    restart: unless-stopped
    # The console page "curriculum per terrain": /consoles/curriculum.html
    command:
      - --config.file=/etc/prometheus/prometheus.yml
      - --storage.tsdb.path=/prometheus
      - --web.console.templates=/etc/prometheus/cts-consoles
      - --web.console.libraries=/etc/prometheus/cts-consoles
    volumes:
      - ./prometheus/prometheus.yml:/etc/prometheus/prometheus.yml:ro
      - ./prometheus/consoles:/etc/prometheus/cts-consoles:ro
      - prometheus:/prometheus
    ports: ["127.0.0.1:${CTS_PROMETHEUS_PORT:-9090}:9090"]
  grafana:
    image: grafana/grafana:11.1.0
    restart: unless-stopped
    environment:
      GF_AUTH_ANONYMOUS_ENABLED: "true"
      GF_AUTH_ANONYMOUS_ORG_ROLE: Viewer
      GF_SECURITY_ADMIN_PASSWORD: ${GRAFANA_ADMIN_PASSWORD:?set GRAFANA_ADMIN_PASSWORD}
    volumes:
      - ./grafana/provisioning:/etc/grafana/provisioning:ro
      - ./grafana/dashboards:/var/lib/grafana/dashboards:ro
    ports: ["127.0.0.1:${CTS_GRAFANA_PORT:-3000}:3000"]
    depends_on: [prometheus]
volumes:
  runs:
  prometheus:
