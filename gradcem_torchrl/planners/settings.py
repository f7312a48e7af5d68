"""Named planner settings (``default``, ``authors``, ``paper``) and their command-line flags.

A setting fixes *how* a planner searches (gradient rule, ranking, what it acts on, warm
start); the budget (H, T, G, K) stays the caller's. Settings name :class:`SearchConfig`
fields, so each planner takes those its method reads. The same names work in the
planners' Python API (:func:`planner_settings`), in :class:`PlannerConfig`
(:func:`with_settings`) and on every pipeline's command line (``--settings NAME``, see
:func:`add_planner_arguments`).
"""

from __future__ import annotations

import argparse
import ast
import dataclasses
import inspect
import itertools
import math
import textwrap
import typing
import warnings
from collections.abc import Iterable, Sequence
from typing import Any

from gradcem_torchrl.planners.factory import PLANNER_NAMES, PlannerConfig
from gradcem_torchrl.planners.search_config import METHOD_FIELDS, Method, SearchConfig

__all__ = [
    "SETTINGS",
    "SETTING_FIELDS",
    "WITHOUT_FLAGS",
    "add_planner_arguments",
    "planner_from_args",
    "planner_settings",
    "unread_options",
    "with_settings",
]

SETTING_FIELDS: tuple[str, ...] = (
    "optimizer",
    "lr",
    "max_grad_norm",
    "rank",
    "act_on",
    "grad_top",
    "reset_redrawn",
    "warm_start",
    "init_std",
    "min_std",
)
"""The :class:`SearchConfig` fields a setting fixes; every setting names all of them."""

_DEFAULTS = {name: SearchConfig.__dataclass_fields__[name].default for name in SETTING_FIELDS}

SETTINGS: dict[str, dict[str, Any]] = {
    # The library's defaults, chosen on the tuning data only (README, "Receding horizon").
    "default": _DEFAULTS,
    # The authors' released code (github.com/homangab/gradcem, mpc/*.py), exactly: one
    # RMSprop (lr 0.1) over the whole population whose state survives redraws, each time
    # step's gradient clipped to norm 1, ranking by the returns computed before the step,
    # and acting on CEM's final mean / Grad's and Grad+CEM's first-ranked slot after one
    # more, unevaluated, step. No warm start.
    "authors": {
        "optimizer": "rmsprop",
        "lr": 0.1,
        "max_grad_norm": 1.0,
        "rank": "stale",
        "act_on": "final",
        "grad_top": None,
        "reset_redrawn": False,
        "warm_start": False,
        "init_std": 1.0,
        "min_std": 0.0,
    },
    # The paper's text (Section 3, Algorithm 1): plain gradient steps ("via SGD", lr 0.1 as
    # in the authors' commented-out SGD line, clipped as in their code), rescoring after the
    # step, acting on the highest evaluated model return. No warm start.
    "paper": {
        "optimizer": "sgd",
        "lr": 0.1,
        "max_grad_norm": 1.0,
        "rank": "rescore",
        "act_on": "best",
        "grad_top": None,
        "reset_redrawn": True,
        "warm_start": False,
        "init_std": 1.0,
        "min_std": 0.0,
    },
}
"""Each named setting: a value for every field of :data:`SETTING_FIELDS`."""


def planner_settings(name: str, method: Method | None = None) -> dict[str, Any]:
    """The fields of the setting ``name``, as keyword arguments of the planners.

    With ``method`` (``"gradcem"``, ``"cem"``, ``"grad"``), only the fields that method
    reads: CEM has no gradient options.

    Examples:
        >>> from gradcem_torchrl import CEMPlanner, GradCEMPlanner, PointMassEnv
        >>> env = PointMassEnv.single_obstacle(dims=2)
        >>> planner = GradCEMPlanner(env, 50, 10, 20, 4, **planner_settings("authors"))
        >>> planner.search.rank, planner.search.act_on, planner.search.reset_redrawn
        ('stale', 'final', False)
        >>> CEMPlanner(env, 50, 10, 20, 4, **planner_settings("authors", "cem")).search.act_on
        'final'
    """
    if name not in SETTINGS:
        raise ValueError(f"Unknown planner settings {name!r}: choose one of {sorted(SETTINGS)}.")
    if method is None:
        return dict(SETTINGS[name])
    return {k: v for k, v in SETTINGS[name].items() if k in METHOD_FIELDS[method]}


def with_settings(config: PlannerConfig, name: str) -> PlannerConfig:
    """``config`` with the setting ``name`` (its budget and planner name unchanged).

    Examples:
        >>> with_settings(PlannerConfig(num_candidates=50, top_k=5), "paper").optimizer
        'sgd'
    """
    return dataclasses.replace(config, **planner_settings(name))


WITHOUT_FLAGS = ("name", "compile", "compile_mode")
"""The :class:`PlannerConfig` fields :func:`add_planner_arguments` gives no flag of their own
(``name`` is ``--planner``; compilation is a benchmark's ``NAME+compile`` planner spec)."""


def add_planner_arguments(
    parser: argparse.ArgumentParser, *, name: bool = True, leave_out: tuple[str, ...] = ()
) -> None:
    """Adds ``--planner``, ``--settings`` and one flag per :class:`PlannerConfig` field.

    Flags are the field names (``--top-k`` for ``top_k``); ``none`` sets an optional field
    to ``None`` (``--max-grad-norm none``). Read them back with :func:`planner_from_args`.
    ``name=False`` leaves out ``--planner`` (for pipelines that compare several planners);
    ``leave_out`` the flags of fields no planner of the pipeline reads.
    """
    group = parser.add_argument_group("planner")
    if name:
        group.add_argument("--planner", choices=PLANNER_NAMES, help="default: the run's planner")
    group.add_argument(
        "--settings",
        choices=sorted(SETTINGS),
        help="named planner settings, applied before the flags below",
    )
    hints = typing.get_type_hints(PlannerConfig)
    docs = field_docs(PlannerConfig)
    for field in dataclasses.fields(PlannerConfig):
        if field.name in WITHOUT_FLAGS or field.name in leave_out:
            continue
        flag = "--" + field.name.replace("_", "-")
        kind = hints[field.name]
        choices = typing.get_args(kind) if typing.get_origin(kind) is typing.Literal else None
        named = {"dest": field.name, "help": docs.get(field.name)}
        if kind is bool:
            group.add_argument(flag, action=argparse.BooleanOptionalAction, **named)
        elif choices:
            group.add_argument(flag, choices=choices, **named)
        elif kind in (int, float):
            group.add_argument(flag, type=_finite if kind is float else int, **named)
        else:  # int | None, float | None
            (inner,) = (arg for arg in typing.get_args(kind) if arg is not type(None))
            metavar = f"{inner.__name__.upper()}|none"
            group.add_argument(flag, type=_optional(inner), metavar=metavar, **named)


def field_docs(config: type) -> dict[str, str]:
    """Each field's docstring in the dataclass ``config`` and its bases (the string under
    the field), as a command-line help text; none where the source is not installed.

    Examples:
        >>> field_docs(PlannerConfig)["planning_horizon"]
        'H: planned steps.'
    """
    docs: dict[str, str] = {}
    for klass in reversed(config.__mro__):
        if not dataclasses.is_dataclass(klass):
            continue
        try:
            source = inspect.getsource(klass)
        except (OSError, TypeError):  # installed without sources (.pyc only): no help texts
            continue
        body = ast.parse(textwrap.dedent(source)).body[0].body
        for field, doc in itertools.pairwise(body):
            if not (isinstance(field, ast.AnnAssign) and isinstance(field.target, ast.Name)):
                continue
            if isinstance(doc, ast.Expr) and isinstance(doc.value, ast.Constant):
                text = " ".join(str(doc.value.value).split()).replace("``", "")
                docs[field.target.id] = text.replace("%", "%%")  # argparse formats help
    return docs


def planner_from_args(base: PlannerConfig, args: argparse.Namespace) -> PlannerConfig:
    """``base`` with ``--settings``, then every planner flag given on the command line."""
    config = base if args.settings is None else with_settings(base, args.settings)
    changes: dict[str, Any] = {}
    if getattr(args, "planner", None) is not None:
        changes["name"] = args.planner
    for field in dataclasses.fields(PlannerConfig):
        value = getattr(args, field.name, None)
        if field.name not in WITHOUT_FLAGS and value is not None:
            changes[field.name] = None if value == _NONE else value
    config = dataclasses.replace(config, **changes)
    if hasattr(args, "planner"):  # one planner
        _warn_unread([config.name], changes)
        if args.settings is not None and not METHOD_FIELDS.get(config.name):
            warnings.warn(
                f"--settings {args.settings}: not read by the {config.name} planner "
                "(TorchRL's planners take the budget only), ignored.",
                stacklevel=2,
            )
    elif getattr(args, "planners", None):  # the several a pipeline compares (toy)
        _warn_unread(list(args.planners), changes)
    return config


_SEARCH_OPTIONS = frozenset(name for fields in METHOD_FIELDS.values() for name in fields)
"""The search options some planner reads; each planner reads those of its method, and
TorchRL's planners none (only the budget)."""


def unread_options(planners: Sequence[str], given: Iterable[str]) -> list[str]:
    """The search options among ``given`` that none of ``planners`` reads (``lr`` for CEM).

    Examples:
        >>> unread_options(["cem"], ["lr", "num_candidates"])
        ['lr']
        >>> unread_options(["cem", "gradcem"], ["lr"])
        []
    """
    given = set(given)
    read = {name for planner in planners for name in METHOD_FIELDS.get(planner, ())}
    unread = sorted(name for name in given if name in _SEARCH_OPTIONS and name not in read)
    if "mppi_temperature" in given and "torchrl_mppi" not in planners:
        unread.append("mppi_temperature")
    return unread


def _warn_unread(planners: Sequence[str], given: dict[str, Any]) -> None:
    """Warns of the search options given that no planner of ``planners`` reads (e.g.
    ``--lr`` for CEM): they would be ignored without a word."""
    unread = unread_options(planners, given)
    if unread:
        flags = ", ".join("--" + name.replace("_", "-") for name in unread)
        named = " or ".join(planners)
        warnings.warn(f"{flags}: not read by the {named} planner, ignored.", stacklevel=3)


_NONE = "none"


def _optional(kind: type) -> typing.Callable[[str], Any]:
    """An argparse type: ``kind`` or the word ``none``."""

    def parse(text: str) -> Any:
        if text.lower() == _NONE:
            return _NONE
        try:
            value = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(
                f"expected {kind.__name__} or 'none', got {text!r}"
            ) from None
        return _finite(text) if kind is float else value

    parse.__name__ = kind.__name__
    return parse


def _finite(text: str) -> float:
    """An argparse type: a finite float (``nan`` and ``inf`` parse as floats, and NaN
    passes every range check after)."""
    value = float(text)
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"expected a finite number, got {text!r}")
    return value


_finite.__name__ = "float"  # argparse's "invalid float value" for text that is no number
