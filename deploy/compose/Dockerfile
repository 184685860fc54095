# Image for the project's services: the locked CPU environment (requirements/cpu.lock,
# torch's CPU build), then the project. Dependencies go in before the sources, so that a
# code edit does not reinstall them.
FROM python:3.11-slim
ENV PIP_NO_CACHE_DIR=1 MUJOCO_GL=disable
WORKDIR /app
COPY scripts/install-lock ./scripts/
COPY requirements/cpu.lock ./requirements/
RUN scripts/install-lock python requirements/cpu.lock
COPY pyproject.toml README.md ./
COPY common ./common
COPY sim ./sim
COPY services ./services
COPY configs ./configs
RUN pip install --no-deps --no-build-isolation .
