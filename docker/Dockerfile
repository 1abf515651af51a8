# One image for every mrslam process: `fleet sim`, `fleet agent`, `fleet router`, `fleet up`...
# Build from the repository root:  docker build -f docker/Dockerfile -t mrslam .
# BASE is any image with Python 3.11 and its venv module: python:3.11-slim from your registry
# by default; the compose test builds on a Debian bookworm made locally (docker/README.md).
# Plain Dockerfile syntax, so both the classic builder and BuildKit build it.
ARG BASE=python:3.11-slim
FROM ${BASE}

ENV PYTHONDONTWRITEBYTECODE=1 PYTHONUNBUFFERED=1 PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1 \
    MPLBACKEND=Agg
# A virtual environment: Debian's own python3 refuses system-wide pip installs (PEP 668).
RUN python3 -m venv /opt/venv
ENV PATH=/opt/venv/bin:$PATH
WORKDIR /opt/mrslam

# The project and nothing else (the repository's .dockerignore keeps the context small).
COPY pyproject.toml README.md ./
COPY fleetlib ./fleetlib
COPY fleet ./fleet
COPY sim_server ./sim_server
COPY robot_agent ./robot_agent
COPY merger ./merger
COPY datasets ./datasets
COPY ros2_bridge ./ros2_bridge
COPY fleet.toml ./fleet.toml
COPY examples ./examples
# The SEIF's compiled kernels (numba) into their on-disk cache now, not in every container.
RUN pip install . && fleet --help >/dev/null && python -m robot_agent.seif_kernels

# Fleet files are mounted at /fleet; agents keep their checkpoints in /state.
WORKDIR /work
ENTRYPOINT ["fleet"]
CMD ["--help"]
