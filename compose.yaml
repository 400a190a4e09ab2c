# inkjet-dmpc as containers: a Zenoh router, the coordinator, the plant-sim and any number
# of region workers, all from the one image inkjet-dmpc:latest (`make images`).
#
#   sudo uv run inkjet cluster certs .inkjet/certs --owner 10001   # once (docs/security.md)
#   docker compose up -d --scale region_worker=6      # or docker-compose (v1.29+)
#   INKJET_CERTS=.inkjet/certs uv run inkjet submit --endpoint tls/127.0.0.1:7447 job.yaml
#
# Every link is mutual TLS: each service holds only its own certificate and key (compose
# secrets, mounted read-only; never the CA's key) and the router grants each role what it
# needs. The same file is the base of the Swarm stack (docker/stack.yaml, docs/deploy.md),
# so it keeps to what `docker stack deploy` also reads: depends_on as a list only. The
# services share the private network `cluster`, which is internal (no route out of the
# machine). Multicast scouting is off in every session (inkjet.runtime.session), and every
# service connects to the router by its name, tls/router:7447. The router alone is also on
# the network `edge`, through which its endpoint is published on the host:
# ${INKJET_ROUTER_BIND:-127.0.0.1}:${INKJET_ROUTER_PORT:-7447}. That endpoint is the only way
# in: the host's CLI, or workers of another machine or another compose project, connect to it.
#
# The dashboard, a live web view of the jobs, is published on the host at
# https://${INKJET_DASHBOARD_BIND:-127.0.0.1}:${INKJET_DASHBOARD_PORT:-8443}/ for browsers that
# show a user's certificate (docs/dashboard.md); it is on `edge` too, for that port only.
#
# Settings (environment or an .env file next to this one):
#   INKJET_IMAGE         image of every service (default inkjet-dmpc:latest)
#   INKJET_CERTS_DIR     the certificates from `inkjet cluster certs` (default ./.inkjet/certs),
#                        readable by the containers' user 10001
#   INKJET_ROUTER_BIND   host address the router's port is published on (default 127.0.0.1;
#                        0.0.0.0 or a LAN address to let other machines' workers join)
#   INKJET_ROUTER_PORT   host port of the router (default 7447)
#   INKJET_DASHBOARD_BIND  host address the dashboard's HTTPS port is published on
#                        (default 127.0.0.1: browsers on this machine only)
#   INKJET_DASHBOARD_PORT  host port of the dashboard (default 8443)
#   INKJET_NAMESPACE     key-expression prefix, so clusters can share a router (default inkjet)
#   INKJET_LOG_LEVEL     DEBUG, INFO (default), WARNING
#   INKJET_LEASE_MS      Zenoh link lease: a vanished worker is noticed after about this long
#   INKJET_PRINTER_DIR   host folder shared with a real printer, mounted in the plant-sim at
#                        /srv/printer: a bridged job's plant.bridge.dir (docs/printers.md);
#                        by default the named volume `printer`

x-common-env: &common-env
  INKJET_CONNECT: tls/router:7447
  INKJET_CERTS: /run/inkjet/certs
  # Containers do not share /dev/shm: every payload goes on the (encrypted) link.
  INKJET_SHARED_MEMORY: "false"
  INKJET_NAMESPACE: ${INKJET_NAMESPACE:-inkjet}
  INKJET_LOG_LEVEL: ${INKJET_LOG_LEVEL:-INFO}
  INKJET_LEASE_MS: ${INKJET_LEASE_MS:-3000}
  # Keep retrying while the router is away (with the restart policy, for good).
  INKJET_OPEN_ATTEMPTS: "60"

x-service: &service
  image: ${INKJET_IMAGE:-inkjet-dmpc:latest}
  # tini is the image's ENTRYPOINT (PID 1): SIGTERM reaches the service, which closes its
  # Zenoh session and exits; zombies are reaped.
  restart: unless-stopped
  stop_signal: SIGTERM
  stop_grace_period: 15s
  read_only: true
  tmpfs:
    - /tmp
  cap_drop:
    - ALL
  security_opt:
    - no-new-privileges:true
  networks:
    - cluster
  logging:
    driver: json-file
    options:
      max-size: 10m
      max-file: "3"

x-client-healthcheck: &client-healthcheck
  # An established TCP link to the router's port, read from /proc/net/tcp: nothing is sent.
  test: ["CMD", "inkjet-healthcheck", "connected"]
  interval: 5s
  timeout: 3s
  retries: 3
  start_period: 30s

services:
  router:
    <<: *service
    command: ["inkjet-router"]
    environment:
      INKJET_ROUTER_LISTEN: tls/0.0.0.0:7447
      INKJET_ROUTER_CERTS: /run/inkjet/certs
      INKJET_ROUTER_SHARED_MEMORY: "false"
      INKJET_ROUTER_NAMESPACE: ${INKJET_NAMESPACE:-inkjet}
      INKJET_ROUTER_LEASE_MS: ${INKJET_LEASE_MS:-3000}
      INKJET_LOG_LEVEL: ${INKJET_LOG_LEVEL:-INFO}
    secrets:
      - { source: ca.pem, target: /run/inkjet/certs/ca.pem }
      - { source: router.pem, target: /run/inkjet/certs/router.pem }
      - { source: router.key, target: /run/inkjet/certs/router.key }
    ports:
      - "${INKJET_ROUTER_BIND:-127.0.0.1}:${INKJET_ROUTER_PORT:-7447}:7447"
    networks:
      - cluster
      - edge
    healthcheck:
      test: ["CMD", "inkjet-healthcheck", "listening", "7447"]
      interval: 3s
      timeout: 3s
      retries: 5
      start_period: 20s

  coordinator:
    <<: *service
    command: ["inkjet-coordinator"]
    environment:
      <<: *common-env
      INKJET_STATE_DIR: /var/lib/inkjet/state
    volumes:
      - jobs:/var/lib/inkjet/state
    secrets:
      - { source: ca.pem, target: /run/inkjet/certs/ca.pem }
      - { source: coordinator.pem, target: /run/inkjet/certs/coordinator.pem }
      - { source: coordinator.key, target: /run/inkjet/certs/coordinator.key }
    depends_on: [router]
    healthcheck: *client-healthcheck

  plant_sim:
    <<: *service
    command: ["inkjet-plant-sim"]
    environment:
      <<: *common-env
    volumes:
      - ${INKJET_PRINTER_DIR:-printer}:/srv/printer
    secrets:
      - { source: ca.pem, target: /run/inkjet/certs/ca.pem }
      - { source: plant-sim.pem, target: /run/inkjet/certs/plant-sim.pem }
      - { source: plant-sim.key, target: /run/inkjet/certs/plant-sim.key }
    depends_on: [router]
    healthcheck: *client-healthcheck

  region_worker:
    <<: *service
    command: ["inkjet-region-worker"]
    environment:
      <<: *common-env
    secrets:
      - { source: ca.pem, target: /run/inkjet/certs/ca.pem }
      - { source: worker.pem, target: /run/inkjet/certs/worker.pem }
      - { source: worker.key, target: /run/inkjet/certs/worker.key }
    depends_on: [router]
    healthcheck: *client-healthcheck

  dashboard:
    <<: *service
    command: ["inkjet-dashboard"]
    environment:
      <<: *common-env
      # every address inside its container, so the published port reaches it; the host
      # side is bound to INKJET_DASHBOARD_BIND
      INKJET_HTTP_HOST: 0.0.0.0
      INKJET_HTTP_PORT: "8443"
    secrets:
      - { source: ca.pem, target: /run/inkjet/certs/ca.pem }
      - { source: viewer.pem, target: /run/inkjet/certs/viewer.pem }
      - { source: viewer.key, target: /run/inkjet/certs/viewer.key }
    ports:
      - "${INKJET_DASHBOARD_BIND:-127.0.0.1}:${INKJET_DASHBOARD_PORT:-8443}:8443"
    networks:
      - cluster
      - edge
    depends_on: [router]
    healthcheck: *client-healthcheck

networks:
  # The services' own network: internal, so nothing in it can reach beyond the machine.
  cluster:
    internal: true
  # The second network of the router and the dashboard, only for their published ports.
  edge: {}

volumes:
  # The coordinator's job store (jobs, layers, prices, results): survives restarts and
  # `docker compose down`; `down -v` deletes it.
  jobs: {}
  # The printer bridge's folder (outbox and inbox) when INKJET_PRINTER_DIR names none.
  printer: {}

secrets:
  # Each service's certificate and key, and the CA's certificate (never its key), from
  # INKJET_CERTS_DIR; docker/stack.yaml makes them Swarm secrets of the same names.
  ca.pem: { file: "${INKJET_CERTS_DIR:-./.inkjet/certs}/ca.pem" }
  router.pem: { file: "${INKJET_CERTS_DIR:-./.inkjet/certs}/router.pem" }
  router.key: { file: "${INKJET_CERTS_DIR:-./.inkjet/certs}/router.key" }
  coordinator.pem: { file: "${INKJET_CERTS_DIR:-./.inkjet/certs}/coordinator.pem" }
  coordinator.key: { file: "${INKJET_CERTS_DIR:-./.inkjet/certs}/coordinator.key" }
  plant-sim.pem: { file: "${INKJET_CERTS_DIR:-./.inkjet/certs}/plant-sim.pem" }
  plant-sim.key: { file: "${INKJET_CERTS_DIR:-./.inkjet/certs}/plant-sim.key" }
  worker.pem: { file: "${INKJET_CERTS_DIR:-./.inkjet/certs}/worker.pem" }
  worker.key: { file: "${INKJET_CERTS_DIR:-./.inkjet/certs}/worker.key" }
  viewer.pem: { file: "${INKJET_CERTS_DIR:-./.inkjet/certs}/viewer.pem" }
  viewer.key: { file: "${INKJET_CERTS_DIR:-./.inkjet/certs}/viewer.key" }
