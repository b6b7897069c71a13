"""ocid_grasp dataset."""
