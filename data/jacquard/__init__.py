"""jacquard dataset."""
