"""A uint8 replay buffer of within-episode transition pairs (s_t, a_t, s_{t+1}).

The representation update of Stage 2 and the pre-training epochs of Stage 1
(the training procedure) train the VAE and the latent predictor on pairs of
consecutive observations. The buffer keeps one ring per environment stream, so
the successor of a stored step is the next slot of the same ring, and a pair
is valid only when that successor is not the first step of a new episode.

Layout: `obs` u8[N, S, *obs_shape], `actions` [N, S, *action_shape] and
`is_first` bool[N, S], where N is the number of streams (environments) and
S = capacity // N the slots per stream. All streams advance together, since
`add` always receives every stream, so one write position serves them all.

Pairs that cross an episode end are never formed. With autoreset the step after
an episode end is the reset observation (is_first=True), so the final
transition of each episode (into the true final observation, which the actor
does not store here) is not in the buffer: one pair per episode is lost, and
no pair straddles two episodes.

Sequences (variant rnn_pred, truncated BPTT). `sample_sequences` and
`iterate_sequence_epoch` return windows of L+1 consecutive stored steps of one
stream, in chronological order (a window never wraps past the write position
into older data), with mask[j] = 1 where steps j and j+1 form a pair of the
same episode. A window may cross episode ends; the mask marks where, and the
LSTM loss resets its carry there (`lfa_jax.rl.losses.sequence_prediction_loss`).

Memory: 96x96x1 uint8 observations at the default capacity of 100,000 take
96 * 96 * 100_000 bytes = 0.92 GB (CarRacing's 96x96x3: 2.76 GB), plus 4 bytes
per transition and action dimension and 2 bytes of flags; see `nbytes`.
"""

from __future__ import annotations

from typing import Iterator, Mapping, Optional, Sequence, Tuple

import numpy as np

Batch = Tuple[np.ndarray, np.ndarray, np.ndarray]
SequenceBatch = Tuple[np.ndarray, np.ndarray, np.ndarray]  # obs [B, L+1, ...], actions [B, L, ...], mask f32 [B, L]


def _check_dtype_kind(name: str, array: np.ndarray, expected: np.dtype) -> None:
  if np.dtype(expected).kind == "f" and array.dtype.kind != "f":
    raise TypeError(f"{name} must be floating point (continuous actions), got {array.dtype}")
  if np.dtype(expected).kind in "iu" and array.dtype.kind not in "iu":
    raise TypeError(f"{name} must be integer (discrete actions), got {array.dtype}")


class ReplayBuffer:
  """Ring buffer of `capacity` transitions, stored per environment stream.

  Storage is allocated on the first `add` (shapes come from the data) unless
  `num_streams`, `obs_shape`, `action_shape` and `action_dtype` are all given.
  Continuous actions are stored as float32, discrete ones as int32.
  """

  def __init__(self, capacity: int = 100_000, *, num_streams: Optional[int] = None,
               obs_shape: Optional[Sequence[int]] = None,
               action_shape: Optional[Sequence[int]] = None,
               action_dtype=None):
    if capacity < 2:
      raise ValueError(f"capacity must be at least 2 transitions, got {capacity}")
    self.capacity = int(capacity)
    self._obs = None  # u8[N, S, *obs_shape]
    self._actions = None  # [N, S, *action_shape]
    self._is_first = None  # bool[N, S]
    self._valid = None  # bool[N, S]: slot s and its successor (s + 1) % S form a pair.
    self._head = 0  # next slot to write, shared by all streams
    self._size = 0  # filled slots per stream
    self._valid_index = None  # cached flat indices of valid pairs
    spec = (num_streams, obs_shape, action_shape, action_dtype)
    if all(x is not None for x in spec):
      self._allocate(int(num_streams), tuple(obs_shape), tuple(action_shape), np.dtype(action_dtype))
    elif any(x is not None for x in spec):
      raise ValueError("give all of num_streams, obs_shape, action_shape, action_dtype or none of them")

  # -- storage -----------------------------------------------------------------

  def _allocate(self, num_streams: int, obs_shape: Tuple[int, ...],
                action_shape: Tuple[int, ...], action_dtype: np.dtype) -> None:
    slots = self.capacity // num_streams
    if slots < 2:
      raise ValueError(
          f"capacity {self.capacity} leaves {slots} slot(s) per stream for {num_streams} streams; "
          "need at least 2 (capacity >= 2 * num_streams)")
    action_dtype = np.dtype(np.float32 if action_dtype.kind == "f" else np.int32)
    # np.zeros maps pages lazily, so an unused capacity costs no resident memory.
    self._obs = np.zeros((num_streams, slots, *obs_shape), np.uint8)
    self._actions = np.zeros((num_streams, slots, *action_shape), action_dtype)
    self._is_first = np.zeros((num_streams, slots), bool)
    self._valid = np.zeros((num_streams, slots), bool)
    self._head = 0
    self._size = 0
    self._valid_index = None

  @property
  def allocated(self) -> bool:
    return self._obs is not None

  @property
  def num_streams(self) -> int:
    return 0 if self._obs is None else self._obs.shape[0]

  @property
  def slots_per_stream(self) -> int:
    return 0 if self._obs is None else self._obs.shape[1]

  @property
  def obs_shape(self) -> Tuple[int, ...]:
    return () if self._obs is None else self._obs.shape[2:]

  @property
  def nbytes(self) -> int:
    """Bytes held by the storage arrays (0 before allocation)."""
    if self._obs is None:
      return 0
    return sum(a.nbytes for a in (self._obs, self._actions, self._is_first, self._valid))

  def __len__(self) -> int:
    """Stored transitions over all streams."""
    return self._size * self.num_streams

  @property
  def num_valid_pairs(self) -> int:
    """Stored (s_t, a_t, s_{t+1}) pairs with both steps in one episode."""
    return int(self._valid_indices().size)

  def clear(self) -> None:
    if self._obs is not None:
      self._is_first[:] = False
      self._valid[:] = False
    self._head = 0
    self._size = 0
    self._valid_index = None

  # -- writing -----------------------------------------------------------------

  def _check_add(self, obs: np.ndarray, actions: np.ndarray, is_first: np.ndarray) -> None:
    if not isinstance(obs, np.ndarray) or obs.dtype != np.uint8:
      raise TypeError(f"obs must be a uint8 numpy array [T, N, ...], got {getattr(obs, 'dtype', type(obs))}")
    if obs.ndim < 2:
      raise ValueError(f"obs must be [T, N, *obs_shape], got shape {obs.shape}")
    t, n = obs.shape[:2]
    if actions.shape[:2] != (t, n):
      raise ValueError(f"actions must be [T, N, ...] = [{t}, {n}, ...] like obs, got {actions.shape}")
    if is_first.dtype != bool or is_first.shape != (t, n):
      raise ValueError(f"is_first must be bool[{t}, {n}], got {is_first.dtype}{list(is_first.shape)}")
    if self._obs is None:
      return
    if n != self.num_streams:
      raise ValueError(f"this buffer holds {self.num_streams} streams, got data for {n}")
    if obs.shape[2:] != self.obs_shape:
      raise ValueError(f"obs shape per step must be {self.obs_shape}, got {obs.shape[2:]}")
    if actions.shape[2:] != self._actions.shape[2:]:
      raise ValueError(f"action shape per step must be {self._actions.shape[2:]}, got {actions.shape[2:]}")
    _check_dtype_kind("actions", actions, self._actions.dtype)

  def add(self, obs: np.ndarray, actions: np.ndarray, is_first: np.ndarray) -> None:
    """Appends T steps of every stream.

    Args:
      obs: u8[T, N, *obs_shape], the observation at step t (before acting).
      actions: [T, N, *action_shape], the action taken at obs[t] (float or int).
      is_first: bool[T, N], obs[t] is the first observation of an episode.
        The pair (obs[t-1], obs[t]) is formed only where is_first[t] is False;
        steps continue the previous `add` of the same stream.
    """
    actions = np.asarray(actions)
    is_first = np.asarray(is_first)
    self._check_add(obs, actions, is_first)
    if self._obs is None:
      self._allocate(obs.shape[1], obs.shape[2:], actions.shape[2:], actions.dtype)
    slots = self.slots_per_stream
    if obs.shape[0] > slots:  # only the newest `slots` steps survive
      obs, actions, is_first = obs[-slots:], actions[-slots:], is_first[-slots:]
    t = obs.shape[0]
    if t == 0:
      return
    idx = (self._head + np.arange(t)) % slots
    prev = (idx - 1) % slots
    self._obs[:, idx] = obs.swapaxes(0, 1)
    self._actions[:, idx] = actions.swapaxes(0, 1)
    self._is_first[:, idx] = is_first.T
    if self._size > 0:  # pair (previous newest, first new step)
      self._valid[:, prev[0]] = ~is_first[0]
    self._valid[:, prev[1:]] = ~is_first[1:].T
    self._valid[:, idx[-1]] = False  # the newest step has no successor yet
    self._head = int((idx[-1] + 1) % slots)
    self._size = min(self._size + t, slots)
    self._valid_index = None

  # -- reading -----------------------------------------------------------------

  def _valid_indices(self) -> np.ndarray:
    """Flat indices n * S + s of valid pairs, cached until the next add."""
    if self._valid_index is None:
      self._valid_index = (np.zeros(0, np.int64) if self._valid is None
                           else np.flatnonzero(self._valid))
    return self._valid_index

  def _gather(self, flat: np.ndarray) -> Batch:
    stream, slot = np.divmod(flat, self.slots_per_stream)
    succ = (slot + 1) % self.slots_per_stream
    return self._obs[stream, slot], self._actions[stream, slot], self._obs[stream, succ]

  def sample(self, rng: np.random.Generator, batch: int) -> Batch:
    """Draws `batch` pairs uniformly (with replacement) over all valid pairs.

    Returns:
      obs_t u8[B, *obs_shape], action_t [B, *action_shape], obs_tp1 u8[B, *obs_shape],
      where obs_tp1 is the successor of obs_t in the same episode.
    """
    if not isinstance(rng, np.random.Generator):
      raise TypeError(f"rng must be a numpy Generator, got {type(rng)}")
    valid = self._valid_indices()
    if valid.size == 0:
      raise ValueError("the replay buffer holds no valid pairs yet")
    return self._gather(valid[rng.integers(valid.size, size=int(batch))])

  def iterate_epoch(self, rng: np.random.Generator, batch: int,
                    drop_last: bool = True) -> Iterator[Batch]:
    """Yields shuffled batches that visit every valid pair once.

    The pairs are those present when the epoch starts. With drop_last the
    final partial batch (num_valid_pairs % batch pairs) is skipped, so every
    batch has exactly `batch` pairs and a jitted update does not recompile.
    """
    if not isinstance(rng, np.random.Generator):
      raise TypeError(f"rng must be a numpy Generator, got {type(rng)}")
    order = rng.permutation(self._valid_indices())
    stop = (order.size // batch) * batch if drop_last else order.size
    for start in range(0, stop, batch):
      yield self._gather(order[start:start + batch])

  # -- sequences (rnn_pred) ----------------------------------------------------

  def _check_length(self, length: int) -> None:
    if length < 1:
      raise ValueError(f"sequence length must be >= 1, got {length}")
    if self._size < length + 1:
      raise ValueError(f"sequences of {length} transitions need {length + 1} stored steps per stream; "
                       f"the buffer holds {self._size}")

  def _gather_sequences(self, stream: np.ndarray, start: np.ndarray, length: int) -> SequenceBatch:
    """Windows of `length` + 1 steps from chronological position `start` (0 = oldest stored) of `stream`."""
    slots = self.slots_per_stream
    pos = (self._head - self._size + start[:, None] + np.arange(length + 1)) % slots  # [B, L+1]
    rows = stream[:, None]
    mask = self._valid[rows, pos[:, :-1]].astype(np.float32)
    return self._obs[rows, pos], self._actions[rows, pos[:, :-1]], mask

  def sample_sequences(self, rng: np.random.Generator, batch: int, length: int) -> SequenceBatch:
    """Draws `batch` windows of `length` transitions uniformly (with replacement) over streams and starts.

    Returns:
      obs u8[B, L+1, *obs_shape], actions [B, L, *action_shape] (action j is taken at obs j),
      mask f32[B, L]: 1 where obs j+1 is the successor of obs j in the same episode.
    """
    if not isinstance(rng, np.random.Generator):
      raise TypeError(f"rng must be a numpy Generator, got {type(rng)}")
    self._check_length(length)
    stream = rng.integers(self.num_streams, size=int(batch))
    start = rng.integers(self._size - length, size=int(batch))
    return self._gather_sequences(stream, start, length)

  def iterate_sequence_epoch(self, rng: np.random.Generator, batch: int, length: int) -> Iterator[SequenceBatch]:
    """Yields shuffled batches of non-overlapping windows that cover the stored steps once.

    Each stream is cut into consecutive windows of `length` transitions from a random
    offset in [0, length), so every transition but those before the offset and after the
    last full window is visited once. Batches have exactly `batch` windows (the rest is
    dropped), so a jitted update does not recompile.
    """
    if not isinstance(rng, np.random.Generator):
      raise TypeError(f"rng must be a numpy Generator, got {type(rng)}")
    self._check_length(length)
    offset = int(rng.integers(length))
    starts = np.arange(offset, self._size - length, length)
    stream, start = (a.ravel() for a in np.meshgrid(np.arange(self.num_streams), starts, indexing="ij"))
    order = rng.permutation(stream.size)
    for i in range(0, (order.size // batch) * batch, batch):
      pick = order[i:i + batch]
      yield self._gather_sequences(stream[pick], start[pick], length)

  # -- checkpointing -----------------------------------------------------------

  def state_dict(self) -> Mapping[str, np.ndarray]:
    """The stored steps in chronological order (oldest first), as numpy arrays.

    Returns obs u8[N, L, ...], actions [N, L, ...], is_first bool[N, L] with
    L = len(self) // N, and capacity. Validity of pairs follows from is_first.
    """
    if self._obs is None:
      return {"capacity": np.asarray(self.capacity)}
    order = (self._head - self._size + np.arange(self._size)) % self.slots_per_stream
    return {
        "capacity": np.asarray(self.capacity),
        "obs": self._obs[:, order],
        "actions": self._actions[:, order],
        "is_first": self._is_first[:, order],
    }

  def load_state_dict(self, state: Mapping[str, np.ndarray]) -> None:
    """Replaces the contents with `state` (from `state_dict`).

    The buffer keeps its own capacity; if `state` holds more steps than fit,
    the newest ones are kept.
    """
    self.clear()
    if "obs" not in state:
      return
    obs, actions, is_first = (np.asarray(state[k]) for k in ("obs", "actions", "is_first"))
    if self._obs is not None and obs.shape[0] != self.num_streams:
      self._obs = None  # stream count changed: reallocate from the data
    self.add(obs.swapaxes(0, 1), actions.swapaxes(0, 1), is_first.swapaxes(0, 1))
