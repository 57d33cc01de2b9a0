# One image for every process of a fleet: router, emulator, recorder and agents.
#   docker build -f docker/Dockerfile -t nhfleet:latest .
#   nhfleet compose configs/paper-case1-eq22.toml --out docker-compose.json
#   docker compose -f docker-compose.json up
FROM python:3.11-slim
ENV PYTHONUNBUFFERED=1 PIP_NO_CACHE_DIR=1 MPLBACKEND=Agg
WORKDIR /opt/nhfleet
COPY pyproject.toml README.md ./
COPY agents agents
COPY net net
COPY nhfleet nhfleet
COPY configs configs
# a C compiler for the agents' compiled period (agents/_cstep.c), removed after the build;
# without it the install still succeeds and agents fall back to the slower scipy path
RUN apt-get update && apt-get install -y --no-install-recommends gcc libc6-dev \
    && pip install . \
    && apt-get purge -y gcc libc6-dev && apt-get autoremove -y && rm -rf /var/lib/apt/lists/*
CMD ["nhfleet", "--help"]
