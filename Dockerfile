# syntax=docker/dockerfile:1
#
# The lipstream service image.
#
#   docker build -t lipstream:0.1.0 .
#   docker run --rm -p 8765:8765 lipstream:0.1.0
#   docker run --rm -p 8765:8765 -e LIPSTREAM_BROKER_URL=redis://redis:6379/0 lipstream:0.1.0
#
# Configuration is by environment only: LIPSTREAM_<GROUP>_<FIELD>, read by
# service/lipstream/config.py (an unknown LIPSTREAM_ name is an error, so a typo fails
# at start instead of being ignored). Arguments after the image name replace CMD, e.g.
# `docker run lipstream:0.1.0 serve --workers 2`.
#
# tests/deploy/test_manifests.py parses this file and runs its ENTRYPOINT + CMD and its
# HEALTHCHECK command directly on the test machine (Docker itself cannot run there).

ARG PYTHON_VERSION=3.11

# --- build: a virtualenv with lipstream and its dependencies ------------------------
FROM python:${PYTHON_VERSION}-slim-bookworm AS build
ENV PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1
RUN python -m venv /opt/lipstream
WORKDIR /src
# Only what the wheel needs (pyproject names README.md as the long description), and the
# pinned versions (constraints.txt, written by .ci/lock for Python 3.11, as .ci/install uses
# it): the image runs the numpy, numba, websockets ... that the test suite passed with.
COPY pyproject.toml README.md constraints.txt ./
COPY service/ service/
# numpy, scipy, numba, rocket-fft and uvloop install as wheels, so no compiler is needed even here.
# The last step checks that the engine's numba kernels compile (numba caches only in a
# writable directory, so the runtime caches them in NUMBA_CACHE_DIR under /tmp instead).
RUN /opt/lipstream/bin/pip install -c constraints.txt '.[uvloop]' \
 && /opt/lipstream/bin/python -c "import lipstream.server.app" \
 && /opt/lipstream/bin/python -c "from lipstream.core import warm; warm.warm_up()"

# --- runtime: the interpreter, the virtualenv, a non-root user; no pip cache, no sources
FROM python:${PYTHON_VERSION}-slim-bookworm AS runtime
RUN groupadd --system --gid 10001 lipstream \
 && useradd --system --uid 10001 --gid 10001 --no-create-home \
        --home-dir /nonexistent --shell /usr/sbin/nologin lipstream
COPY --from=build /opt/lipstream /opt/lipstream
ENV PATH=/opt/lipstream/bin:$PATH \
    PYTHONUNBUFFERED=1 \
    PYTHONDONTWRITEBYTECODE=1 \
    LIPSTREAM_SERVER_HOST=0.0.0.0 \
    LIPSTREAM_SERVER_PORT=8765 \
    LIPSTREAM_SERVER_DRAIN_TIMEOUT_S=10 \
    LIPSTREAM_SERVER_LOG_LEVEL=info \
    NUMBA_CACHE_DIR=/tmp/numba-cache
# `lipstream serve` compiles the kernels (≈ 14 s on 2 quiet cores) into NUMBA_CACHE_DIR before
# it listens, at the first start of a container; a restart of the same container loads them in
# < 1 s (bench/RESULTS.md, "Start-up").
# Numeric, so Kubernetes' runAsNonRoot can check it without reading /etc/passwd.
USER 10001:10001
WORKDIR /tmp
EXPOSE 8765
# The server drains on SIGTERM (flushes every session's last frames, closes with 1001).
# The orchestrator's grace period must exceed LIPSTREAM_SERVER_DRAIN_TIMEOUT_S.
STOPSIGNAL SIGTERM
# Shell form on purpose: the port comes from the container's environment. The
# healthcheck is a separate process, not PID 1, so the shell costs nothing there.
HEALTHCHECK --interval=15s --timeout=5s --start-period=20s --retries=3 \
    CMD lipstream healthcheck --url "http://127.0.0.1:${LIPSTREAM_SERVER_PORT}/healthz" --timeout 3
# Exec form: the server is PID 1 and receives SIGTERM itself (no shell in between).
ENTRYPOINT ["lipstream"]
CMD ["serve"]
