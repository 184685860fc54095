# Image for the project's services (CPU build of torch).
FROM python:3.11-slim
WORKDIR /app
COPY pyproject.toml constraints-cpu.txt README.md ./
COPY common ./common
COPY services ./services
COPY configs ./configs
RUN pip install --no-cache-dir --extra-index-url https://download.pytorch.org/whl/cpu -c constraints-cpu.txt .
ENV MUJOCO_GL=disable
