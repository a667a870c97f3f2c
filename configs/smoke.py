"""A tiny config for tests and demos: the toy moving-square env, small networks, a few minutes on CPU."""

from lfa_jax.config import default_config


def get_config():
  c = default_config()
  c.env_name = "toy"
  # 32x32 frames keep every update cheap; the 12-pixel square still fits with room to move.
  c.env.image_size = 32
  c.net.latent_dim = 8
  c.net.channels = (16, 32, 32)
  c.net.hidden = 64
  c.net.compute_dtype = "float32"
  c.train.total_steps = 24_576
  c.train.pretrain_steps = 4_096
  c.train.pretrain_epochs = 8
  c.train.rep_batch = 64
  c.train.rep_every = 64
  c.train.policy_batch = 64
  c.train.num_envs = 8
  c.train.rollout_len = 64
  c.train.ppo_epochs = 4
  c.train.minibatch = 64
  c.train.replay_capacity = 8_192
  c.train.env_workers = 0
  c.eval.every = 8_192
  c.eval.episodes = 8
  c.eval.health_frames = 256
  c.log.checkpoint_every = 8_192
  c.log.tensorboard = False
  c.log.save_replay = True
  return c
