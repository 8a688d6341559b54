# syntax=docker/dockerfile:1
# SafeContract policy server: an openpi-protocol WebSocket server around a ChunkPolicy (scripted
# PushT/ALOHA experts, fault profiles, LeRobot checkpoints).
# Contents: the core + the "lerobot" extra (LeRobot, torch) + what the scripted experts import
# (pymunk and shapely for PushT; MuJoCo, dm-control and gym-aloha's MJCF for the ALOHA IK) + the
# wire (websockets, msgpack). No rendering libraries: nothing here draws a frame.
#
#   CPU (default, torch from the PyTorch CPU index, no CUDA libraries in the image):
#     docker build -f docker/policy-server.Dockerfile -t safecontract/policy-server:0.1.0-cpu .
#   NVIDIA GPU (torch 2.11.0 from PyPI is the CUDA 13.0 build; its nvidia-* wheels are pinned in the
#   lock, so no CUDA base image is needed; the host needs a driver >= 580 and the NVIDIA Container Toolkit):
#     docker build -f docker/policy-server.Dockerfile --build-arg TORCH_INDEX_URL=https://pypi.org/simple \
#       -t safecontract/policy-server:0.1.0-cu130 .
#
# The base image is pinned by exact tag; pin it by digest too once you have looked the digest up.

FROM python:3.12.12-slim-bookworm AS build
ARG TORCH_INDEX_URL=https://download.pytorch.org/whl/cpu
# Must equal the pins in requirements.lock (tests/test_docker.py checks it).
ARG TORCH_VERSION=2.11.0
ARG TORCHVISION_VERSION=0.26.0
ARG EXTRAS=lerobot
ARG PACKAGES=pymunk,shapely,mujoco,dm-control,gym-aloha,websockets,msgpack
ENV PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    PIP_NO_INPUT=1 \
    PYTHONDONTWRITEBYTECODE=1
RUN python -m venv /opt/venv
WORKDIR /src
COPY pyproject.toml requirements.lock ./
COPY docker/requirements.py docker/requirements.py
# torch and torchvision alone from the chosen index (only that index is consulted, and nothing
# else is taken from it); every other package comes from PyPI under the lock's constraints.
# 2.11.0+cpu satisfies the lock's torch==2.11.0 (a local version label matches a plain pin).
RUN /opt/venv/bin/pip install --no-deps --index-url "${TORCH_INDEX_URL}" \
        "torch==${TORCH_VERSION}" "torchvision==${TORCHVISION_VERSION}" \
    && python docker/requirements.py --extras "${EXTRAS}" --packages "${PACKAGES}" > /tmp/requirements.txt \
    && /opt/venv/bin/pip install -c requirements.lock -r /tmp/requirements.txt \
    && /opt/venv/bin/pip check
COPY . .
RUN python -m venv /opt/buildtools \
    && /opt/buildtools/bin/pip install -c requirements.lock setuptools \
    && /opt/buildtools/bin/pip wheel --no-deps --no-build-isolation --wheel-dir /tmp/wheels . \
    && /opt/venv/bin/pip install --no-deps /tmp/wheels/safecontract-*.whl

FROM python:3.12.12-slim-bookworm
LABEL org.opencontainers.image.title="safecontract-policy-server" \
      org.opencontainers.image.description="SafeContract openpi-protocol policy server (scripted experts, LeRobot)" \
      org.opencontainers.image.licenses="Apache-2.0"
RUN groupadd --system --gid 10001 safecontract \
    && useradd --system --uid 10001 --gid safecontract --create-home --home-dir /home/safecontract \
       --shell /usr/sbin/nologin safecontract \
    && install -d -o safecontract -g safecontract -m 0750 /home/safecontract/.cache \
       /home/safecontract/.cache/huggingface /models
COPY --from=build /opt/venv /opt/venv
COPY docker/healthcheck.py /opt/safecontract/healthcheck.py
# MUJOCO_GL=disable: the ALOHA expert only solves IK on the MJCF; dm-control must not probe for GL.
ENV PATH=/opt/venv/bin:$PATH \
    PYTHONUNBUFFERED=1 \
    HF_HOME=/home/safecontract/.cache/huggingface \
    MUJOCO_GL=disable \
    SAFECONTRACT_HEALTHCHECK_URL=http://127.0.0.1:8000/healthz
USER 10001:10001
WORKDIR /home/safecontract
EXPOSE 8000
# Loading a LeRobot checkpoint can take a while: a generous start period.
HEALTHCHECK --interval=10s --timeout=5s --start-period=120s --retries=3 \
    CMD ["python", "/opt/safecontract/healthcheck.py"]
ENTRYPOINT ["safecontract"]
CMD ["policy-server", "--help"]
