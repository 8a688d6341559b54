# Override: serve a LeRobot checkpoint from an NVIDIA GPU.
#
#   export SAFECONTRACT_POLICY=lerobot/diffusion_pusht   # a Hugging Face repo id (cached on a volume)
#   docker compose -f docker/compose.yaml -f docker/compose.gpu.yaml up --build
#
# Builds the policy image with PyPI's torch 2.11.0 (the CUDA 13.0 build; its nvidia-* runtime
# wheels are pinned in requirements.lock) instead of the CPU wheel, tags it ...-cu130, reserves one
# GPU and runs the policy with --device cuda. Scripted experts take no --device (they need no GPU),
# so SAFECONTRACT_POLICY must name a checkpoint here. The host needs an NVIDIA driver that supports
# CUDA 13.0 (>= 580) and the NVIDIA Container Toolkit.
services:
  policy:
    build:
      args:
        TORCH_INDEX_URL: https://pypi.org/simple
    image: safecontract/policy-server:0.1.0-cu130
    command:
      - policy-server
      - --policy
      - ${SAFECONTRACT_POLICY:?set SAFECONTRACT_POLICY to a LeRobot checkpoint (repo id or path) to serve on the GPU}
      - --device
      - cuda
      - --host
      - 0.0.0.0
      - --port
      - "8000"
    deploy:
      resources:
        reservations:
          devices:
            - driver: nvidia
              count: 1
              capabilities: [gpu]
