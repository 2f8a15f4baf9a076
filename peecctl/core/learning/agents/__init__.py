"""The learners: networks and buffers, TD3, PPO, the opponent model, the players of SHADOW and the baselines."""
