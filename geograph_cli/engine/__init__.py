"""Training and inference engines: batches of scenes, the training loop, batch mapping."""
