"""hodt."""
