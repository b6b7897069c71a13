"""sim_grasp dataset."""
