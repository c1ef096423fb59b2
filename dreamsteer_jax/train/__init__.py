"""Training: the shared trainer (``trainer.fit``), checkpoints, sharding, and the world-model /
tokenizer training entry points."""
