#!/usr/bin/env python
"""How well a saved LFA agent's reconstruction draws the bright pixels of its held-out frames.

  python scripts/bright_pixels.py results/takecover/vs_ppo_stack/final/joint/s0 [--threshold 0.7] [--small 40]

On Take Cover the fireballs are the bright pixels: a frame with fewer than --small of them holds
distant, small fireballs; one with more, a fireball close up. For both kinds of frame it prints
the share of frames, and the bright pixels' mean value in the frame, in the reconstruction at
z = mu and in the mean frame, on the held-out random-policy frames `bin/health.py` uses.
"""

import argparse

import jax.numpy as jnp
import numpy as np

from lfa_jax.agents import lfa_health as health
from lfa_jax.nets import networks as nets
from lfa_jax import agents
from lfa_jax.run import export


def main() -> None:
  parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
  parser.add_argument("workdir", help="training workdir, pack or exported folder of an LFA agent")
  parser.add_argument("--frames", type=int, default=1024)
  parser.add_argument("--threshold", type=float, default=0.7, help="a pixel above this, on [0, 1], is bright")
  parser.add_argument("--small", type=int, default=40, help="frames with fewer bright pixels hold small ones")
  args = parser.parse_args()
  agent = export.load_agent(agents, args.workdir)
  held = health.held_out_for(agent.config, args.frames)
  x = held.obs.astype(np.float32) / 255.0
  mean = np.broadcast_to(x.mean(0, keepdims=True), x.shape)
  rec = np.concatenate([np.asarray(nets.decode(agent.params, nets.encode(agent.params, jnp.asarray(held.obs[s]))[0]))
                        for s in (slice(i, i + 128) for i in range(0, len(x), 128))])
  bright = x > args.threshold
  count = bright.reshape(len(x), -1).sum(1)
  print(f"{args.workdir}: {len(x)} held-out frames of {agent.config.env_name}, {x.shape[1]}x{x.shape[2]}; "
        f"bright = above {args.threshold}")
  for name, frames in ((f"1 to {args.small - 1} bright pixels", (count > 0) & (count < args.small)),
                       (f"{args.small} or more bright pixels", count >= args.small)):
    m = bright & frames[:, None, None, None]
    if not m.any():
      print(f"  frames with {name}: none")
      continue
    print(f"  frames with {name}: {frames.mean():.1%}; at those pixels the frame {x[m].mean():.3f}, "
          f"the reconstruction {rec[m].mean():.3f}, the mean frame {mean[m].mean():.3f}")


if __name__ == "__main__":
  main()
