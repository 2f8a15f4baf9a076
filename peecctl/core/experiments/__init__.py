"""Experiments: held-out evaluation, the reference panel, cross-play, sensitivity, ablations and the sweep executors; compute and store, no markdown."""
