# One image for every mrslam process: `fleet sim`, `fleet agent`, `fleet up`, `fleet keys`...
# Build from the repository root:  docker build -f docker/Dockerfile -t mrslam .
FROM python:3.11-slim

ENV PYTHONDONTWRITEBYTECODE=1 PYTHONUNBUFFERED=1 PIP_NO_CACHE_DIR=1 MPLBACKEND=Agg
WORKDIR /opt/mrslam

# The project and nothing else (see .dockerignore-free COPY list below).
COPY pyproject.toml README.md ./
COPY fleetlib ./fleetlib
COPY fleet ./fleet
COPY sim_server ./sim_server
COPY robot_agent ./robot_agent
COPY merger ./merger
COPY datasets ./datasets
COPY fleet.toml ./fleet.toml
COPY examples ./examples
RUN pip install . && fleet --help >/dev/null

# Fleet files are mounted at /fleet; agents keep their checkpoints in /state.
WORKDIR /work
ENTRYPOINT ["fleet"]
CMD ["--help"]
