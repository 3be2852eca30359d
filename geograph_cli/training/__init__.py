"""Training: the loop (Trainer), the two stages as tasks, and the scene dataset."""
