"""The algorithms, each an agent of the one training loop (`lfa_jax.run.loop`).

`lfa`        the Latent Field Agent (VAE + latent predictor + PPO on the latent);
`ppo_stack`  PPO on k stacked frames through the same CNN, trained end to end;
`sac_stack`  SAC on k stacked frames (twin critics, target networks, tuned entropy).

`config.algo` picks one (`registry`: `module`, `agent_class`, `make_agent`). Every module
here has its agent class (`AGENT_CLASSES`: `lfa.LFAAgent`, `ppo_stack.PPOStackAgent`,
`sac_stack.SACStackAgent`, each built as `(config, seeds, seed_exec)`, the loop's `Agent`),
`build_state(config)` (a fresh single-seed train state to restore a checkpoint into), and
`EVAL_POLICIES`, `check_evaluation(policy, video)`, `evaluate_saved(saved, seeds, ...)` and
`summary_label(summary)` (evaluating saved params); `lfa` and `ppo_stack` also have
`plan_timings` and `rl_updates` (the run-length planner). `lfa_jax.run` imports none of them:
the entry points (bin/) hand this package, or its `make_agent`, to the `lfa_jax.run`
functions, which reach an algorithm only through `module(algo)`.
"""

from lfa_jax.agents.registry import AGENT_CLASSES, agent_class, make_agent, module  # noqa: F401
