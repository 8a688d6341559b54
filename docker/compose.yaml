# SafeContract stack: policy server -> safety proxy -> simulated robot (PushT).
#
#   export SAFECONTRACT_TOKEN="$(python3 -c 'import secrets; print(secrets.token_urlsafe(32))')"
#   docker compose -f docker/compose.yaml up --build          # runs the episodes, then the robot exits
#   docker compose -f docker/compose.yaml --profile viewer up -d viewer   # Rerun web viewer on :9090
#   docker compose -f docker/compose.yaml -f docker/compose.gpu.yaml up --build   # LeRobot policy on a GPU
#
# Order, each step gated on the previous one:
#   demos    (one-shot) records PushT scripted-expert demonstrations to the data volume
#   contract (one-shot) calibrates the contract from them (split conformal) -> /data/pusht-contract.json
#   policy   the policy server; healthy once GET /healthz answers
#   proxy    starts when policy is healthy and the contract exists; healthy once its /healthz answers
#   sim      the simulated robot, started when the proxy is healthy; runs the episodes and exits
# Only the proxy (and the viewer) are published, on 127.0.0.1 unless SAFECONTRACT_BIND says
# otherwise; the policy server is reachable only inside the compose network, so a robot cannot
# bypass the proxy. The store, contracts, recordings and run folders live on named volumes.
#
# Settings (environment or an .env file next to this file; never commit the token):
#   SAFECONTRACT_TOKEN     required: the proxy's API token (>= 8 characters); the robot uses it to
#                          post episode outcomes
#   SAFECONTRACT_POLICY    policy spec for the policy server (default pusht-expert; e.g.
#                          pusht-expert+quantize+stall, or a LeRobot checkpoint)
#   SAFECONTRACT_CONTRACT  contract for the proxy: a name stored in the proxy's database, or a JSON
#                          file under /data (default /data/pusht-contract.json, made by `contract`)
#   SAFECONTRACT_MODE      monitor | clip | scale | reject (default clip)
#   SAFECONTRACT_RUN       run name: /runs/NAME and /recordings/NAME.rrd (default pusht)
#   SAFECONTRACT_EPISODES  episodes the robot runs (default 20); SAFECONTRACT_SEED (default 0)
#   SAFECONTRACT_BIND      host address the published ports bind to (default 127.0.0.1)

x-hardening: &hardening
  init: true  # PID 1 forwards signals and reaps children
  cap_drop: [ALL]
  security_opt: ["no-new-privileges:true"]

# Every service that runs an image also says how to build it, so `up --build` never tries to pull
# a safecontract/* image from a registry (the builds are cached: one image is built once).
x-build-proxy: &build-proxy
  context: ..
  dockerfile: docker/proxy.Dockerfile
x-build-sim: &build-sim
  context: ..
  dockerfile: docker/sim.Dockerfile

services:
  demos:
    <<: *hardening
    build: *build-sim
    image: safecontract/sim:0.1.0
    command:
      - record-demos
      - --task
      - pusht
      - --episodes
      - "50"
      - --seed
      - "1000"  # apart from the evaluation seeds the robot uses (0, 1, ...)
      - --out
      - /data/pusht-demos.npz
      - --no-progress
    volumes:
      - safecontract-data:/data
    restart: "no"

  contract:
    <<: *hardening
    build: *build-sim
    image: safecontract/sim:0.1.0
    command:
      - calibrate
      - /data/pusht-demos.npz
      - --out
      - /data/pusht-contract.json
      - --name
      - pusht
    depends_on:
      demos:
        condition: service_completed_successfully
    volumes:
      - safecontract-data:/data
    restart: "no"

  policy:
    <<: *hardening
    build:
      context: ..
      dockerfile: docker/policy-server.Dockerfile
      args:
        TORCH_INDEX_URL: https://download.pytorch.org/whl/cpu
    image: safecontract/policy-server:0.1.0-cpu
    command:
      - policy-server
      - --policy
      - ${SAFECONTRACT_POLICY:-pusht-expert}
      - --host
      - 0.0.0.0
      - --port
      - "8000"
    volumes:
      - hf-cache:/home/safecontract/.cache/huggingface
    healthcheck:
      test: ["CMD", "python", "/opt/safecontract/healthcheck.py", "http://127.0.0.1:8000/healthz"]
      interval: 10s
      timeout: 5s
      retries: 3
      start_period: 120s
    restart: unless-stopped

  proxy:
    <<: *hardening
    build: *build-proxy
    image: safecontract/proxy:0.1.0
    command:
      - proxy
      - --upstream
      - ws://policy:8000
      - --host
      - 0.0.0.0
      - --port
      - "8765"
      - --mode
      - ${SAFECONTRACT_MODE:-clip}
      - --contract
      - ${SAFECONTRACT_CONTRACT:-/data/pusht-contract.json}
      - --db
      - /data/safecontract.db
      # Inside the container the proxy listens on 0.0.0.0, which makes robots need the token; the
      # sim robot sends none and the port is published on 127.0.0.1 unless SAFECONTRACT_BIND says
      # otherwise. Exposing it to a network? Remove this line and give robots api_key=TOKEN.
      - --insecure-no-robot-token
      - --rerun
      - save
      - /recordings/${SAFECONTRACT_RUN:-pusht}.rrd
    environment:
      # Read by the proxy (never put the token on the command line: it would show in `ps` and `docker inspect`'s Args).
      SAFECONTRACT_TOKEN: ${SAFECONTRACT_TOKEN:?set SAFECONTRACT_TOKEN to a secret of at least 8 characters}
    depends_on:
      policy:
        condition: service_healthy
      contract:
        condition: service_completed_successfully
    ports:
      - ${SAFECONTRACT_BIND:-127.0.0.1}:8765:8765
    volumes:
      - safecontract-data:/data
      - safecontract-recordings:/recordings
    healthcheck:
      test: ["CMD", "python", "/opt/safecontract/healthcheck.py", "http://127.0.0.1:8765/healthz"]
      interval: 10s
      timeout: 5s
      retries: 3
      start_period: 20s
    restart: unless-stopped

  sim:
    <<: *hardening
    build: *build-sim
    image: safecontract/sim:0.1.0
    command:
      - sim
      - pusht
      - --server
      - ws://proxy:8765
      - --episodes
      - ${SAFECONTRACT_EPISODES:-20}
      - --seed
      - ${SAFECONTRACT_SEED:-0}
      - --out
      - /runs/${SAFECONTRACT_RUN:-pusht}
      - --proxy-api
      - http://proxy:8765
      - --no-progress
    environment:
      # The robot posts each episode's outcome to the proxy's REST API, which needs the token.
      SAFECONTRACT_TOKEN: ${SAFECONTRACT_TOKEN:?set SAFECONTRACT_TOKEN to a secret of at least 8 characters}
    depends_on:
      proxy:
        condition: service_healthy
    volumes:
      - safecontract-runs:/runs
    restart: "no"  # a batch of episodes: run once

  viewer:
    # Rerun's web viewer serving the proxy's recording from the recordings volume (read-only).
    # It loads the file as it is when the viewer starts: `docker compose restart viewer` reloads it.
    <<: *hardening
    profiles: [viewer]
    build: *build-proxy
    image: safecontract/proxy:0.1.0
    entrypoint: [rerun]
    command:
      - --serve-web
      - --bind
      - 0.0.0.0
      - --port
      - "9876"
      - --web-viewer-port
      - "9090"
      - /recordings/${SAFECONTRACT_RUN:-pusht}.rrd
    depends_on:
      proxy:
        condition: service_healthy
    ports:
      # The browser loads the viewer from 9090 and then streams the data from the gRPC port 9876.
      - ${SAFECONTRACT_BIND:-127.0.0.1}:9090:9090
      - ${SAFECONTRACT_BIND:-127.0.0.1}:9876:9876
    volumes:
      - safecontract-recordings:/recordings:ro
    healthcheck:
      test: ["CMD", "python", "/opt/safecontract/healthcheck.py", "http://127.0.0.1:9090/"]
      interval: 10s
      timeout: 5s
      retries: 3
      start_period: 20s
    restart: unless-stopped

# Fixed names, so the data outlives a renamed project folder; `docker compose down` keeps them,
# `docker compose down --volumes` deletes them.
volumes:
  safecontract-data:
    name: safecontract-data
  safecontract-recordings:
    name: safecontract-recordings
  safecontract-runs:
    name: safecontract-runs
  hf-cache:
    name: safecontract-hf-cache
