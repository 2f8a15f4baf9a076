"""The science of peecctl: game, observations, learners, training, evaluation, statistics, store."""
