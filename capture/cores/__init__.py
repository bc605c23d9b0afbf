"""The cores of a live session: pure functions of (config, seed, ordered input messages) that return
output messages. Nodes wire them to the bus; replay feeds them the logged inputs. No clock, no bus, no
global random state in here."""
