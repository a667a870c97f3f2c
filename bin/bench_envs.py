"""Raw single-env steps/s under uniformly random actions.

  python bin/bench_envs.py [--envs takecover,defendline,carracing,toy] [--seconds 3]

Each agent step includes preprocessing (grayscale, resize) and frame skip at the
environment's default unless --frame_skip is given. Episodes reset inside the
timed loop, as they would while acting.
"""

import sys
import time

from absl import app, flags

from lfa_jax import cli, envs

_ENVS = flags.DEFINE_list("envs", ["takecover", "defendline", "carracing", "toy"], "Environments, comma-separated.")
_SECONDS = flags.DEFINE_float("seconds", 3.0, "Time per environment.")
_FRAME_SKIP = flags.DEFINE_integer("frame_skip", 0, "0 = each env's default.")
_SEED = flags.DEFINE_integer("seed", 0, "Env seed.")


def steps_per_second(name: str, seconds: float, seed: int, **options) -> tuple[float, int]:
  """Runs `name` for about `seconds`; returns (agent steps/s, episodes ended)."""
  env = envs.make_env(name, seed, **options)
  env.reset()
  steps = episodes = 0
  start = time.perf_counter()
  while time.perf_counter() - start < seconds:
    for _ in range(50):
      _, _, terminated, truncated, _ = env.step(env.action_space.sample())
      steps += 1
      if terminated or truncated:
        episodes += 1
        env.reset()
  rate = steps / (time.perf_counter() - start)
  env.close()
  return rate, episodes


def measure(names, seconds: float, frame_skip: int, seed: int) -> None:
  """Prints each environment's steps/s (module docstring)."""
  print("$ python " + " ".join(sys.argv))
  from lfa_jax import hardware
  print("\n".join(hardware.header_lines()))
  for name in names:
    options = {} if name == "toy" else {"frame_skip": frame_skip}
    rate, episodes = steps_per_second(name, seconds, seed, **options)
    skip = envs.env_info(name, **options).frame_skip
    print(f"{name:12s} frame_skip={skip}  {rate:9.0f} steps/s  ({episodes} episodes ended)")


def main(argv):
  if len(argv) > 1:
    raise app.UsageError(f"unexpected arguments: {argv[1:]}")
  measure(_ENVS.value, _SECONDS.value, _FRAME_SKIP.value, _SEED.value)
  return 0


if __name__ == "__main__":
  cli.run(main)
