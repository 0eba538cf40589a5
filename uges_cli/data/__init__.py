"""Datasets: episodes in memory, their Minari storage, and flat transitions for learners."""
