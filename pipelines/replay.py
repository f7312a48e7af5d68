"""Inspect, convert and repair MCAP episode logs.

    python -m pipelines.replay summary runs/episodes            # episodes, steps, returns, topics
    python -m pipelines.replay convert runs/episodes --out runs/buffer   # replay buffer, once
    python -m pipelines.replay view runs/episodes/r/episode_000000.mcap --out strip.png  # or .gif
    python -m pipelines.replay plot runs/episodes/r/episode_000000.mcap --out plot.png
    python -m pipelines.replay recover runs/episodes/r/episode_000003.mcap.part

Offline training loads the converted logs with
:func:`gradcem_torchrl.logging.episodes_to_replay_buffer` (converts on first use, then maps
the memmapped buffer back), e.g. with a ``SliceSampler(traj_key=("collector", "traj_ids"),
strict_length=True)`` that never crosses episodes.
"""

from __future__ import annotations

import argparse
import sys
import warnings
from pathlib import Path

from tqdm import tqdm

from gradcem_torchrl.logging import (
    EpisodeInUseError,
    EpisodeLogError,
    LeftOutEntriesWarning,
    SkippedEpisodesWarning,
    TruncatedEpisodeWarning,
    convert_to_buffer,
    format_summary,
    list_episode_files,
    read_episode_log,
    recover_episode,
    summarize,
)
from gradcem_torchrl.logging.writer import PART_SUFFIX
from pipelines.cli_types import figure_file, out_file, out_folder, positive_int


def _frames_file(text: str) -> Path:
    """``view``'s output: a ``.png`` strip or a ``.gif``, checked before the episode is read."""
    if Path(text).suffix.lower() not in (".png", ".gif"):
        raise argparse.ArgumentTypeError(
            f"{text}: choose a .png (frame strip) or .gif (animation) file"
        )
    return out_file(text, "frames file")


def _episode_file(path: Path, index: int) -> Path:
    files = list_episode_files(path, include_partial=True)
    if not files:
        raise FileNotFoundError(f"{path}: no episode files")
    if not -len(files) <= index < len(files):
        raise IndexError(f"{path}: episode {index} of {len(files)}")
    return files[index]


def cmd_summary(args: argparse.Namespace) -> None:
    if not list_episode_files(args.path, include_partial=True):
        raise FileNotFoundError(f"{args.path}: no episode files")
    summaries = summarize(args.path, check=args.check, progress=True)
    print(format_summary(summaries))
    bad = [s for s in summaries if s.status in ("damaged", "invalid")]
    if bad:  # a failing status, so that scripts can use --check as an integrity check
        raise ValueError(f"{len(bad)} of {len(summaries)} files are damaged or not episodes")


def cmd_convert(args: argparse.Namespace) -> None:
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", LeftOutEntriesWarning)
        warnings.simplefilter("always", SkippedEpisodesWarning)
        out = convert_to_buffer(
            args.path,
            args.out,
            include_partial=args.include_partial,
            overwrite=args.overwrite,
            progress=True,
            skip_damaged=args.skip_damaged,
        )
    for warning in caught:
        if issubclass(warning.category, LeftOutEntriesWarning | SkippedEpisodesWarning):
            print(f"note: {warning.message}")
        else:  # not ours to handle: shown as it would have been
            warnings.showwarning(
                warning.message, warning.category, warning.filename, warning.lineno
            )
    print(f"replay buffer in {out}")


# view and plot load matplotlib and pillow ([plots]) when run: the others need [logs] only.
def cmd_view(args: argparse.Namespace) -> None:
    from gradcem_torchrl.logging.views import save_frames

    file = _episode_file(args.path, args.episode)
    out = save_frames(file, args.out, key=args.key, count=args.count, scale=args.scale)
    print(f"{file} -> {out}")


def cmd_plot(args: argparse.Namespace) -> None:
    from gradcem_torchrl.logging.views import plot_episode

    file = _episode_file(args.path, args.episode)
    plot_episode(file, args.out)
    print(f"{file} -> {args.out}")


def _said(error: Exception) -> str:
    """An error's message in this command line's words: a KeyError's own message (its
    str() is quoted), and the flag where the library names its argument."""
    message = error.args[0] if isinstance(error, KeyError) and error.args else error
    return str(message).replace("pass overwrite=True", "pass --overwrite")


def _damaged(files: list[Path]) -> list[Path]:
    """The files to recover: without footer, failing the validating read that conversion
    makes (CRCs, and an end record whose length is that of the decoded steps), or aborted
    (a ``.part`` whole file, which conversion and offline training leave out until it is
    recovered)."""
    out = []
    for file in tqdm(files, desc="check", unit="file", disable=len(files) < 2):
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", TruncatedEpisodeWarning)
                if file.name.endswith(PART_SUFFIX) or not read_episode_log(file).complete:
                    out.append(file)
        except EpisodeLogError:  # damaged, empty or not MCAP: recovery says which
            out.append(file)
    return out


def cmd_recover(args: argparse.Namespace) -> None:
    if args.path.is_dir():
        if args.out is not None:
            raise ValueError("--out names one file: give it with a file, not a folder")
        files = _damaged(list_episode_files(args.path, include_partial=True))
    elif args.path.exists() and not _damaged([args.path]):  # a healthy file is left alone
        print(f"{args.path}: nothing to recover (complete, and its CRCs check)")
        return
    else:
        files = [args.path]
    if args.out is not None:
        if args.out.is_dir():
            raise ValueError(f"--out {args.out} is a folder: give the recovered file's name")
        args.out.parent.mkdir(parents=True, exist_ok=True)  # as view and plot do
    failed = []
    for file in tqdm(files, desc="recover", unit="file", disable=len(files) < 2):
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", TruncatedEpisodeWarning)
                report = recover_episode(file, args.out, overwrite=args.overwrite)
        except EpisodeInUseError as err:  # a live run's episode: not damaged, not touched
            print(f"{file}: skipped: {err}", file=sys.stderr)
            continue
        except (EpisodeLogError, FileExistsError) as err:  # the other files still get theirs
            failed.append(file)
            print(f"{file}: not recovered: {_said(err)}", file=sys.stderr)
            continue
        damage = f"; damage: {report.damage}" if report.damage else ""
        print(
            f"{file} -> {report.path}: {report.steps} complete steps kept, "
            f"{report.dropped_messages} messages of incomplete steps dropped{damage}; "
            f"source kept as {report.retired.name}"
        )
    if not files:
        print(f"{args.path}: nothing to recover")
    if failed:
        raise ValueError(f"{len(failed)} of {len(files)} files could not be recovered")


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser("summary", help="episodes, steps, returns and topics of a file or folder")
    p.add_argument("path", type=Path)
    p.add_argument("--check", action="store_true", help="read and CRC-check every file")
    p.set_defaults(func=cmd_summary)
    p = sub.add_parser("convert", help="decode episodes into a memmapped replay buffer")
    p.add_argument("path", type=Path)
    p.add_argument("--out", type=out_folder, required=True, help="buffer folder")
    p.add_argument("--include-partial", action="store_true", help="also .mcap.part files")
    p.add_argument("--overwrite", action="store_true")
    p.add_argument(
        "--skip-damaged",
        action="store_true",
        help="convert the readable episodes, leaving out damaged or invalid files",
    )
    p.set_defaults(func=cmd_convert)
    p = sub.add_parser("view", help="frame strip (.png) or animation (.gif) of the pixels")
    p.add_argument("path", type=Path)
    p.add_argument("--out", type=_frames_file, required=True, help="*.png or *.gif")
    p.add_argument("--episode", type=int, default=0, help="which file of a folder")
    p.add_argument("--key", default="pixels", help="the pixels entry")
    p.add_argument("--count", type=positive_int, default=8, help="frames in the strip")
    p.add_argument("--scale", type=positive_int, default=2, help="integer upscaling")
    p.set_defaults(func=cmd_view)
    p = sub.add_parser("plot", help="reward and actions over time")
    p.add_argument("path", type=Path)
    p.add_argument("--out", type=figure_file, required=True, help="image file, e.g. plot.png")
    p.add_argument("--episode", type=int, default=0, help="which file of a folder")
    p.set_defaults(func=cmd_plot)
    p = sub.add_parser("recover", help="rewrite a crashed or damaged file as a valid one")
    p.add_argument("path", type=Path, help="a file, or a folder (every damaged file in it)")
    p.add_argument("--out", type=out_file, help="output file (default: X.mcap.part -> X.mcap)")
    p.add_argument("--overwrite", action="store_true")
    p.set_defaults(func=cmd_recover)
    return parser.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    """Runs one subcommand; returns the exit status (1 with a message on bad input)."""
    args = parse_args(argv)
    try:
        args.func(args)
    except (EpisodeLogError, OSError, IndexError, KeyError, ValueError) as err:
        print(f"error: {_said(err)}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
