"""Simulators other than the embedded one: SUMO through libsumo (`sumo.py`, networks built from
the scenario's road map in `network.py`; a user's network and demand in `routes.py`, its road map
read by `netmap.py`). Each backend env has the batched env's contract at
B = 1 and reuses its observation, sensing, shield, reward and cost code on the states it reads
back."""

BACKENDS = ("embedded", "sumo")
"""Values of `safecav evaluate --backend`."""
