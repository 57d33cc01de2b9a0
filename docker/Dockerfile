# One image for every process of a fleet: router, emulator, recorder and agents.
#   docker build -f docker/Dockerfile -t nhfleet:latest .
#   nhfleet compose configs/paper-case1-eq22.toml --out fleet.json --up
# Build arguments:
#   BASE_IMAGE      a Debian-based image with python3 (>= 3.11), venv and pip; default the
#                   official slim Python image. Offline: a debootstrap base (tests/docker_setup.py)
#   EXTRA_CA_CERTS  PEM text of extra CA certificates the build must trust (a re-signing
#                   proxy's); trusted by pip during the build only. Never put them in the repo:
#                   --build-arg EXTRA_CA_CERTS="$(cat /usr/local/share/ca-certificates/*.crt)"
ARG BASE_IMAGE=python:3.11-slim

# --- build: a venv with the project and its pinned dependencies, the C step compiled ---
FROM ${BASE_IMAGE} AS build
ARG EXTRA_CA_CERTS=""
ENV PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1 DEBIAN_FRONTEND=noninteractive
# the host's extra CAs, for this stage only (the runtime stage starts from the base again)
RUN if [ -n "$EXTRA_CA_CERTS" ]; then \
        mkdir -p /usr/local/share/ca-certificates \
        && printf '%s\n' "$EXTRA_CA_CERTS" > /usr/local/share/ca-certificates/build-extra.crt \
        && update-ca-certificates >/dev/null; \
    fi
# a C compiler for the agents' compiled period (agents/_cstep.c): in this stage only; the
# debootstrap base of the tests has it already, the official slim image does not
RUN if ! command -v gcc >/dev/null; then \
        apt-get update && apt-get install -y --no-install-recommends gcc libc6-dev \
        && rm -rf /var/lib/apt/lists/*; \
    fi
RUN python3 -m venv /opt/venv
ENV PATH=/opt/venv/bin:$PATH \
    PIP_CERT=/etc/ssl/certs/ca-certificates.crt REQUESTS_CA_BUNDLE=/etc/ssl/certs/ca-certificates.crt
WORKDIR /src
# dependencies first (their layer is reused while only the project's code changes)
COPY docker/constraints.txt docker/constraints.txt
RUN grep -v '^#' docker/constraints.txt > /tmp/requirements.txt \
    && pip install --quiet -r /tmp/requirements.txt
COPY pyproject.toml README.md ./
COPY agents agents
COPY net net
COPY nhfleet nhfleet
RUN pip install --quiet --no-deps . \
    && python -c "import agents._cstep" \
    && pip check

# --- runtime: the base, the venv, a non-root user ---
FROM ${BASE_IMAGE}
ENV PATH=/opt/venv/bin:$PATH PYTHONUNBUFFERED=1 MPLBACKEND=Agg \
    MPLCONFIGDIR=/tmp/matplotlib HOME=/tmp
COPY --from=build /opt/venv /opt/venv
COPY configs /opt/nhfleet/configs
COPY docker/healthcheck.py /opt/nhfleet/healthcheck.py
# uid/gid 10001: `nhfleet compose` makes the run directory writable for it (or runs the
# services as the invoking host user)
RUN groupadd --system --gid 10001 nhfleet \
    && useradd --system --uid 10001 --gid 10001 --home-dir /tmp --no-create-home \
       --shell /usr/sbin/nologin nhfleet \
    && mkdir -p /fleet/run && chown nhfleet:nhfleet /fleet/run
USER nhfleet
WORKDIR /fleet
# healthy: the router accepts TCP on the port it listens on; any other process is alive
HEALTHCHECK --interval=5s --timeout=3s --start-period=5s --retries=3 \
    CMD ["python3", "/opt/nhfleet/healthcheck.py"]
ENTRYPOINT ["nhfleet"]
CMD ["--help"]
