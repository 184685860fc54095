# Local cluster: a Zenoh router, the learner, the curriculum service, actors, Prometheus and
# Grafana. First make the cluster's credentials (mutual TLS; `--host` is the name or address
# remote actors use to reach this machine; one actor identity per actor container):
#   python -m common.credentials runs/credentials --host <this host> --actors 8
# then `GRAFANA_ADMIN_PASSWORD=... docker compose up --scale actor=4` runs four actors, each
# on an identity of its own (the first one no other actor holds). Every service reads the
# run's config from CTS_CONFIG (the run name, and so the keys and the run folder
# runs/<name> in the `runs` volume, come from it). Only the router's port (TLS) is
# published beyond this machine; Prometheus and Grafana listen on 127.0.0.1.
# The services run as an unprivileged user (uid 10001). The one-shot `credentials` service
# copies each role's files into a volume of that role's, owned by that user (the key files
# stay owner-only on the host); it runs again at each `up`, so identities added since
# (`python -m common.credentials add-actor`) reach new actor containers. The router reads
# the identities it grants from the host's access/ folder, and takes a change within
# seconds without a restart. Actors on other machines join with an identity of their own:
#   python -m services.actor --run <name> --router tls/<this host>:7447 \
#     --credentials runs/credentials/actors/<id>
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
# Each service mounts, read-only, the volume with the CA's certificate and its own role's
# identity only (never ca.key or another role's key), and has a healthcheck on its metrics
# endpoint (the router: its TLS port); the others start once what they need is healthy.
services:
  credentials:
    image: ${CTS_IMAGE:-cts-moe:latest}
    pull_policy: never
    user: "0:0"  # to hand the files to the services' user; it has no network and exits
    network_mode: none
    restart: "no"
    command:
      - sh
      - -euc
      - |
        for role in router learner curriculum; do
          install -o 10001 -g 10001 -m 0444 /host/ca.pem /host/$$role.pem /out/$$role/
          install -o 10001 -g 10001 -m 0400 /host/$$role.key /out/$$role/
        done
        install -d -o 10001 -g 10001 /out/router/access
        # identities new on the host (or remade, with a new CA) are copied, revoked ones
        # removed, the others left as they are: a running actor holds its own locked, and
        # a new copy would free it
        for dir in /out/actors/*/; do
          if [ -d "$$dir" ] && [ ! -d "/host/actors/$$(basename "$$dir")" ]; then
            rm -rf "$$dir"
          fi
        done
        for dir in /host/actors/*/; do
          [ -d "$$dir" ] || continue
          out="/out/actors/$$(basename "$$dir")"
          if ! cmp -s "$$dir/actor.pem" "$$out/actor.pem" || ! cmp -s /host/ca.pem "$$out/ca.pem"
          then
            rm -rf "$$out"
            cp -R "$$dir" "$$out"
          fi
        done
        chown -R 10001:10001 /out/actors
        chmod -R go-rwx /out/actors
        chown -R 10001:10001 /runs  # also a volume that an earlier, root, version wrote
    volumes:
      - ${CTS_CREDENTIALS_DIR:-../../runs/credentials}/ca.pem:/host/ca.pem:ro
      - ${CTS_CREDENTIALS_DIR:-../../runs/credentials}/router.pem:/host/router.pem:ro
      - ${CTS_CREDENTIALS_DIR:-../../runs/credentials}/router.key:/host/router.key:ro
      - ${CTS_CREDENTIALS_DIR:-../../runs/credentials}/learner.pem:/host/learner.pem:ro
      - ${CTS_CREDENTIALS_DIR:-../../runs/credentials}/learner.key:/host/learner.key:ro
      - ${CTS_CREDENTIALS_DIR:-../../runs/credentials}/curriculum.pem:/host/curriculum.pem:ro
      - ${CTS_CREDENTIALS_DIR:-../../runs/credentials}/curriculum.key:/host/curriculum.key:ro
      - ${CTS_CREDENTIALS_DIR:-../../runs/credentials}/actors:/host/actors:ro
      - credentials-router:/out/router
      - credentials-learner:/out/learner
      - credentials-curriculum:/out/curriculum
      - credentials-actors:/out/actors
      - runs:/runs
  router:
    <<: *service
    build:
      context: ../..
      dockerfile: deploy/compose/Dockerfile
    command: ["python", "-m", "services.router", "--listen", "tls/0.0.0.0:7447"]
    depends_on:  # the others start after the router
      credentials: {condition: service_completed_successfully}
    ports: ["${CTS_ROUTER_PORT:-7447}:7447"]
    healthcheck:
      test: ["CMD", "python", "-c", "import socket; socket.create_connection(('127.0.0.1', 7447), 3)"]
      interval: 10s
      timeout: 5s
      retries: 3
      start_period: 10s
    volumes:
      - credentials-router:/credentials:ro
      - ${CTS_CREDENTIALS_DIR:-../../runs/credentials}/access:/credentials/access:ro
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
      - credentials-learner:/credentials:ro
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
      - credentials-curriculum:/credentials:ro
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
      - credentials-actors:/credentials:ro  # a folder of identities: each takes a free one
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
  credentials-router:
  credentials-learner:
  credentials-curriculum:
  credentials-actors:
