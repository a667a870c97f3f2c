"""LFA's representation health is `lfa_jax.agents.lfa_health`; the names below stay importable from here."""

from lfa_jax.agents.lfa_health import collect_frames, health_seeds, held_out_for  # noqa: F401
