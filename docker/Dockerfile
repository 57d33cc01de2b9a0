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
RUN pip install .
CMD ["nhfleet", "--help"]
