"""Export a run's world model and config as a small checkpoint to ship or share.

python -m pipelines.export runs/cpu checkpoints/cartpole-swingup
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from gradcem_torchrl.training.inference import export_checkpoint
from pipelines.cli_types import device_name, out_folder


def main(argv: list[str] | None = None) -> Path:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("source", type=Path, help="run folder, checkpoints folder or checkpoint")
    parser.add_argument("out", type=out_folder, help="the new checkpoint folder (must not exist)")
    parser.add_argument(
        "--device",
        type=device_name,
        default="cpu",
        help="where the model is loaded to be written (the run's own device is kept in its config)",
    )
    args = parser.parse_args(argv)
    if args.out.exists():
        raise SystemExit(f"{args.out} exists: choose a new folder (nothing was written).")
    try:  # a source that is no run or checkpoint, a damaged one, an out under a file
        out = export_checkpoint(args.source, args.out, device=args.device)
    except (ValueError, OSError) as error:  # CheckpointCorruptError is a ValueError
        raise SystemExit(f"export: error: {error}") from None
    size = sum(f.stat().st_size for f in out.rglob("*") if f.is_file())
    print(f"wrote {out} ({size / 1e6:.2f} MB)")
    return out


if __name__ == "__main__":
    main(sys.argv[1:])
