# Image for the project's services. It builds without any index: the locked CPU environment
# (requirements/cpu.lock, torch's CPU build) is installed from the wheelhouse that
# deploy/images/build-wheelhouse writes into the build context, checked against the lock's
# hashes (without that folder the COPY below fails: run deploy/images/build-wheelhouse).
# Dependencies go in before the sources, so that a code edit does not reinstall them.
#
#   BASE_IMAGE   any image with CPython 3.11 and its venv module at python3: python:3.11-slim
#                (default), or the Debian image deploy/images/build-debian-base makes
ARG BASE_IMAGE=python:3.11-slim

FROM ${BASE_IMAGE} AS dependencies
COPY requirements/cpu.lock /tmp/cpu.lock
COPY deploy/wheelhouse /wheels
RUN test -f /wheels/lock.txt && cmp -s /wheels/lock.txt /tmp/cpu.lock \
      || { echo "deploy/wheelhouse does not match requirements/cpu.lock:" \
                "run deploy/images/build-wheelhouse" >&2; exit 1; } \
 && python3 -m venv /opt/venv \
 && /opt/venv/bin/python -m pip install --quiet --no-cache-dir --disable-pip-version-check \
      --no-index --find-links /wheels --no-deps --require-hashes -r /tmp/cpu.lock

FROM ${BASE_IMAGE}
COPY --from=dependencies /opt/venv /opt/venv
ENV PATH=/opt/venv/bin:$PATH PYTHONPATH=/app PYTHONUNBUFFERED=1 MUJOCO_GL=disable \
    NUMBA_CACHE_DIR=/tmp/numba-cache MPLCONFIGDIR=/tmp/matplotlib
WORKDIR /app
# The services run as this unprivileged user; compose's `credentials` service hands it its
# role's files and the `runs` volume (numba's compiled-function cache goes to /tmp: the
# sources are not the user's)
RUN useradd --system --uid 10001 --user-group --no-create-home --home-dir /app cts \
 && mkdir -p /app/runs && chown cts:cts /app/runs
COPY pyproject.toml README.md ./
COPY common ./common
COPY sim ./sim
COPY cts ./cts
COPY services ./services
COPY evaluation ./evaluation
COPY configs ./configs
USER 10001:10001
