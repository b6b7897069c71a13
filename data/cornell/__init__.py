"""cornell dataset."""
