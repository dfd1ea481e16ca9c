# The secured bus for docker/compose.yaml: TLS with client certificates and the router's
# access control (router-secure.json5). Make the certificates first, then add this file:
#
#   docker/zenoh/make-certs.sh                    # -> docker/zenoh/certs/
#   docker compose -f docker/compose.yaml -f docker/zenoh/compose.secure.yaml up --build
#
# Paths are relative to docker/ (the directory of the first compose file). Each container
# gets only its own certificate and key, and the CA certificate (never the CA's key). The
# keys are mode 600: build the image with CRAM_UID set to the uid that ran make-certs.sh.
# Commands and health checks replace those of compose.yaml; tls/router:7447 matches the
# name "router" in the router's certificate.

services:
  router:
    command: ["-c", "/etc/zenoh/router.json5"]
    volumes:
      - ./zenoh/router-secure.json5:/etc/zenoh/router.json5:ro
      - ./zenoh/certs/ca.pem:/etc/cram/certs/ca.pem:ro
      - ./zenoh/certs/router.pem:/etc/cram/certs/router.pem:ro
      - ./zenoh/certs/router-key.pem:/etc/cram/certs/router-key.pem:ro
    healthcheck:
      # a TCP connect without a TLS handshake: the router logs "tls handshake eof" for each
      test: ["CMD", "nc", "-z", "127.0.0.1", "7447"]
      interval: 30s
      timeout: 3s
      retries: 3
      start_period: 5s

  server:
    command:
      - serve
      - --zenoh-mode
      - client
      - --zenoh-connect
      - tls/router:7447
      - --zenoh-config
      - /etc/cram/zenoh/server.json5
      - --host
      - 0.0.0.0
      - --api-port
      - "${API_PORT:-8000}"
      - --viser-port
      - "${VISER_PORT:-8080}"
    volumes:
      - ./zenoh/server-secure.json5:/etc/cram/zenoh/server.json5:ro
      - ./zenoh/certs/ca.pem:/etc/cram/certs/ca.pem:ro
      - ./zenoh/certs/server.pem:/etc/cram/certs/server.pem:ro
      - ./zenoh/certs/server-key.pem:/etc/cram/certs/server-key.pem:ro

  drive:
    command:
      - drive-sim
      - --zenoh-mode
      - client
      - --zenoh-connect
      - tls/router:7447
      - --zenoh-config
      - /etc/cram/zenoh/drive.json5
    volumes:
      - ./zenoh/drive-secure.json5:/etc/cram/zenoh/drive.json5:ro
      - ./zenoh/certs/ca.pem:/etc/cram/certs/ca.pem:ro
      - ./zenoh/certs/drive.pem:/etc/cram/certs/drive.pem:ro
      - ./zenoh/certs/drive-key.pem:/etc/cram/certs/drive-key.pem:ro
    healthcheck:
      # as in compose.yaml, with the drive's identity (the ACL lets it ask for its own token)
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
        - tls/router:7447
        - /etc/cram/zenoh/drive.json5
      interval: 15s
      timeout: 10s
      retries: 3
      start_period: 20s
