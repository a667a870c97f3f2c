"""The first-reset seeding every lfa_jax environment shares (`FirstResetSeed`)."""

from __future__ import annotations


class FirstResetSeed:
  """The seed of an env's resets: the constructor's `seed` for the first reset() that passes none.

  Any reset uses the constructor's seed up, so a later unseeded reset continues the stream
  of the last seed rather than replaying the game of the constructor's.
  """

  def __init__(self, seed: int | None):
    self._seed = seed

  def take(self, seed: int | None) -> int | None:
    """The seed that reset(seed=`seed`) seeds the env with."""
    if seed is None:
      seed = self._seed
    self._seed = None
    return seed
