"""The training loop, its logging, checkpoints, evaluation and plots."""
