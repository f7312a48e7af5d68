"""MCAP episode logs: crash-safe recording of every episode, and replay into TensorDicts,
replay buffers and viewers.

One file per episode (``{folder}/{run_id}/episode_{index:06d}.mcap``), zstd chunks flushed
every ``flush_every`` steps, camera frames as ``foxglove.RawImage`` and every other array as
a bit-exact ``gradcem_torchrl.logging.Tensor`` protobuf message; schemas are self-contained,
so any MCAP reader (Foxglove, the official libraries) decodes the files.

Recording: :class:`EpisodeWriter` (one episode from TensorDicts), :class:`CollectorRecorder`
(a collector's batches, split into episodes). Replay: :func:`read_episode`,
:func:`read_episodes`, :func:`convert_to_buffer` / :func:`load_replay_buffer`,
:func:`summarize`, :func:`save_frames`, :func:`plot_episode`, :func:`recover_episode`.
"""

from gradcem_torchrl.logging.buffer import (
    convert_to_buffer,
    episodes_to_replay_buffer,
    load_replay_buffer,
)
from gradcem_torchrl.logging.config import RecorderConfig, RunInfo, package_versions
from gradcem_torchrl.logging.errors import (
    CorruptLogError,
    EpisodeFormatError,
    EpisodeLogError,
    NotAnMcapFileError,
    TruncatedEpisodeWarning,
    TruncatedLogError,
)
from gradcem_torchrl.logging.reader import (
    EpisodeLog,
    TopicInfo,
    iter_episode_logs,
    list_episode_files,
    read_episode,
    read_episode_log,
    read_episodes,
)
from gradcem_torchrl.logging.recorder import CollectorRecorder
from gradcem_torchrl.logging.recover import RecoveryReport, recover_episode
from gradcem_torchrl.logging.summary import EpisodeSummary, format_summary, summarize
from gradcem_torchrl.logging.views import plot_episode, save_frames
from gradcem_torchrl.logging.writer import EpisodeWriter, episode_path

__all__ = [
    "CollectorRecorder",
    "CorruptLogError",
    "EpisodeFormatError",
    "EpisodeLog",
    "EpisodeLogError",
    "EpisodeSummary",
    "EpisodeWriter",
    "NotAnMcapFileError",
    "RecorderConfig",
    "RecoveryReport",
    "RunInfo",
    "TopicInfo",
    "TruncatedEpisodeWarning",
    "TruncatedLogError",
    "convert_to_buffer",
    "episode_path",
    "episodes_to_replay_buffer",
    "format_summary",
    "iter_episode_logs",
    "list_episode_files",
    "load_replay_buffer",
    "package_versions",
    "plot_episode",
    "read_episode",
    "read_episode_log",
    "read_episodes",
    "recover_episode",
    "save_frames",
    "summarize",
]
