# inkjet-dmpc as a Docker Swarm stack: compose.yaml stays the one description of the
# services; this file adds only what Swarm alone reads (docs/deploy.md).
#
#   docker/stack.sh secrets .inkjet/certs     # once per set of certificates
#   docker node update --label-add inkjet.printer=true PRINTER_NODE
#   docker stack deploy --resolve-image never -c compose.yaml -c docker/stack.yaml inkjet
#
# (`make stack` runs docker/stack.sh secrets and deploy.) `--resolve-image never`: the image
# is loaded on each node (`docker load`), there is no registry to ask for its digest.
#
# What Swarm does not take from compose.yaml, and what stands for it here:
#   restart             "Ignoring unsupported options: restart": deploy.restart_policy here
#   security_opt        (no-new-privileges) not in Swarm 20.10, also reported as ignored; the
#                       services still run as uid 10001 with every capability dropped
#   depends_on          ignored: the services retry the router (INKJET_OPEN_ATTEMPTS)
#   the port's address  Swarm warns "ignoring IP-address": host mode publishes the router
#                       and the dashboard on every address of their node, so firewall them
#                       (docs/deploy.md)
#   secrets' files      the certificates are external Swarm secrets, made by docker/stack.sh
#   tmpfs               not read by Swarm 20.10: a tmpfs mount on /tmp instead
#
# Settings, besides compose.yaml's (environment of `docker stack deploy`):
#   INKJET_SECRETS   prefix of the secrets' names (default inkjet: inkjet-worker.pem, …);
#                    secrets cannot change, so new certificates get a new prefix
#   INKJET_WORKERS   region workers at deploy (default 3); `docker service scale` changes it
#
# compose.yaml's networks become overlay networks, `cluster` still internal. It is not
# IPsec-encrypted here: `encrypted` needs the kernel's ESP (CONFIG_INET_ESP), which not
# every host has (this project's test machine has none), and an encrypted overlay between
# nodes without it drops every packet. The links are mutual TLS in any case; where every
# node has ESP, add -c docker/stack.ipsec.yaml (INKJET_IPSEC=1 for docker/stack.sh).

x-restart: &restart
  # A task that ends (a wrong certificate exits 2; an unhealthy one is stopped and exits 0)
  # is started again after 5 s, at most 3 times in 2 minutes: then it stays Failed, with its
  # exit code in `docker service ps` and its reason in `docker service logs`, instead of a
  # loop that hides them. Not `on-failure`: a task that exits 0 would never be replaced.
  condition: any
  delay: 5s
  max_attempts: 3
  window: 2m

x-printer-host: &printer-host
  # The printer's host: the router (whose port is published there), the coordinator (whose
  # job store is a volume there) and the plant, which drives the printer.
  constraints:
    - node.labels.inkjet.printer == true

x-tmp: &tmp
  # compose.yaml's `tmpfs: [/tmp]` is not read by Swarm (the root filesystem stays read-only;
  # the compiled code's cache, shipped in the image, is put in /tmp): the same as a mount
  type: tmpfs
  target: /tmp

x-secret: &secret
  # Swarm's default is root:root 0444; the key is for the services' user alone.
  uid: "10001"
  gid: "10001"
  mode: 0400

services:
  router:
    volumes: [*tmp]
    ports:
      - target: 7447
        published: ${INKJET_ROUTER_PORT:-7447}
        protocol: tcp
        mode: host
    secrets:
      - { <<: *secret, source: ca.pem, target: /run/inkjet/certs/ca.pem }
      - { <<: *secret, source: router.pem, target: /run/inkjet/certs/router.pem }
      - { <<: *secret, source: router.key, target: /run/inkjet/certs/router.key }
    deploy:
      replicas: 1
      # `router` resolves to the task's own address, not to a virtual IP: a virtual IP needs
      # IPVS in the kernel, which not every host has, and one router needs no balancing
      endpoint_mode: dnsrr
      placement: *printer-host
      restart_policy: *restart

  coordinator:
    volumes: [*tmp]
    secrets:
      - { <<: *secret, source: ca.pem, target: /run/inkjet/certs/ca.pem }
      - { <<: *secret, source: coordinator.pem, target: /run/inkjet/certs/coordinator.pem }
      - { <<: *secret, source: coordinator.key, target: /run/inkjet/certs/coordinator.key }
    deploy:
      replicas: 1
      placement: *printer-host
      restart_policy: *restart
      # never two coordinators on one job store: the old one stops before the new starts
      update_config: { order: stop-first }

  plant_sim:
    volumes: [*tmp]
    secrets:
      - { <<: *secret, source: ca.pem, target: /run/inkjet/certs/ca.pem }
      - { <<: *secret, source: plant-sim.pem, target: /run/inkjet/certs/plant-sim.pem }
      - { <<: *secret, source: plant-sim.key, target: /run/inkjet/certs/plant-sim.key }
    deploy:
      replicas: 1
      placement: *printer-host
      restart_policy: *restart

  region_worker:
    volumes: [*tmp]
    secrets:
      - { <<: *secret, source: ca.pem, target: /run/inkjet/certs/ca.pem }
      - { <<: *secret, source: worker.pem, target: /run/inkjet/certs/worker.pem }
      - { <<: *secret, source: worker.key, target: /run/inkjet/certs/worker.key }
    deploy:
      replicas: ${INKJET_WORKERS:-3}
      restart_policy: *restart
      # A rolling upgrade: one worker at a time, the new one healthy before the old one
      # stops, so the cluster never has a worker fewer; the job reassigns the regions.
      update_config:
        parallelism: 1
        order: start-first
        failure_action: pause
      rollback_config:
        parallelism: 1
        order: start-first

  dashboard:
    volumes: [*tmp]
    ports:
      - target: 8443
        published: ${INKJET_DASHBOARD_PORT:-8443}
        protocol: tcp
        mode: host
    secrets:
      - { <<: *secret, source: ca.pem, target: /run/inkjet/certs/ca.pem }
      - { <<: *secret, source: viewer.pem, target: /run/inkjet/certs/viewer.pem }
      - { <<: *secret, source: viewer.key, target: /run/inkjet/certs/viewer.key }
    deploy:
      replicas: 1
      # beside the router, whose node is the one the lab's browsers already reach
      placement: *printer-host
      restart_policy: *restart

secrets:
  ca.pem: { external: true, name: "${INKJET_SECRETS:-inkjet}-ca.pem" }
  router.pem: { external: true, name: "${INKJET_SECRETS:-inkjet}-router.pem" }
  router.key: { external: true, name: "${INKJET_SECRETS:-inkjet}-router.key" }
  coordinator.pem: { external: true, name: "${INKJET_SECRETS:-inkjet}-coordinator.pem" }
  coordinator.key: { external: true, name: "${INKJET_SECRETS:-inkjet}-coordinator.key" }
  plant-sim.pem: { external: true, name: "${INKJET_SECRETS:-inkjet}-plant-sim.pem" }
  plant-sim.key: { external: true, name: "${INKJET_SECRETS:-inkjet}-plant-sim.key" }
  worker.pem: { external: true, name: "${INKJET_SECRETS:-inkjet}-worker.pem" }
  worker.key: { external: true, name: "${INKJET_SECRETS:-inkjet}-worker.key" }
  viewer.pem: { external: true, name: "${INKJET_SECRETS:-inkjet}-viewer.pem" }
  viewer.key: { external: true, name: "${INKJET_SECRETS:-inkjet}-viewer.key" }
