"""Mutation testing of the core modules with mutmut, and its committed report.

Each group mutates a few modules and runs only the test files meant to catch their bugs,
in its own copy of the repository (``runs/mutation/GROUP``), one thread each, so two groups
can run at once on two cores. A run resumes: mutmut keeps every verdict in its copy and only
tests mutants it has not seen (or whose function changed). ``report`` gathers the verdicts
of every group into ``docs/results/mutation.md``; survivors that cannot change behaviour
are listed in ``tools/mutation_equivalent.toml`` with the reason.

Usage::

    .venv/bin/python tools/mutation.py run world_model mcap  # one group after another
    .venv/bin/python tools/mutation.py run planners &        # two at once on two cores
    .venv/bin/python tools/mutation.py run checkpointing
    .venv/bin/python tools/mutation.py report

Mutation runs take minutes to hours; they are not part of CI (the tests they led to are).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import re
import shutil
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import tomllib

ROOT = Path(__file__).resolve().parent.parent
WORK = ROOT / "runs" / "mutation"
EQUIVALENT = ROOT / "tools" / "mutation_equivalent.toml"
REPORT = ROOT / "docs" / "results" / "mutation.md"
MUTMUT = Path(sys.executable).parent / "mutmut"


@dataclass(frozen=True)
class Group:
    """Modules mutated together and the tests that must kill their mutants."""

    modules: tuple[str, ...]
    tests: tuple[str, ...]


GROUPS: dict[str, Group] = {
    "planners": Group(
        ("gradcem_torchrl/planners/*.py",),
        (
            "tests/test_search.py",
            "tests/test_algorithm1_oracle.py",
            "tests/test_search_properties.py",
            "tests/test_planners.py",
            "tests/test_dropin.py",
            "tests/test_planner_settings.py",
            "tests/test_toy_pipeline.py",
            "tests/test_bench_planners.py",
            # torch.compile takes a minute a run: the compiled path is left out (see report)
            "-k",
            "not compile",
        ),
    ),
    "world_model": Group(
        ("gradcem_torchrl/world_model/rollout.py", "gradcem_torchrl/world_model/loss.py"),
        ("tests/test_world_model.py", "tests/test_planners.py", "tests/test_bench_planners.py"),
    ),
    "mcap": Group(
        (
            "gradcem_torchrl/logging/reader.py",
            "gradcem_torchrl/logging/folder.py",  # split from reader.py after the last run
            "gradcem_torchrl/logging/scan.py",
        ),
        (
            "tests/test_mcap_logging.py",
            "tests/test_mcap_fuzz.py",
            "tests/test_mcap_reader.py",
            "tests/test_mcap_messages.py",
        ),
    ),
    "checkpointing": Group(
        ("gradcem_torchrl/training/checkpointing.py", "gradcem_torchrl/training/rotation.py"),
        (
            *(
                f"tests/test_training.py::{name}"
                for name in (
                    "test_checkpoint_round_trip_restores_parameters",
                    "test_checkpoint_of_another_config_is_refused_and_changes_nothing",
                    "test_resume_refuses_a_checkpoint_that_differs_in_each_section",
                    "test_resume_without_checkpoint_is_a_clear_error",
                    "test_resume_refuses_a_damaged_checkpoint_and_an_unreadable_newer_one",
                    "test_a_checkpoint_write_that_dies_midway_leaves_the_previous_one_latest",
                    "test_a_checkpoint_loads_without_building_an_env_and_an_older_one_probes",
                    "test_a_kill_between_checkpoints_leaves_no_duplicate_and_no_skipped_work",
                    "test_resumed_run_makes_the_same_next_updates",
                    "test_checksums_name_every_missing_and_changed_file",
                    "test_log_sizes_and_rotation_steps",
                    "test_log_sizes_are_the_bytes_of_every_csv",
                )
            ),
            "tests/test_checkpoint_saves.py",  # the rotation's leftovers and replacements
        ),
    ),
}


def prepare(name: str) -> Path:
    """A fresh copy of the tracked files in ``runs/mutation/NAME``, keeping mutmut's verdicts."""
    group = GROUPS[name]
    folder = WORK / name
    folder.mkdir(parents=True, exist_ok=True)
    tracked = subprocess.run(
        ["git", "ls-files", "-z"], cwd=ROOT, check=True, capture_output=True
    ).stdout
    for relative in filter(None, tracked.decode().split("\0")):
        source, target = ROOT / relative, folder / relative
        if source.is_file():
            target.parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(source, target)
    config = [
        "",
        "[tool.mutmut]",
        'source_paths = ["gradcem_torchrl"]',
        f"only_mutate = {list(group.modules)!r}",
        'also_copy = ["pipelines", "checkpoints"]',
        f"pytest_add_cli_args_test_selection = {list(group.tests)!r}",
        'pytest_add_cli_args = ["-q", "-x", "-p", "no:cacheprovider"]',
        'process_isolation = "forkserver"',
    ]
    with open(folder / "pyproject.toml", "a") as handle:
        handle.write("\n".join(config).replace("'", '"') + "\n")
    return folder


_SURVIVED, _NO_TESTS = 0, 33
"""mutmut's exit codes for a survivor and for a mutant no selected test covers."""


def retest_survivors(name: str) -> list[str]:
    """Forgets the verdicts of the survivors that are not listed as equivalent, and of the
    mutants without tests, so that they are tested again (after tests were added), with
    fresh coverage: mutmut only maps a new function to the tests added since its last full
    stats run, which can leave older tests that would kill its mutants out. Killed mutants
    stay killed. Returns their names."""
    folder, reasons = WORK / name, equivalent_reasons()
    (folder / "mutants" / "mutmut-stats.json").unlink(missing_ok=True)
    names = []
    for meta in (folder / "mutants").rglob("*.meta"):
        data = json.loads(meta.read_text())
        codes = data["exit_code_by_key"]
        for key in [key for key, code in codes.items() if code in (_SURVIVED, _NO_TESTS)]:
            original, mutated = diff(name, key)
            if _entry(reasons, _function(key), mutated, original) is None:
                codes[key] = None
                names.append(key)
        meta.write_text(json.dumps(data, indent=4))
    return names


def run(name: str, *, retest: bool = False, children: int = 1) -> int:
    """Runs (or resumes) mutmut on one group, ``children`` one-thread test processes at
    once; returns its exit status."""
    folder = prepare(name)
    only: list[str] = []  # mutmut tests these alone (every unchecked mutant when empty)
    if retest:
        only = retest_survivors(name)
        print(f"[{name}] testing the {len(only)} survivors again, and only them", flush=True)
        if not only:
            return 0
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "MPLBACKEND": "Agg"}
    print(f"[{name}] mutating {', '.join(GROUPS[name].modules)} in {folder}", flush=True)
    with open(folder / "mutmut.log", "w") as log:
        status = subprocess.run(
            [str(MUTMUT), "run", "--max-children", str(children), *only],
            cwd=folder,
            env=env,
            stdout=log,
        ).returncode
    print(f"[{name}] mutmut exited {status}; log: {folder / 'mutmut.log'}", flush=True)
    return status


_RESULT = re.compile(r"^\s*(?P<mutant>\S+): (?P<status>.+)$")


def verdicts(name: str) -> dict[str, str]:
    """Every mutant of a group that has run, and its verdict (killed, survived, ...)."""
    folder = WORK / name
    if not (folder / "mutants").is_dir():
        return {}
    out = subprocess.run(
        [str(MUTMUT), "results", "--all", "true"],
        cwd=folder,
        check=True,
        capture_output=True,
        text=True,
    ).stdout
    return {m["mutant"]: m["status"] for m in map(_RESULT.match, out.splitlines()) if m}


def diff(name: str, mutant: str) -> tuple[str, str]:
    """The original and the mutated line(s) of one mutant."""
    out = subprocess.run(
        [str(MUTMUT), "show", mutant],
        cwd=WORK / name,
        check=True,
        capture_output=True,
        text=True,
    ).stdout
    removed = [ln[1:].strip() for ln in out.splitlines() if ln.startswith("-") and ln[1:2] != "-"]
    added = [ln[1:].strip() for ln in out.splitlines() if ln.startswith("+") and ln[1:2] != "+"]
    return " / ".join(removed), " / ".join(added)


def equivalent_reasons() -> list[dict[str, str]]:
    """The survivors judged equivalent: ``{function, mutated or pattern, reason}`` entries
    (``function`` is a regular expression over ``module.function`` names)."""
    return tomllib.loads(EQUIVALENT.read_text())["equivalent"]


def _function(mutant: str) -> str:
    """``module.function`` or ``module.Class.method`` of a mutant's name (mutmut mangles
    them as ``module.x_function__mutmut_N`` and ``module.xǁClassǁmethod__mutmut_N``)."""
    module, _, mangled = mutant.rsplit("__mutmut_", 1)[0].rpartition(".")
    name = ".".join(mangled.split("ǁ")[1:]) if mangled.startswith("xǁ") else mangled[2:]
    return f"{module}.{name}"


def report() -> str:
    """The Markdown report of every group: counts, then each survivor and its verdict."""
    reasons = equivalent_reasons()
    lines = [
        "# Mutation testing",
        "",
        f"mutmut over the core modules; CPU: {_cpu()}. Command: `.venv/bin/python "
        "tools/mutation.py run GROUP` per group, then `tools/mutation.py report`. A survivor "
        "marked *equivalent* cannot change behaviour (reason given); any other survivor is "
        "a gap in the tests.",
        "",
        "| group | modules | mutants | killed | survived (equivalent, left out) | no tests "
        "| not checked "
        "| other |",
        "|---|---|---|---|---|---|---|---|",
    ]
    details: list[str] = []
    for name, group in GROUPS.items():
        results = verdicts(name)
        modules = ", ".join(f"`{m.removeprefix('gradcem_torchrl/')}`" for m in group.modules)
        if not results:
            lines.append(f"| {name} | {modules} | not run | | | | | |")
            continue
        survived = [m for m, s in results.items() if s == "survived"]
        counts = {k: sum(s == k for s in results.values()) for k in ("killed", "no tests")}
        pending = sum(s == "not checked" for s in results.values())
        other = len(results) - sum(counts.values()) - len(survived) - pending
        explained = left_out = 0
        for mutant in survived:
            original, mutated = diff(name, mutant)
            entry = _entry(reasons, _function(mutant), mutated, original)
            kind = entry.get("kind", "equivalent") if entry else None
            explained += kind == "equivalent"
            left_out += kind == "left out"
            verdict = f"{kind}: {entry['reason']}" if entry else "**not killed**"
            details.append(f"- `{mutant}`: `{original}` → `{mutated}`; {verdict}")
        lines.append(
            f"| {name} | {modules} | {len(results)} | {counts['killed']} | "
            f"{len(survived)} ({explained}, {left_out}) | {counts['no tests']} | {pending} | "
            f"{other} |"
        )
    lines += [
        "",
        "*Left out*: a survivor of code the group's tests deliberately do not run (the "
        "reason says which test covers it in the suite). "
        "*No tests*: no test of the group's selection runs the mutated function (see the "
        "group's selection in `tools/mutation.py`); *not checked*: the run was stopped before "
        "reaching it (`tools/mutation.py run GROUP` resumes); *other*: timeouts and crashes.",
        "",
        "## Survivors",
        "",
    ] + (details or ["None."])
    return "\n".join(lines) + "\n"


def _entry(
    reasons: list[dict[str, str]], function: str, mutated: str, original: str | None = None
) -> dict[str, str] | None:
    """The first entry for ``function`` whose ``mutated`` line is this one, or whose
    ``pattern`` (a regular expression) matches it; an entry that also names the ``original``
    line matches only that line's mutant."""
    for entry in reasons:
        if not re.fullmatch(entry["function"], function):
            continue
        if "original" in entry and entry["original"] != original:
            continue
        if entry.get("mutated") == mutated or (
            "pattern" in entry and re.search(entry["pattern"], mutated)
        ):
            return entry
    return None


def _cpu() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    commands = parser.add_subparsers(dest="command", required=True)
    runner = commands.add_parser("run", help="run or resume groups, one after another")
    runner.add_argument("groups", nargs="+", choices=sorted(GROUPS))
    runner.add_argument(
        "--retest-survivors",
        action="store_true",
        help="test only the survivors of the last run again (after adding tests)",
    )
    runner.add_argument(
        "--children", type=int, default=1, help="test processes at once (one thread each)"
    )
    commands.add_parser("report", help=f"write {REPORT.relative_to(ROOT)}")
    args = parser.parse_args(argv)
    if args.command == "run":
        return max(
            run(name, retest=args.retest_survivors, children=args.children) for name in args.groups
        )
    REPORT.write_text(report())
    print(f"wrote {REPORT.relative_to(ROOT)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
