"""Repertoire evolution: MAP-Elites over the final (dx, dy) of a policy (pyribs)."""
