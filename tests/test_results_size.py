"""The tracked files under results/ stay under a size cap, so that a clone stays small.

The cap is the size after the latest archiving round (results/ARCHIVE.md), rounded up. The target
is 150 MB; the cap is lowered as runs are archived.
"""

import pathlib
import shutil
import subprocess

import pytest

ROOT = pathlib.Path(__file__).resolve().parent.parent
CAP_BYTES = 345_000_000  # target: 150_000_000


def tracked_bytes(repo: pathlib.Path, folder: str) -> int:
  """Sum of the sizes of the files git tracks under `repo/folder` that exist in the work tree."""
  out = subprocess.run(["git", "-C", str(repo), "ls-files", "-z", "--", folder], capture_output=True, check=True,
                       timeout=60).stdout
  paths = [repo / p for p in out.decode().split("\0") if p]
  return sum(p.stat().st_size for p in paths if p.is_file())


def _git_checkout(repo: pathlib.Path) -> bool:
  if shutil.which("git") is None:
    return False
  done = subprocess.run(["git", "-C", str(repo), "rev-parse", "--show-toplevel"], capture_output=True, text=True)
  return done.returncode == 0 and pathlib.Path(done.stdout.strip()).resolve() == repo.resolve()


def test_tracked_bytes_counts_tracked_files_only(tmp_path):
  if shutil.which("git") is None:
    pytest.skip("git is not installed")
  subprocess.run(["git", "init", "-q", str(tmp_path)], check=True)
  (tmp_path / "results" / "run").mkdir(parents=True)
  (tmp_path / "results" / "run" / "params").write_bytes(b"x" * 1000)
  (tmp_path / "results" / "small.json").write_bytes(b"y" * 24)
  (tmp_path / "other.txt").write_bytes(b"z" * 500)
  subprocess.run(["git", "-C", str(tmp_path), "add", "results", "other.txt"], check=True)
  (tmp_path / "results" / "untracked.bin").write_bytes(b"u" * 7000)  # never added: not counted
  assert tracked_bytes(tmp_path, "results") == 1024
  (tmp_path / "results" / "run" / "params").unlink()  # deleted in the work tree: no longer counted
  assert tracked_bytes(tmp_path, "results") == 24


def test_tracked_results_stay_under_the_cap():
  if not _git_checkout(ROOT):
    pytest.skip("not a git checkout: nothing is tracked")
  size = tracked_bytes(ROOT, "results")
  assert size > 0, "no tracked files under results/"
  assert size <= CAP_BYTES, (f"tracked files under results/ are {size / 1e6:.1f} MB, over the cap of "
                             f"{CAP_BYTES / 1e6:.0f} MB: archive superseded runs (results/ARCHIVE.md) instead of "
                             f"committing more")
