"""Pictures of trained agents, as PNGs (bin/plot.py).

  curves   a metric over env steps, one line per workdir and, with several, their mean with a 95% t
           confidence band over workdirs at common steps
  rep      the representation-health figures (rep/*) over training
  grid     frames | reconstructions | predicted next frames of one deterministic episode
  latents  2-D PCA of the encoder means, coloured by return-to-go

`plot(kind, workdirs, out)` draws one of them; each workdir is a `lfa_jax.run.layout.Workdir` (or
its path, opened once there). A workdir without the metrics a figure needs is a ValueError.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

from lfa_jax.errors import MissingPathError, UsageError
from lfa_jax.run import layout

KINDS = ("curves", "grid", "latents", "rep")


def _pyplot():
  import matplotlib
  matplotlib.use("Agg")
  import matplotlib.pyplot as plt
  return plt


def seed_runs(workdirs) -> list[tuple[layout.Workdir, int]]:
  """(workdir, seed) of every seed of every workdir (`layout.Workdir`s, or paths to open)."""
  return [(wd, s) for wd in map(layout.Workdir.of, workdirs) for s in wd.seeds]


def _label(wd, seed, several: bool) -> str:
  return f"{wd} seed {seed}" if several and not wd.exported else str(wd)


def curves(workdirs, out, key="eval/return_mean", title=None):
  """One line per run (every seed of every workdir) of metric `key` over env steps; with several, their
  mean and a 95% t band."""
  from scipy import stats
  plt = _pyplot()
  series = []
  fig, ax = plt.subplots(figsize=(7, 4.2))
  runs = seed_runs(workdirs)
  for wd, seed in runs:
    recs = [r for r in wd.read_metrics(seed) if key in r]
    if not recs:
      print(f"warning: no '{key}' in {_label(wd, seed, True)}", file=sys.stderr)
      continue
    steps = np.array([r["step"] for r in recs])
    vals = np.array([float(r[key]) for r in recs])
    series.append((steps, vals))
    ax.plot(steps, vals, lw=1, alpha=0.45 if len(runs) > 1 else 1.0,
            label=_label(wd, seed, len(runs) > 1) if len(runs) <= 5 else None)
  if not series:
    raise UsageError(f"no workdir has metric '{key}'")
  if len(series) > 1:
    common = sorted(set.intersection(*[set(s.tolist()) for s, _ in series]))
    if common:
      grid = np.array([[v[list(s).index(c)] for c in common] for s, v in series])
      mean = grid.mean(0)
      sem = grid.std(0, ddof=1) / np.sqrt(len(series))
      half = stats.t.ppf(0.975, len(series) - 1) * sem
      ax.plot(common, mean, color="k", lw=2, label=f"mean of {len(series)}")
      ax.fill_between(common, mean - half, mean + half, color="k", alpha=0.15, label="95% CI")
  ax.set_xlabel("environment steps")
  ax.set_ylabel(key)
  ax.set_title(title or key)
  ax.grid(alpha=0.3)
  ax.legend(fontsize=7)
  fig.tight_layout()
  fig.savefig(out, dpi=120)
  plt.close(fig)
  print(f"wrote {out}")


REP_KEYS = ("rep/kl_total", "rep/active_units", "rep/gap_closed_mu", "rep/gap_closed_sample", "rep/pred_vs_copy",
            "rep/grad_share/policy_surrogate")


def rep(workdirs, out, title=None):
  """The representation-health figures (rep/*, lfa_jax/agents/lfa_health.py) over training, one panel each."""
  plt = _pyplot()
  fig, axes = plt.subplots(2, 3, figsize=(11, 5.6))
  found = False
  runs = seed_runs(workdirs)
  for ax, key in zip(axes.flat, REP_KEYS):
    for wd, seed in runs:
      recs = [r for r in wd.read_metrics(seed) if key in r]
      if recs:
        found = True
        ax.plot([r["step"] for r in recs], [float(r[key]) for r in recs], marker="o", ms=3, lw=1,
                label=_label(wd, seed, True) if len(runs) > 1 else None)
    ax.set_title(key, fontsize=9)
    ax.set_xlabel("environment steps", fontsize=8)
    ax.grid(alpha=0.3)
    if key == "rep/grad_share/policy_surrogate":
      ax.set_yscale("log")
  if not found:
    raise UsageError("no workdir has rep/* metrics (they are logged at evaluations when eval.health_frames > 0)")
  if len(runs) > 1:
    axes.flat[0].legend(fontsize=7)
  fig.suptitle(title or "representation health on held-out random-policy frames", fontsize=10)
  fig.tight_layout()
  fig.savefig(out, dpi=110)
  plt.close(fig)
  print(f"wrote {out}")


def rollout_frames(workdir, steps, seed):
  """Observations, latents, reconstructions, predictions and rewards of one deterministic episode of the LFA
  policy of `workdir` (a `layout.Workdir`)."""
  import jax
  from lfa_jax import envs as envs_lib
  from lfa_jax import agents
  from lfa_jax.run import export
  from lfa_jax.agents import learner as learner_lib
  from lfa_jax.nets import networks as nets
  agent = export.load_agent(agents, workdir)
  params, spec = agent.params, agent.params.spec
  env = envs_lib.make_env_fn(agent.config)(seed)
  act = learner_lib.make_act_fn(deterministic=True)
  obs, _ = env.reset(seed=seed)
  prev_mu = np.zeros((1, spec.latent_dim), np.float32)
  prev_a = np.zeros((1,) if spec.action.discrete else (1, spec.action.size),
                    np.int32 if spec.action.discrete else np.float32)
  first = np.ones(1, bool)
  carry = {"carry": nets.initial_carry(spec, 1)} if spec.recurrent else {}  # rnn_pred's LSTM carry
  rec = {"obs": [], "mu": [], "recon": [], "pred": [], "reward": []}
  decode = jax.jit(nets.decode)
  if spec.recurrent:  # one LSTM step from the carry after this step, on (mu_t, a_t)
    step = jax.jit(nets.predict_step)
    predict = lambda params, mu, action: step(params, out.carry, mu, action)[1]
  else:
    predict = jax.jit(nets.predict) if spec.use_predictor else None
  for _ in range(steps):
    out = act(params, obs[None], prev_mu, prev_a, first, np.float32(0), jax.random.PRNGKey(0), **carry)
    rec["obs"].append(obs)
    rec["mu"].append(np.asarray(out.mu[0]))
    rec["recon"].append(np.asarray(decode(params, out.mu))[0])
    rec["pred"].append(np.asarray(decode(params, predict(params, out.mu, out.action)))[0] if predict else
                       np.zeros_like(rec["recon"][-1]))
    obs, r, term, trunc, _ = env.step(spec.action.to_env(np.asarray(out.action[0])))
    rec["reward"].append(r)
    prev_mu, prev_a, first = out.mu, out.action, np.zeros(1, bool)
    if spec.recurrent:
      carry = {"carry": out.carry}
    if term or trunc:
      break
  env.close()
  return {k: np.asarray(v) for k, v in rec.items()}


def grid(workdir, out, columns=8, seed=12345):
  """Frames of one deterministic episode, their reconstructions and the predicted next frames, in 3 rows."""
  plt = _pyplot()
  rec = rollout_frames(workdir, 400, seed)
  n = len(rec["obs"])
  idx = np.linspace(0, max(n - 2, 0), columns).astype(int)
  fig, axes = plt.subplots(3, columns, figsize=(1.6 * columns, 5.2))
  rows = [("frame t", lambda i: rec["obs"][i] / 255.0), ("reconstruction", lambda i: rec["recon"][i]),
          ("predicted t+1", lambda i: rec["pred"][i]), ]
  for r, (name, get) in enumerate(rows):
    for c, i in enumerate(idx):
      img = get(i)
      axes[r, c].imshow(img[..., 0] if img.shape[-1] == 1 else img, cmap="gray", vmin=0, vmax=1)
      axes[r, c].set_xticks([])
      axes[r, c].set_yticks([])
      if r == 0:
        axes[r, c].set_title(f"t={i}", fontsize=8)
    axes[r, 0].set_ylabel(name, fontsize=8)
  fig.tight_layout()
  fig.savefig(out, dpi=110)
  plt.close(fig)
  print(f"wrote {out}")


def latents(workdirs, out, seeds=(101, 102, 103, 104), gamma=0.99):
  """2-D PCA of the encoder means over a few deterministic episodes, coloured by discounted return-to-go."""
  plt = _pyplot()
  mus, colour = [], []
  for wd in workdirs:
    for s in seeds:
      rec = rollout_frames(wd, 1000, s)
      rewards = rec["reward"]
      togo = np.zeros(len(rewards))
      acc = 0.0
      for t in range(len(rewards) - 1, -1, -1):
        acc = rewards[t] + gamma * acc
        togo[t] = acc
      mus.append(rec["mu"])
      colour.append(togo)
  mu = np.concatenate(mus)
  c = np.concatenate(colour)
  centred = mu - mu.mean(0)
  _, _, vt = np.linalg.svd(centred, full_matrices=False)
  xy = centred @ vt[:2].T
  fig, ax = plt.subplots(figsize=(5.5, 4.5))
  sc = ax.scatter(xy[:, 0], xy[:, 1], c=c, s=5, cmap="viridis")
  fig.colorbar(sc, label=f"discounted return-to-go (gamma {gamma})")
  ax.set_xlabel("PC 1")
  ax.set_ylabel("PC 2")
  ax.set_title("encoder means mu_t, 2-D PCA")
  fig.tight_layout()
  fig.savefig(out, dpi=120)
  plt.close(fig)
  print(f"wrote {out}")


def plot(kind: str, workdirs, out, key: str = "eval/return_mean", title=None) -> None:
  """Draws figure `kind` (KINDS) of `workdirs` into `out`; `key` and `title` are for curves (title also rep)."""
  if kind not in KINDS:
    raise UsageError(f"unknown figure {kind!r}; expected one of {', '.join(KINDS)}")
  workdirs = list(workdirs)
  if not workdirs:
    raise UsageError(f"{kind} needs at least one workdir")
  missing = [str(wd) for wd in workdirs if not Path(wd).is_dir()]
  if missing:
    raise MissingPathError(f"{', '.join(missing)}: no such folder; pass training workdirs")
  workdirs = [layout.Workdir.of(wd) for wd in workdirs]
  if kind == "curves":
    curves(workdirs, out, key, title)
  elif kind == "rep":
    rep(workdirs, out, title)
  elif kind == "grid":
    grid(workdirs[0], out)
  else:
    latents(workdirs, out)
