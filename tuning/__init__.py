"""Gain autotuning by gradients through the rollout (`python -m tuning.optimize_gains`)."""
