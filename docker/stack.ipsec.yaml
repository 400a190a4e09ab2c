# The cluster's overlay network IPsec-encrypted between nodes, on top of docker/stack.yaml:
#   docker stack deploy --resolve-image never -c compose.yaml -c docker/stack.yaml \
#       -c docker/stack.ipsec.yaml inkjet
# Only where every node's kernel has ESP (`zgrep CONFIG_INET_ESP= /proc/config.gz` or
# `modprobe esp4`); without it the nodes cannot reach each other on this network. Swarm
# replaces a network's whole entry, so compose.yaml's `internal` is repeated here.
networks:
  cluster:
    internal: true
    driver_opts:
      encrypted: ""
