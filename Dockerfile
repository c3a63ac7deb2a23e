# epneu-rt in a container. Build: docker build -t epneu-rt .
#   on another image of Debian 12 + Python 3.11 (CI: a debootstrap stand-in, scripts/container-ci):
#   docker build --build-arg BASE=localhost/epneu-base:bookworm -t epneu-rt .
# Run (flags and why: docs/container.md):
#   docker run --rm --init --network host --ulimit rtprio=99 --ulimit memlock=-1 \
#     --cap-add SYS_NICE -v /etc/epneu-rt:/etc/epneu-rt:ro -v /var/lib/epneu-rt:/var/lib/epneu-rt epneu-rt
# Debian 12 + Python 3.11: the project's platform. BASE needs python3 with venv and the Python
# headers (the official image has both; Debian's packages: python3-venv, python3-dev).
ARG BASE=python:3.11-slim-bookworm

# --- build: a C compiler, the project installed (not editable; the daemon and its live view,
# the [live] extra: no study tools, no test tools) into the venv at the path it keeps in the
# runtime image (a venv's scripts name their interpreter by path).
FROM ${BASE} AS build

# CFLAGS: no debug information in the extensions (gcc's code is the same with or without it;
# ~25 % less compile time and ~8x smaller .so files, measured on loop.c).
ENV PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    CFLAGS=-g0

WORKDIR /src
COPY . .
# setup.py compiles the hot path with Cython when gcc is there (without it the install still
# succeeds and runs the pure-Python source, ~7x slower per cycle): gcc is in this stage only.
RUN apt-get update && apt-get install -y --no-install-recommends gcc libc6-dev \
 && python3 -m venv /opt/epneu-rt/.venv && /opt/epneu-rt/.venv/bin/pip install '.[live]' \
 && rm -rf /var/lib/apt/lists/*

# --- runtime: the base, the venv (extensions included), the example configurations. No
# compiler, no source tree (the installed package is the only epneu_rt on sys.path).
FROM ${BASE}

ENV PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1

COPY --from=build /opt/epneu-rt/.venv /opt/epneu-rt/.venv
# configs/*.yaml are not package data: epneu-run --config /opt/epneu-rt/configs/sim.yaml
COPY configs/ /opt/epneu-rt/configs/
# The installed package runs compiled, from / (no source tree on sys.path), and has its data:
# the shipped DBC (hal/epneu.dbc, package data) and a valid sim configuration.
RUN cd / && /opt/epneu-rt/.venv/bin/python -c "import epneu_rt._build as b, epneu_rt.runtime.loop; assert b.compiled(), b.status()" \
 && /opt/epneu-rt/.venv/bin/python -c "import os, hal; assert os.path.isfile(hal.DEFAULT_DBC), hal.DEFAULT_DBC" \
 && /opt/epneu-rt/.venv/bin/epneu-run --config /opt/epneu-rt/configs/sim.yaml --print-config >/dev/null

# Unprivileged at run time; a fixed uid so a host volume can be chown'ed to it.
RUN useradd --system --user-group --uid 10001 --no-create-home --home-dir /var/lib/epneu-rt \
        --shell /usr/sbin/nologin epneu \
 && install -d -o epneu -g epneu -m 0750 /var/lib/epneu-rt \
 && install -d -m 0755 /etc/epneu-rt
USER epneu
WORKDIR /var/lib/epneu-rt
VOLUME ["/var/lib/epneu-rt"]

# SIGTERM -> safe voltage, STOPPING, recording closed (docker stop waits 10 s, then SIGKILL).
STOPSIGNAL SIGTERM
ENTRYPOINT ["/opt/epneu-rt/.venv/bin/epneu-run"]
# --duration 0: run until stopped (loop.duration defaults to 10 s).
CMD ["--config", "/etc/epneu-rt/bench.yaml", "--duration", "0"]
