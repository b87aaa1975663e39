"""Data: the episode format (:mod:`dspv2.data.episode`) and importers (:mod:`dspv2.data.importers`)."""

from dspv2.data.episode import (
    FORMAT_NAME,
    FORMAT_VERSION,
    CameraData,
    Episode,
    EpisodeError,
    EpisodeReader,
    episode_filename,
    list_episodes,
    next_episode_path,
    read_episode,
    write_episode,
)

__all__ = [
    "FORMAT_NAME",
    "FORMAT_VERSION",
    "CameraData",
    "Episode",
    "EpisodeError",
    "EpisodeReader",
    "episode_filename",
    "list_episodes",
    "next_episode_path",
    "read_episode",
    "write_episode",
]
