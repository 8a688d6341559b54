# Override: run the policy server on an NVIDIA GPU.
#
#   docker compose -f docker/compose.yaml -f docker/compose.gpu.yaml up --build
#
# Builds the policy image with PyPI's torch 2.11.0 (the CUDA 13.0 build; its nvidia-* runtime
# wheels are pinned in requirements.lock) instead of the CPU wheel, tags it ...-cu130, and reserves
# one GPU. The host needs an NVIDIA driver that supports CUDA 13.0 (>= 580) and the NVIDIA
# Container Toolkit.
services:
  policy:
    build:
      args:
        TORCH_INDEX_URL: https://pypi.org/simple
    image: safecontract/policy-server:0.1.0-cu130
    deploy:
      resources:
        reservations:
          devices:
            - driver: nvidia
              count: 1
              capabilities: [gpu]
