"""The RL pieces the agents' update steps share: `frozen` (the config a jitted step closes over), `guard`
(the non-finite guard), `optim`, `schedules` (step-size annealing, exploration noise), `rollout`
(`PPORollout`), `losses` (GAE, the PPO loss) and `ppo` (PPO's update on one rollout)."""
