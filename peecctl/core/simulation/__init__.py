"""The game and what plays it: the batched PEEC game, observations, rollouts, the Gymnasium and PettingZoo views, scripted and reference players."""
