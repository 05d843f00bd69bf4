"""Scoring any policy on the common evaluation episode(s)."""

from hodt.evaluate.rollout import EpisodeResult, delay_stats, rollout

__all__ = ["EpisodeResult", "delay_stats", "rollout"]
