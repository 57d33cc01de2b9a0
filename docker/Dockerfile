# One image for every process of a fleet: router, emulator, recorder and agents.
#   docker build -f docker/Dockerfile -t nhfleet:latest .
#   nhfleet compose configs/paper-case1-eq22.toml --out fleet.json --up
# Build arguments:
#   BASE_IMAGE      a Debian-based image with python3 (>= 3.11), venv and pip; default the
#                   official slim Python image. Offline: a debootstrap base (tests/docker_setup.py)
#   EXTRA_CA_CERTS  PEM text of extra CA certificates the build must trust (a re-signing
#                   proxy's); trusted by pip during the build only. Never put them in the repo:
#                   --build-arg EXTRA_CA_CERTS="$(cat /usr/local/share/ca-certificates/*.crt)"
#   PINS            requirements text (name==version lines) to install instead of
#                   docker/constraints.txt: the tests pass their own venv's, so that the
#                   image runs exactly what the host run it is compared with runs
ARG BASE_IMAGE=python:3.11-slim

# --- build: a venv with the project and its pinned dependencies, the C step compiled ---
FROM ${BASE_IMAGE} AS build
ARG EXTRA_CA_CERTS=""
ARG PINS=""
ENV PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1 DEBIAN_FRONTEND=noninteractive
# the host's extra CAs, for this stage only (the runtime stage starts from the base again)
RUN if [ -n "$EXTRA_CA_CERTS" ]; then \
        mkdir -p /usr/local/share/ca-certificates \
        && printf '%s\n' "$EXTRA_CA_CERTS" > /usr/local/share/ca-certificates/build-extra.crt \
        && update-ca-certificates >/dev/null; \
    fi
# a C compiler and Python's headers for the agents' compiled period (agents/_cstep.c), in
# this stage only; the official image has its headers, Debian's python3 needs python3-dev
RUN pkgs="gcc libc6-dev"; \
    python3 -c "import os, sysconfig; os.stat(sysconfig.get_paths()['include'] + '/Python.h')" \
        2>/dev/null || pkgs="$pkgs python3-dev"; \
    apt-get update && apt-get install -y --no-install-recommends $pkgs \
    && rm -rf /var/lib/apt/lists/*
RUN python3 -m venv /opt/venv
ENV PATH=/opt/venv/bin:$PATH \
    PIP_CERT=/etc/ssl/certs/ca-certificates.crt REQUESTS_CA_BUNDLE=/etc/ssl/certs/ca-certificates.crt
WORKDIR /src
# dependencies first (their layer is reused while only the project's code changes)
COPY docker/constraints.txt docker/constraints.txt
RUN if [ -n "$PINS" ]; then printf '%s\n' "$PINS"; else grep -v '^#' docker/constraints.txt; fi \
        > /tmp/requirements.txt \
    && pip install --quiet -r /tmp/requirements.txt
# the whole context (.dockerignore keeps out host state, tests, docs and secrets): the
# packages pyproject.toml lists are installed, whatever they are; a dependency added
# there but not pinned yet is installed too (-c: pinned where a pin exists)
COPY . .
RUN pip install --quiet -c /tmp/requirements.txt . \
    && cd / && python -c "import nhfleet.agents._cstep" \
    && pip check

# --- runtime: the base, the venv, a non-root user ---
FROM ${BASE_IMAGE}
ENV PATH=/opt/venv/bin:$PATH PYTHONUNBUFFERED=1 MPLBACKEND=Agg \
    MPLCONFIGDIR=/tmp/matplotlib HOME=/tmp
COPY --from=build /opt/venv /opt/venv
COPY --from=build /src/configs /opt/nhfleet/configs
COPY --from=build /src/docker/healthcheck.py /opt/nhfleet/healthcheck.py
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
