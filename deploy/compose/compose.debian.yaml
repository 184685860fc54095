# Override for machines that cannot pull images from a registry: the services' image is
# built on the Debian base image that deploy/images/build-debian-base makes, and Prometheus
# is Debian's own package on that base. Grafana has no Debian package: it starts only with
# `--profile grafana` (for a machine that has its image from elsewhere: `docker load`).
#   deploy/images/build-debian-base && deploy/images/build-wheelhouse
#   docker compose -f deploy/compose/compose.yaml -f deploy/compose/compose.debian.yaml \
#     up --scale actor=2
services:
  router:  # builds the image every project service runs
    build:
      args: {BASE_IMAGE: "${CTS_BASE_IMAGE:-cts-moe-base:bookworm}"}
  prometheus:
    image: cts-moe-prometheus:latest
    build:
      context: ../images
      dockerfile: prometheus.Dockerfile
      args: {BASE_IMAGE: "${CTS_BASE_IMAGE:-cts-moe-base:bookworm}"}
  grafana:
    profiles: [grafana]
