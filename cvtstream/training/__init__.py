"""Training CVTNet on your own logs: projections cached on disk, tuples from the poses, the
paper's loss, released-format checkpoints, resumable."""
