"""The SAPIEN twin of the JAKA Zu3 cell (may import numpy, sapien and planning).

Importing the package loads nothing: ``twin.obstacle`` and the other SAPIEN-free modules stay cheap
for the CLI and ``twincell.spec``; ``twin.cell`` is where SAPIEN comes in.
"""
