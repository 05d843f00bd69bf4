"""Views of hodt's simulators for other libraries (PettingZoo)."""
