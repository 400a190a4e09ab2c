"""The distributed runtime: DMPC regions, coordinator and plant as Zenoh services.

Every message is a :mod:`inkjet.runtime.protocol` envelope on a key expression of
:class:`inkjet.runtime.protocol.Keys`; docs/protocol.md lists them all.
"""
