# Override: watch the proxy live in the browser (Rerun web viewer fed by the proxy as it runs).
#
#   docker compose -f docker/compose.yaml -f docker/compose.live.yaml up --build
#   # open http://127.0.0.1:9090/?url=rerun%2Bhttp%3A%2F%2Flocalhost%3A9876%2Fproxy
#
# Adds `live-viewer`: the rerun binary from the proxy image as a gRPC server (it keeps up to 1 GiB
# for late browsers, then drops the oldest data) plus the web viewer. The proxy keeps saving
# /recordings/NAME.rrd and also streams to it (--rerun connect). The proxy's command here must stay
# the base file's command plus that one output (tests/test_docker.py checks it). It uses the same
# host ports as the `viewer` profile: run one or the other.
services:
  live-viewer:
    build:
      context: ..
      dockerfile: docker/proxy.Dockerfile
    image: safecontract/proxy:0.1.0
    init: true
    cap_drop: [ALL]
    security_opt: ["no-new-privileges:true"]
    entrypoint: [rerun]
    command:
      - --serve-web
      - --bind
      - 0.0.0.0
      - --port
      - "9876"
      - --web-viewer-port
      - "9090"
      - --server-memory-limit
      - 1GiB
    ports:
      # The page on 9090 tells the browser to fetch the data from localhost:9876: keep host = container ports.
      - ${SAFECONTRACT_BIND:-127.0.0.1}:9090:9090
      - ${SAFECONTRACT_BIND:-127.0.0.1}:9876:9876
    healthcheck:
      test: ["CMD", "python", "/opt/safecontract/healthcheck.py", "http://127.0.0.1:9090/"]
      interval: 10s
      timeout: 5s
      retries: 3
      start_period: 20s
    restart: unless-stopped

  proxy:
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
      # As in compose.yaml (robots without a token; see there).
      - --insecure-no-robot-token
      - --rerun
      - save
      - /recordings/${SAFECONTRACT_RUN:-pusht}.rrd
      - --rerun
      - connect
      - rerun+http://live-viewer:9876/proxy
    depends_on:
      live-viewer:
        condition: service_healthy
