"""synthetic_grasp dataset."""
