# syntax=docker/dockerfile:1
# SafeContract simulated robot: gym-pusht / gym-aloha episodes driven through openpi-client, as a
# robot client of the proxy (or of any openpi-protocol policy server).
# Contents: the core + the "sim" extra (gymnasium, gym-pusht, gym-aloha, MuJoCo, dm-control) +
# openpi-client (installed with --no-deps: it declares numpy<2 but works with numpy 2) and its real
# needs (dm-tree, typing_extensions, pillow, msgpack, websockets), + headless OpenGL for MuJoCo:
# EGL (default, Mesa's llvmpipe on CPU, or the NVIDIA driver's EGL when the NVIDIA Container
# Toolkit mounts it) and OSMesa as a fallback (MUJOCO_GL=osmesa). No torch.
#
#   docker build -f docker/sim.Dockerfile -t safecontract/sim:0.1.0 .
#
# The base image is pinned by exact tag; pin it by digest too once you have looked the digest up.

FROM python:3.12.12-slim-bookworm AS build
# Must equal the version ./dev installs (tests/test_docker.py checks it).
ARG OPENPI_CLIENT_VERSION=0.1.2
ARG EXTRAS=sim
ARG PACKAGES=dm-tree,typing_extensions,pillow,msgpack,websockets
ENV PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    PIP_NO_INPUT=1 \
    PYTHONDONTWRITEBYTECODE=1
RUN python -m venv /opt/venv
WORKDIR /src
COPY pyproject.toml requirements.lock ./
COPY docker/requirements.py docker/requirements.py
RUN python docker/requirements.py --extras "${EXTRAS}" --packages "${PACKAGES}" > /tmp/requirements.txt \
    && /opt/venv/bin/pip install -c requirements.lock -r /tmp/requirements.txt \
    && /opt/venv/bin/pip install --no-deps "openpi-client==${OPENPI_CLIENT_VERSION}"
COPY . .
RUN python -m venv /opt/buildtools \
    && /opt/buildtools/bin/pip install -c requirements.lock setuptools \
    && /opt/buildtools/bin/pip wheel --no-deps --no-build-isolation --wheel-dir /tmp/wheels . \
    && /opt/venv/bin/pip install --no-deps /tmp/wheels/safecontract-*.whl

FROM python:3.12.12-slim-bookworm
LABEL org.opencontainers.image.title="safecontract-sim" \
      org.opencontainers.image.description="SafeContract simulated robots (PushT, ALOHA) as openpi robot clients" \
      org.opencontainers.image.licenses="Apache-2.0"
# libegl1 (+ libegl-mesa0) and libgl1-mesa-dri: MuJoCo EGL rendering; libosmesa6: the OSMesa
# fallback; libgl1 and libglib2.0-0: opencv-python (pulled in by gym-pusht) links libGL and libgthread.
RUN apt-get update \
    && apt-get install -y --no-install-recommends \
       libegl1 libgl1 libgl1-mesa-dri libglib2.0-0 libosmesa6 \
    && rm -rf /var/lib/apt/lists/*
RUN groupadd --system --gid 10001 safecontract \
    && useradd --system --uid 10001 --gid safecontract --create-home --home-dir /home/safecontract \
       --shell /usr/sbin/nologin safecontract \
    && install -d -o safecontract -g safecontract -m 0750 /runs /data
COPY --from=build /opt/venv /opt/venv
# PYOPENGL_PLATFORM must agree with MUJOCO_GL (dm-control sets it too, but only when unset).
ENV PATH=/opt/venv/bin:$PATH \
    PYTHONUNBUFFERED=1 \
    MUJOCO_GL=egl \
    PYOPENGL_PLATFORM=egl \
    PYGAME_HIDE_SUPPORT_PROMPT=1 \
    SDL_VIDEODRIVER=dummy
USER 10001:10001
WORKDIR /home/safecontract
# A batch client: it serves nothing, so there is nothing to health-check.
HEALTHCHECK NONE
ENTRYPOINT ["safecontract"]
CMD ["sim", "--help"]
