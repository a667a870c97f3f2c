"""Host-side data: LFA's replay of within-episode pairs, the baselines' frame stacks and frame replay."""
