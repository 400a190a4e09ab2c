# Region workers that join an inkjet-dmpc cluster from outside its compose project: another
# machine, or another project on this one. They have a network of their own and reach the
# cluster only through the router's published endpoint (docs/containers.md).
#
#   INKJET_CONNECT=tls/printer-host.example:7447 INKJET_CERTS_DIR=./worker-certs \
#       docker compose -f docker/compose.remote.yaml -p inkjet-remote up -d --scale region_worker=4
#
# INKJET_CERTS_DIR holds ca.pem, worker.pem and worker.key, issued for this host by
# `inkjet cluster certs DIR --issue worker --out ./worker-certs --owner 10001` where the
# cluster's CA is (docs/security.md); the router's certificate must name printer-host.example.
# On the same machine, point them at the host: tls/host.docker.internal:PORT, with the main
# project's INKJET_ROUTER_BIND set to an address containers can reach (the docker0 address,
# e.g. 172.17.0.1, or 0.0.0.0), since a port published on 127.0.0.1 is only the host's.

services:
  region_worker:
    image: ${INKJET_IMAGE:-inkjet-dmpc:latest}
    command: ["inkjet-region-worker"]
    environment:
      INKJET_CONNECT: ${INKJET_CONNECT:-tls/host.docker.internal:7447}
      INKJET_CERTS: /run/inkjet/certs
      INKJET_SHARED_MEMORY: "false"
      INKJET_NAMESPACE: ${INKJET_NAMESPACE:-inkjet}
      INKJET_LOG_LEVEL: ${INKJET_LOG_LEVEL:-INFO}
      INKJET_LEASE_MS: ${INKJET_LEASE_MS:-3000}
      INKJET_OPEN_ATTEMPTS: "60"
    volumes:
      - ${INKJET_CERTS_DIR:-./worker-certs}/ca.pem:/run/inkjet/certs/ca.pem:ro
      - ${INKJET_CERTS_DIR:-./worker-certs}/worker.pem:/run/inkjet/certs/worker.pem:ro
      - ${INKJET_CERTS_DIR:-./worker-certs}/worker.key:/run/inkjet/certs/worker.key:ro
    extra_hosts:
      - "host.docker.internal:host-gateway"
    restart: unless-stopped
    stop_grace_period: 15s
    read_only: true
    tmpfs:
      - /tmp
    cap_drop:
      - ALL
    security_opt:
      - no-new-privileges:true
    networks:
      - remote
    healthcheck:
      test: ["CMD", "inkjet-healthcheck", "connected"]
      interval: 5s
      timeout: 3s
      retries: 3
      start_period: 30s

networks:
  # Not the cluster's network: this project's own bridge, with a route to the host only.
  remote: {}
