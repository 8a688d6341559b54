# syntax=docker/dockerfile:1
# SafeContract proxy: the safety service between a robot and a policy server.
# Contents: the core + the "service" extra (FastAPI/uvicorn/websockets) + the "viz" extra (rerun-sdk,
# for --rerun save/web). No torch, no simulators. Build from the repository root:
#
#   docker build -f docker/proxy.Dockerfile -t safecontract/proxy:0.1.0 .
#
# Pass EXTRAS=service to leave out rerun-sdk (about 170 MB) when you never record.
#
# The base image is pinned by exact tag; pin it by digest too (python:3.12.12-slim-bookworm@sha256:...)
# once you have looked the digest up from your registry (not possible where this file was written).

FROM python:3.12.12-slim-bookworm AS build
ARG EXTRAS=service,viz
ENV PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    PIP_NO_INPUT=1 \
    PYTHONDONTWRITEBYTECODE=1
RUN python -m venv /opt/venv
WORKDIR /src
# Dependency layer first (from pyproject.toml and the lock only), so code edits do not reinstall it.
COPY pyproject.toml requirements.lock ./
COPY docker/requirements.py docker/requirements.py
RUN python docker/requirements.py --extras "${EXTRAS}" > /tmp/requirements.txt \
    && /opt/venv/bin/pip install -c requirements.lock -r /tmp/requirements.txt
# The project itself, as a wheel, built with the lock's setuptools in a throwaway venv.
COPY . .
RUN python -m venv /opt/buildtools \
    && /opt/buildtools/bin/pip install -c requirements.lock setuptools \
    && /opt/buildtools/bin/pip wheel --no-deps --no-build-isolation --wheel-dir /tmp/wheels . \
    && /opt/venv/bin/pip install --no-deps /tmp/wheels/safecontract-*.whl

FROM python:3.12.12-slim-bookworm
LABEL org.opencontainers.image.title="safecontract-proxy" \
      org.opencontainers.image.description="SafeContract runtime safety proxy for robot policies" \
      org.opencontainers.image.licenses="Apache-2.0"
# A fixed, unprivileged uid/gid so that volume ownership is predictable across rebuilds.
RUN groupadd --system --gid 10001 safecontract \
    && useradd --system --uid 10001 --gid safecontract --create-home --home-dir /home/safecontract \
       --shell /usr/sbin/nologin safecontract \
    && install -d -o safecontract -g safecontract -m 0750 /data /recordings
COPY --from=build /opt/venv /opt/venv
COPY docker/healthcheck.py /opt/safecontract/healthcheck.py
ENV PATH=/opt/venv/bin:$PATH \
    PYTHONUNBUFFERED=1 \
    SAFECONTRACT_DB=/data/safecontract.db \
    SAFECONTRACT_HEALTHCHECK_URL=http://127.0.0.1:8765/healthz
USER 10001:10001
WORKDIR /home/safecontract
# Opt out of Rerun's usage analytics before anything runs (writes ~/.config/rerun/analytics.json).
RUN if command -v rerun >/dev/null; then rerun analytics disable >/dev/null; fi
# REST + WebSocket on one port.
EXPOSE 8765
HEALTHCHECK --interval=10s --timeout=5s --start-period=20s --retries=3 \
    CMD ["python", "/opt/safecontract/healthcheck.py"]
ENTRYPOINT ["safecontract"]
CMD ["proxy", "--help"]
