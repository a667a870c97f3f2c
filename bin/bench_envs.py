"""Raw single-env steps/s under uniformly random actions.

  python bin/bench_envs.py [--envs takecover defendline carracing toy] [--seconds 3]

Each agent step includes preprocessing (grayscale, resize) and frame skip at the
environment's default unless --frame_skip is given. Episodes reset inside the
timed loop, as they would while acting.
"""

import argparse
import sys
import time

from lfa_jax import envs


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


def main(argv=None):
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument("--envs", nargs="+", default=["takecover", "defendline", "carracing", "toy"])
  parser.add_argument("--seconds", type=float, default=3.0, help="time per environment")
  parser.add_argument("--frame_skip", type=int, default=0, help="0 = each env's default")
  parser.add_argument("--seed", type=int, default=0)
  args = parser.parse_args(argv)
  print("$ python " + " ".join(sys.argv))
  from lfa_jax import hardware
  print("\n".join(hardware.header_lines()))
  for name in args.envs:
    options = {} if name == "toy" else {"frame_skip": args.frame_skip}
    rate, episodes = steps_per_second(name, args.seconds, args.seed, **options)
    skip = envs.env_info(name, **options).frame_skip
    print(f"{name:12s} frame_skip={skip}  {rate:9.0f} steps/s  ({episodes} episodes ended)")


if __name__ == "__main__":
  main()
