"""Training: the trainer loop (CPU, one GPU, DDP), EMA, checkpoints with exact resume."""
