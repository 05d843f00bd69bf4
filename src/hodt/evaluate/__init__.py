"""Scoring policies on sets of episodes: delay statistics, the one scoring path, the baselines' table."""
