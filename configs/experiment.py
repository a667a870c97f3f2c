"""Every experiment of this project, by preset spec: `--config configs/experiment.py:<spec>`.

  python bin/train.py --config configs/experiment.py:takecover,cpu --workdir runs/tc
  python bin/train.py --config configs/experiment.py:takecover,cpu,ppo_stack --workdir runs/tc_ppo_stack
  python bin/train.py --config configs/experiment.py:smoke --workdir runs/smoke --config.seed=42

ml_collections' config_flags passes the text after ':' to `get_config`; without it the spec is
'takecover'. A spec is comma-separated blocks, one environment (takecover, carracing,
defendline, smoke) plus at most one each of budget (cpu), algorithm (lfa, ppo_stack,
sac_stack) and LFA variant (joint, nodp, rnn_pred, fixedrep); `lfa_jax/presets.py` defines
them and says in which order they apply.

To define your own experiment, copy this file and change fields after the preset, e.g.

  def get_config(spec="carracing,cpu"):
    c = presets.get_config(spec)
    c.train.num_envs = 4
    c.loss.beta = 1.0
    return c

Every field is listed, with a comment, in `lfa_jax.config.default_config`; an unknown key or a
value out of range is an error when the config is loaded.
"""

from lfa_jax import presets


def get_config(spec="takecover"):
  return presets.get_config(spec)
