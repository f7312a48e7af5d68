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

Names are loaded on first use: ``gradcem_torchrl.logging.errors`` alone loads no reader,
no replay buffer and no matplotlib.
"""

from gradcem_torchrl._lazy import lazy_exports

__getattr__, __dir__, __all__ = lazy_exports(
    __name__,
    {
        "convert_to_buffer": "gradcem_torchrl.logging.buffer",
        "converted_episodes": "gradcem_torchrl.logging.buffer_load",
        "episodes_to_replay_buffer": "gradcem_torchrl.logging.buffer_load",
        "load_replay_buffer": "gradcem_torchrl.logging.buffer_load",
        "RecorderConfig": "gradcem_torchrl.logging.config",
        "RunInfo": "gradcem_torchrl.logging.config",
        "package_versions": "gradcem_torchrl.logging.config",
        "CorruptLogError": "gradcem_torchrl.logging.errors",
        "EpisodeFormatError": "gradcem_torchrl.logging.errors",
        "EpisodeInUseError": "gradcem_torchrl.logging.errors",
        "EpisodeLogError": "gradcem_torchrl.logging.errors",
        "LeftOutEntriesWarning": "gradcem_torchrl.logging.errors",
        "SkippedEpisodesWarning": "gradcem_torchrl.logging.errors",
        "NotAnMcapFileError": "gradcem_torchrl.logging.errors",
        "TruncatedEpisodeWarning": "gradcem_torchrl.logging.errors",
        "TruncatedLogError": "gradcem_torchrl.logging.errors",
        "EpisodeLog": "gradcem_torchrl.logging.reader",
        "TopicInfo": "gradcem_torchrl.logging.reader",
        "iter_episode_logs": "gradcem_torchrl.logging.folder",
        "list_episode_files": "gradcem_torchrl.logging.folder",
        "read_episode": "gradcem_torchrl.logging.reader",
        "read_episode_log": "gradcem_torchrl.logging.reader",
        "read_episodes": "gradcem_torchrl.logging.folder",
        "CollectorRecorder": "gradcem_torchrl.logging.recorder",
        "RecordSteps": "gradcem_torchrl.logging.transform",
        "RecoveryReport": "gradcem_torchrl.logging.recover",
        "recover_episode": "gradcem_torchrl.logging.recover",
        "EpisodeSummary": "gradcem_torchrl.logging.summary",
        "format_summary": "gradcem_torchrl.logging.summary",
        "summarize": "gradcem_torchrl.logging.summary",
        "plot_episode": "gradcem_torchrl.logging.views",
        "save_frames": "gradcem_torchrl.logging.views",
        "EpisodeWriter": "gradcem_torchrl.logging.writer",
        "episode_path": "gradcem_torchrl.logging.episode_files",
    },
)
