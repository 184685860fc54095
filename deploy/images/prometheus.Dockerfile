# Prometheus from Debian's own package, on the Debian base image that
# deploy/images/build-debian-base makes: for machines that cannot pull prom/prometheus.
# Its entry point and data folder match prom/prometheus's, so compose runs either one with
# the same command.
ARG BASE_IMAGE=cts-moe-base:bookworm
FROM ${BASE_IMAGE}
RUN apt-get update \
 && DEBIAN_FRONTEND=noninteractive apt-get install -y --no-install-recommends prometheus \
 && rm -rf /var/lib/apt/lists/* \
 && mkdir -p /prometheus && chown prometheus:prometheus /prometheus
USER prometheus
WORKDIR /prometheus
EXPOSE 9090
ENTRYPOINT ["/usr/bin/prometheus"]
CMD ["--config.file=/etc/prometheus/prometheus.yml", "--storage.tsdb.path=/prometheus"]
