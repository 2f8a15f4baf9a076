"""Learning: networks, the learners (SHADOW and the baselines), opponents, shaping and the co-training loop."""
