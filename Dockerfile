# epneu-rt in a container. Build: docker build -t epneu-rt .
# Run (flags and why: docs/container.md):
#   docker run --rm --init --network host --ulimit rtprio=99 --ulimit memlock=-1 \
#     --cap-add SYS_NICE -v /etc/epneu-rt:/etc/epneu-rt:ro -v /var/lib/epneu-rt:/var/lib/epneu-rt epneu-rt
# Debian 12 + Python 3.11: the project's platform.
FROM python:3.11-slim-bookworm

ENV PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1

WORKDIR /opt/epneu-rt
COPY . .
# The README's install, unchanged (tests/test_dockerfile.py keeps the two in step), with a C
# compiler for its build step: setup.py compiles the hot path with Cython (without gcc the
# install still succeeds and runs the pure-Python source, ~7x slower per cycle). The compiler
# is removed again; the extensions it built stay.
RUN apt-get update && apt-get install -y --no-install-recommends gcc libc6-dev \
 && python3 -m venv .venv && .venv/bin/pip install -e '.[test]' \
 && .venv/bin/python -c "import epneu_rt._build as b, epneu_rt.runtime.loop; assert b.compiled(), b.status()" \
 && apt-get purge -y --auto-remove gcc libc6-dev && rm -rf /var/lib/apt/lists/*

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
