"""Gymnasium views of the game (placeholder until written below)."""
