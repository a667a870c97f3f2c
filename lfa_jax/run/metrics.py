"""Training logs: `metrics.jsonl` (one JSON object a line) and, optionally, TensorBoard."""

from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import Any, Mapping, Optional

import numpy as np

METRICS_FILE = "metrics.jsonl"


def _scalar(v: Any):
  v = np.asarray(v)
  if v.size != 1:
    return None
  v = v.item()
  if isinstance(v, float) and not math.isfinite(v):
    return str(v)
  return v


def read_metrics(path: str | os.PathLike) -> list[dict]:
  """All records of a metrics.jsonl (a workdir or the file itself); a torn last line is skipped."""
  path = Path(path)
  if path.is_dir():
    path = path / METRICS_FILE
  records = []
  if not path.exists():
    return records
  for line in path.read_text().splitlines():
    try:
      records.append(json.loads(line))
    except json.JSONDecodeError:
      continue
  return records


class MetricsWriter:
  """Appends `{"step": ..., **scalars}` records; on resume, cuts the log back to the checkpoint.

  `count` is the number of records in the file. The loop saves it with each checkpoint
  and passes it back as `resume_records`: the log then keeps exactly its first
  `resume_records` records, whatever their steps (Stage 1's pre-training records all
  share one env step). Checkpoints without the count fall back to `resume_step`: records
  past that env step are dropped.
  """

  def __init__(self, workdir: str | os.PathLike, tensorboard: bool = True, resume_step: Optional[int] = None,
               resume_records: Optional[int] = None):
    self.path = Path(workdir) / METRICS_FILE
    self.path.parent.mkdir(parents=True, exist_ok=True)
    if resume_records is not None:
      self.count = self._truncate_to(int(resume_records))
    elif resume_step is not None:
      self.count = self._truncate_after(resume_step)
    else:
      self.count = 0
      if self.path.exists():
        self.path.unlink()  # a fresh run in a workdir without checkpoints starts a fresh log
    self._file = open(self.path, "a")
    self._tb = None
    if tensorboard:
      from tensorboardX import SummaryWriter
      self._tb = SummaryWriter(str(Path(workdir) / "tb"))

  def _rewrite(self, kept: list) -> int:
    tmp = self.path.with_suffix(".jsonl.tmp")
    tmp.write_text("".join(json.dumps(r) + "\n" for r in kept))
    os.replace(tmp, self.path)
    return len(kept)

  def _truncate_after(self, step: int) -> int:
    return self._rewrite([r for r in read_metrics(self.path) if r.get("step", 0) <= step])

  def _truncate_to(self, records: int) -> int:
    return self._rewrite(read_metrics(self.path)[:records])

  def write(self, step: int, scalars: Mapping[str, Any]) -> None:
    record = {"step": int(step)}
    for k, v in scalars.items():
      s = _scalar(v)
      if s is not None:
        record[k] = s
    self._file.write(json.dumps(record) + "\n")
    self._file.flush()
    self.count += 1
    if self._tb is not None:
      for k, v in record.items():
        if k != "step" and isinstance(v, (int, float)):
          self._tb.add_scalar(k, v, int(step))

  def close(self) -> None:
    self._file.close()
    if self._tb is not None:
      self._tb.close()
