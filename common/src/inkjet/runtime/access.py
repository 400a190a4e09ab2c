"""Least privilege at the router: what each role's certificate may send and receive.

Zenoh's access control (``access_control`` in a router's configuration) matches a link to a
subject by its TLS certificate's common name, and filters every message on it: *ingress*
is what the link sends into the router, *egress* what the router passes to it. A two-way
flow needs both: a subscription is ``declare_subscriber`` in and ``put`` out; a query is
``query`` in at the asker and out at the answerer, its ``reply`` the other way round.
Everything else is denied, and denied messages vanish silently, so the tests check each
grant by behaviour. A peer-mode worker applies the same rules to the links peers open to it.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from inkjet.runtime.certs import check_user
from inkjet.runtime.keys import ADMIN, DEFAULT_USER, Keys
from inkjet.runtime.messages import Kind

Grant = tuple[str, str, list[str]]  # (flow, message, key expressions)


def grants(keys: Keys, users: Sequence[str] = (DEFAULT_USER,)) -> dict[str, list[Grant]]:
    """Per role or user (certificate common name), what it may do; nothing else passes.

    Each user asks the API under its own name only, so the coordinator can tell who asked;
    the admin asks under any.
    """
    ns = keys.ns
    layer = f"{ns}/job/*/layer/*"
    to_workers = [f"{ns}/assign/*", f"{layer}/start/*", f"{layer}/step"]
    halos = [keys.layer_key(Kind.GRADIENT, "*")]
    to_coordinator = [f"{ns}/job/*/ready/*", f"{layer}/sums/*", f"{layer}/final/*"]
    api, plant = keys.coordinator_api("*", "*"), keys.plant_print
    progress = keys.progress()
    alive = [keys.coordinator_alive, keys.workers_alive, keys.plant_alive]
    liveliness = [("ingress", "declare_liveliness_subscriber", alive),
                  ("ingress", "liveliness_query", alive),
                  ("egress", "liveliness_token", alive),
                  ("egress", "reply", alive)]  # fmt: skip

    def client(own_api: str) -> list[Grant]:
        return [
            ("ingress", "query", [own_api]),
            ("egress", "reply", [own_api]),
            ("ingress", "declare_subscriber", [progress]),
            ("egress", "put", [progress]),
            *liveliness,
        ]

    roles: dict[str, list[Grant]] = {
        "coordinator": [
            ("ingress", "put", [*to_workers, progress]),
            ("ingress", "declare_subscriber", to_coordinator),
            ("egress", "put", to_coordinator),
            ("ingress", "declare_queryable", [api]),
            ("egress", "query", [api]),
            ("ingress", "reply", [api]),
            ("ingress", "query", [plant]),
            ("egress", "reply", [plant]),
            ("ingress", "liveliness_token", [keys.coordinator_alive]),
            *liveliness,
        ],
        "worker": [
            ("ingress", "declare_subscriber", [*to_workers, *halos]),
            ("egress", "declare_subscriber", halos),  # a peer tells its peers what it reads
            ("egress", "put", [*to_workers, *halos]),
            ("ingress", "put", [*halos, *to_coordinator]),
            ("ingress", "liveliness_token", [keys.workers_alive]),
            ("egress", "liveliness_token", [keys.workers_alive]),  # peers see each other
        ],
        "plant-sim": [
            ("ingress", "declare_queryable", [plant]),
            ("egress", "query", [plant]),
            ("ingress", "reply", [plant]),
            ("ingress", "liveliness_token", [keys.plant_alive]),
        ],
    }
    roles["viewer"] = viewer(keys, progress, liveliness)
    for user in dict.fromkeys(users):
        roles[check_user(user)] = client(keys.coordinator_api(user, "*"))
    roles[ADMIN] = client(api)
    return roles


VIEWER_ACTIONS = ("jobs", "status", "preview", "workers", "cancel", "result")
"""What the dashboard asks on a browser's user's behalf: reading (a result too, which it
hands to that user's browser), and cancelling; never ``submit``."""


def viewer(keys: Keys, progress: str, liveliness: list[Grant]) -> list[Grant]:
    """The dashboard's role: it reads what it shows and the results it hands on, and
    cancels, for the user it names.

    It asks under any user's name (``{ns}/coordinator/api/*/{action}``), as the admin may,
    because it acts for the browser whose certificate it checked; the coordinator then
    applies that user's ownership, so the dashboard sees no more than the user would.
    """
    api = [keys.coordinator_api("*", action) for action in VIEWER_ACTIONS]
    return [
        ("ingress", "query", api),
        ("egress", "reply", api),
        ("ingress", "declare_subscriber", [progress]),
        ("egress", "put", [progress]),
        *liveliness,
    ]


MESSAGES = (
    "put", "delete", "declare_subscriber", "query", "declare_queryable", "reply",
    "liveliness_token", "declare_liveliness_subscriber", "liveliness_query",
)  # fmt: skip


def access_control(
    keys: Keys, users: Sequence[str] = (DEFAULT_USER,), peer: bool = False
) -> dict[str, Any]:
    """The ``access_control`` section granting each role and user exactly :func:`grants`.

    ``peer``: for a peer's own session, whose link to the router must carry everything the
    router lets through (the router filters it already).
    """
    rules, subjects, policies = [], [], []
    granted_to = grants(keys, users)
    if peer:
        everything = [
            (flow, m, [f"{keys.ns}/**"]) for flow in ("ingress", "egress") for m in MESSAGES
        ]
        granted_to = {"router": everything, **granted_to}
    for role, granted in granted_to.items():
        ids = []
        for number, (flow, message, key_exprs) in enumerate(granted):
            ids.append(f"{role}-{number}")
            rules.append(
                {
                    "id": ids[-1],
                    "permission": "allow",
                    "flows": [flow],
                    "messages": [message],
                    "key_exprs": key_exprs,
                }
            )
        subjects.append({"id": role, "cert_common_names": [role]})
        policies.append({"id": f"{role}-policy", "rules": ids, "subjects": [role]})
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": rules,
        "subjects": subjects,
        "policies": policies,
    }
