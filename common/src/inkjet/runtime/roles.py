"""The roles a certificate names: each service's, and ``client`` for the command line.

A certificate's common name is its role, which the router's access control reads
(:mod:`inkjet.runtime.access`); users are clients under a name of their own.
"""

SERVICES = ("router", "coordinator", "worker", "plant-sim", "viewer")
ROLES = (*SERVICES, "client")
