"""Shipped policy checkpoints (package data): ``NAME.pt`` (``agents.checkpoint`` format) and
``NAME.json`` (provenance: command, git commit, seed, training metrics, evaluation figures).

List them with ``agents.checkpoint.shipped_policies()`` or ``swarmguard policies``; load one
with ``agents.checkpoint.load_policy("NAME")``. ``python -m agents.shipped.build`` trains and
evaluates them again (see docs/learning.md).
"""
