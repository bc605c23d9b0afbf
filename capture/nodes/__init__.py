"""The nodes of a live session, each its own process: they wire a core to the bus and do nothing else.

Run one with ``python -m capture.nodes NAME --config SESSION.json``. Every node announces itself
(a Zenoh liveliness token) once its subscriptions are in place, stops on SIGINT/SIGTERM or at the
session's last episode, and publishes its per-topic counts on ``stats/<node>`` before it goes. A
payload that does not parse is counted and reported, and the node goes on.
"""
