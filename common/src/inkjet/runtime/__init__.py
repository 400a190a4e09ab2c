"""What the services and the CLI share on the wire: protocol, sessions, inbox, lifecycle.

Also the client of the coordinator's API and the launcher of a local cluster. The services
themselves live in their own packages (``inkjet_coordinator``, ``inkjet_region_worker``,
``inkjet_plant_sim``, ``inkjet_router``); nothing here imports them. Every message is a
:mod:`inkjet.runtime.wire` frame of a kind in :data:`inkjet.runtime.messages.SPECS`, on a key
of :class:`inkjet.runtime.keys.Keys`; docs/protocol.md lists them all.
"""
