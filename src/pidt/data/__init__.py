"""Training data: episodes on disk -> batches of context windows (grain)."""

from pidt.data.loader import (  # noqa: F401
    EpisodeSource, ShuffleObstacleOrder, WindowLoader, make_window, window_dataset,
)
