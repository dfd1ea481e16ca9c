# CRAM Teleop on one machine: a Zenoh router, the server and the simulated drive.
#
#   cp docker/.env.example docker/.env      # then set CRAM_TOKEN
#   docker compose -f docker/compose.yaml up --build
#
# Console: http://127.0.0.1:${API_PORT}/?token=${CRAM_TOKEN}; scene: http://127.0.0.1:${VISER_PORT}.
#
# The three containers talk only through the router (Zenoh client mode), over the compose
# network; nothing but the router reaches another. Every port is published on 127.0.0.1: the
# API, the scene and, by default, the router. A drive on another machine needs the router
# published on the network (ZENOH_BIND=0.0.0.0) and should use the secured bus:
#
#   docker/zenoh/make-certs.sh
#   docker compose -f docker/compose.yaml -f docker/zenoh/compose.secure.yaml up --build
#
# See docs/deploy.md. Settings reach the programs as flags here and as CRAM_* variables
# (the same precedence as everywhere: flag > CRAM_* > TOML file > default).

name: cram-teleop

x-app: &app
  build:
    context: ..
    dockerfile: docker/Dockerfile
    args:
      UID: ${CRAM_UID:-1000}
  image: cram-teleop:local
  init: true
  restart: unless-stopped
  stop_grace_period: 10s
  depends_on:
    router:
      condition: service_healthy

services:
  router:
    # The official Zenoh router, the same version as the eclipse-zenoh the image installs.
    image: eclipse/zenoh:1.10.2
    restart: unless-stopped
    command: ["-c", "/etc/zenoh/router.json5"]
    environment:
      RUST_LOG: ${RUST_LOG:-info}
    volumes:
      - ./zenoh/router-open.json5:/etc/zenoh/router.json5:ro
    ports:
      - "${ZENOH_BIND:-127.0.0.1}:${ZENOH_PORT:-7447}:7447"
    healthcheck:
      # the router accepts connections on its listen port (busybox nc of the alpine image)
      test: ["CMD", "nc", "-z", "127.0.0.1", "7447"]
      interval: 5s
      timeout: 3s
      retries: 5
      start_period: 5s

  server:
    <<: *app
    command:
      - serve
      - --zenoh-mode
      - client
      - --zenoh-connect
      - tcp/router:7447
      - --host
      - 0.0.0.0
      - --api-port
      - "${API_PORT:-8000}"
      - --viser-port
      - "${VISER_PORT:-8080}"
    environment:
      # Binding 0.0.0.0 inside the container needs an explicit token. It is passed in the
      # environment rather than as --token, so that it does not show in the host's `ps`.
      CRAM_TOKEN: ${CRAM_TOKEN:?set CRAM_TOKEN in docker/.env (see docker/.env.example)}
      CRAM_ROBOT_ID: ${CRAM_ROBOT_ID:-cram}
      CRAM_API_PORT: ${API_PORT:-8000}
      CRAM_ALLOWED_ORIGINS: ${CRAM_ALLOWED_ORIGINS:-}
      # session recordings (MCAP), in the named volume
      CRAM_DATA_DIR: /data
    ports:
      - "127.0.0.1:${API_PORT:-8000}:${API_PORT:-8000}"
      - "127.0.0.1:${VISER_PORT:-8080}:${VISER_PORT:-8080}"
    volumes:
      - cram-data:/data
    healthcheck:
      # the image's HEALTHCHECK, restated: GET /api/v1/health (no token needed)
      test:
        - CMD
        - python
        - -c
        - >-
          import os, urllib.request;
          urllib.request.urlopen('http://127.0.0.1:%s/api/v1/health'
          % os.environ.get('CRAM_API_PORT', '8000'), timeout=3)
      interval: 10s
      timeout: 5s
      retries: 3
      start_period: 30s

  drive:
    <<: *app
    command:
      - drive-sim
      - --zenoh-mode
      - client
      - --zenoh-connect
      - tcp/router:7447
    environment:
      CRAM_ROBOT_ID: ${CRAM_ROBOT_ID:-cram}
    healthcheck:
      # the drive's liveliness token cram/<id>/alive/drive is seen through the router
      test:
        - CMD
        - python
        - -c
        - >-
          import os, sys;
          from cram_teleop.adapters.bus import open_session;
          key = 'cram/%s/alive/drive' % os.environ.get('CRAM_ROBOT_ID', 'cram');
          s = open_session('client', [], [sys.argv[1]], sys.argv[2] if len(sys.argv) > 2 else None);
          ok = any(r.ok is not None for r in s.liveliness().get(key, timeout=2));
          s.close();
          sys.exit(0 if ok else 1)
        - tcp/router:7447
      interval: 15s
      timeout: 10s
      retries: 3
      start_period: 20s

volumes:
  cram-data:
