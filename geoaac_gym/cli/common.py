"""What the ``geoaac-gym`` commands share: the common options, options derived from the
library's config dataclasses, the one command skeleton, and how help text is shown.

:func:`add_command_parser` adds a command's parser (its description, written in the command's
module, refilled by :func:`describe`); ``add_*_options`` define each common option once;
:func:`add_dataclass_options` and :func:`config_from_args` map a config dataclass to options
and back; :func:`set_command` makes a function the command: a ``ValueError`` becomes a usage
error (exit status 2, no traceback), Ctrl-C one line on stderr and exit status 130. Nothing
heavy is imported here, so ``geoaac-gym --help`` stays fast.

>>> plain("The :mod:`geoaac_gym.harness.sweep` of ``episodes.jsonl`` (:func:`~a.b.load`)")
'The geoaac_gym.harness.sweep of episodes.jsonl (load)'
"""

from __future__ import annotations

import argparse
import dataclasses
import difflib
import re
import sys
import textwrap
import types
import typing
from collections.abc import Callable, Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any, TypeAlias

from geoaac_gym.utils.resume import option_name
from geoaac_gym.utils.validation import MissingExtraError, check_int

__all__ = [
    "REQUIRED",
    "OptionGroup",
    "Subparsers",
    "add_command_parser",
    "add_dataclass_options",
    "add_episode_options",
    "add_policy_option",
    "add_run_options",
    "add_task_options",
    "check_out",
    "close_matches",
    "config_from_args",
    "describe",
    "interrupted",
    "plain",
    "resolve_task_options",
    "run_command",
    "set_command",
]

#: ``add_run_options(out=REQUIRED)``: ``--out`` has no default.
REQUIRED: Any = object()
#: The bundled policy the evaluation commands use by default.
DEFAULT_POLICY = "metaworld-mt10"
#: Envs stepped together (batched inference) by sweep, eval and compare; the same records as 1.
NUM_ENVS = 10
#: The exit status of a command ended by Ctrl-C (128 + SIGINT, as a shell reports it).
INTERRUPTED = 130
WIDTH = 88  # descriptions are filled to this width
#: What ``add_<name>_parser`` is given: the action of ``ArgumentParser.add_subparsers()``.
Subparsers: TypeAlias = "argparse._SubParsersAction[argparse.ArgumentParser]"
#: Where options are added: a parser or one of its argument groups.
OptionGroup: TypeAlias = "argparse._ActionsContainer"

# --- help text ---------------------------------------------------------------------------------

_ROLE = re.compile(r":[a-z]+(?::[a-z]+)?:`([^`<]*?)(?:\s*<[^>]*>)?`")
_LITERAL = re.compile(r"``(.+?)``", re.DOTALL)


def _role_text(match: re.Match[str]) -> str:
    target = match.group(1).strip()
    return target.rsplit(".", 1)[-1] if target.startswith("~") else target


def plain(text: str) -> str:
    """``text`` with its reST markup rendered as plain text: ``:role:`x``` -> ``x``
    (``~a.b`` -> ``b``), double-backtick literals -> their content, ``::`` -> ``:``."""
    text = _ROLE.sub(_role_text, text)
    text = _LITERAL.sub(lambda m: m.group(1), text)
    return re.sub(r"(\S)::(\s|$)", r"\1:\2", text)


def _fill(paragraph: str) -> str:
    """One paragraph refilled to :data:`WIDTH`; a bullet list item by item."""
    lines = paragraph.splitlines()
    if not lines[0].lstrip().startswith(("* ", "- ")):
        return textwrap.fill(
            " ".join(line.strip() for line in lines), WIDTH, break_on_hyphens=False
        )
    items: list[list[str]] = []
    for line in lines:
        if line.lstrip().startswith(("* ", "- ")):
            items.append([line.strip()[2:]])
        else:
            items[-1].append(line.strip())
    return "\n".join(
        textwrap.fill(
            " ".join(item),
            WIDTH,
            initial_indent="* ",
            subsequent_indent="  ",
            break_on_hyphens=False,
        )
        for item in items
    )


def describe(text: str | None) -> str:
    """``text`` (a command's description, prose) as plain text for ``--help``: any reST
    markup rendered (:func:`plain`), paragraphs and bullet items refilled; doctests, literal
    (indented) blocks and lone ``::`` left out (``--help`` shows the usage)."""
    paragraphs = [p.strip("\n") for p in (text or "").split("\n\n") if p.strip()]
    shown = []
    for p in paragraphs:
        if not (p[:1].isspace() or p.startswith(">>>") or p.strip() == "::"):
            shown.append(_fill(plain(p)))
    return "\n\n".join(shown)


def add_command_parser(
    subparsers: Subparsers,
    name: str,
    description: str,
    *,
    epilog: str | None = None,
    help: str | None = None,
) -> argparse.ArgumentParser:
    """Add the parser of command ``name`` to ``subparsers``: ``description`` is prose or reST
    (rendered by :func:`describe`), the epilog kept as is, the one-line help
    ``COMMANDS[name]``'s unless given."""
    if help is None:
        from geoaac_gym.cli import COMMANDS

        help = COMMANDS[name][1]
    return subparsers.add_parser(
        name,
        help=help,
        description=describe(description),
        epilog=epilog,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )


# --- the common options ------------------------------------------------------------------------


def add_task_options(
    group: OptionGroup,
    *,
    suites: bool = True,
    suite_help: str = "",
    task_help: str = "a task (repeatable)",
) -> None:
    """``--suite SUITE`` (repeatable; unless ``suites=False``) and ``--task TASK`` (repeatable),
    collected into the lists ``args.suite`` and ``args.task``."""
    if suites:
        from geoaac_gym.tasks import SUITES

        names = ", ".join(SUITES)
        group.add_argument(
            "--suite",
            action="append",
            default=[],
            metavar="SUITE",
            help=f"a suite of tasks (repeatable{suite_help}): {names}; '@' suffixes allowed "
            "(e.g. metaworld-mt10@shift-0.3, metaworld-mt10@delay-4)",
        )
    group.add_argument("--task", action="append", default=[], metavar="TASK", help=task_help)


def close_matches(name: str, choices: Iterable[str], n: int = 3) -> list[str]:
    """The names of ``choices`` closest to ``name``: one that ends in ``/name`` first
    (``push-v3`` -> ``metaworld/push-v3``), then :func:`difflib.get_close_matches`'s, then
    those that contain ``name`` (or that it contains).

    >>> close_matches("mt10", ["metaworld-mt10", "metaworld-mt50", "fetch"])
    ['metaworld-mt10']
    >>> close_matches("push-v3", ["metaworld/coffee-push-v3", "metaworld/push-v3"])[0]
    'metaworld/push-v3'
    """
    choices = list(choices)
    low = name.lower()
    tail = [c for c in choices if c.lower().rsplit("/", 1)[-1] == low]
    close = difflib.get_close_matches(name, choices, n=n)
    inside = [c for c in choices if low and (low in c.lower() or c.lower() in low)]
    return list(dict.fromkeys([*tail, *close, *inside]))[:n]


def did_you_mean(name: str, choices: Iterable[str]) -> str:
    """``" Did you mean a or b?"`` (the closest of ``choices``), or ``""``."""
    close = close_matches(name, choices)
    return f" Did you mean {' or '.join(close)}?" if close else ""


def resolve_task_options(
    suites: Sequence[str], tasks: Sequence[str], *, default_suites: Sequence[str] = ()
) -> list[str]:
    """The task names of ``--suite`` and ``--task`` (``default_suites`` when neither is
    given), by :func:`geoaac_gym.envs.collect.resolve_tasks`; an unknown suite or task is a
    ``ValueError`` naming the option and the closest known names (:func:`unknown_task` for
    tasks)."""
    from geoaac_gym.envs.collect import resolve_tasks
    from geoaac_gym.tasks import SUITES, TASKS, split_name

    if not suites and not tasks:
        suites = default_suites
    for suite in suites:
        base = split_name(suite)[0]
        if base not in SUITES and base not in TASKS:
            raise ValueError(
                f"--suite {suite}: unknown suite {base!r}.{did_you_mean(base, SUITES)} "
                f"Suites are {', '.join(SUITES)}"
            )
    for task in tasks:
        base = split_name(task)[0]
        if base not in TASKS and base not in SUITES:
            raise ValueError(f"--task {task}: {unknown_task(base)}")
    return resolve_tasks(suites, tasks)


def unknown_task(base: str) -> str:
    """The error for an unknown task name: the closest known names and how to list them all."""
    from geoaac_gym.tasks import FAMILIES, TASKS

    listing = 'python -c "from geoaac_gym.tasks import TASKS; print(*TASKS, sep=chr(10))"'
    return (
        f"unknown task {base!r}.{did_you_mean(base, TASKS)} Tasks are "
        f"{', '.join(f'{f}/...' for f in FAMILIES)} (e.g. metaworld/push-v3, "
        f"robotics/FetchPush-v4); all {len(TASKS)} of them: {listing}"
    )


def add_policy_option(
    group: OptionGroup, *, default: str | None = DEFAULT_POLICY, positional: bool = False
) -> None:
    """``--policy NAME`` (required when ``default`` is None), or a positional ``policy``."""
    text = (
        "a bundled policy name, a checkpoint directory, or lerobot:DIR (a LeRobot policy's "
        'save_pretrained directory; needs pip install "geoaac-gym[lerobot]", Python >= 3.12)'
    )
    if positional:
        group.add_argument("policy", metavar="POLICY", help=text)
    elif default is None:
        group.add_argument("--policy", required=True, metavar="NAME", help=text)
    else:
        group.add_argument(
            "--policy", default=default, metavar="NAME", help=f"{text} (default {default})"
        )


def add_episode_options(
    group: OptionGroup,
    *,
    episodes: int | None = None,
    seed: int | None = None,
    episodes_help: str = "episodes per task",
    seed_help: str = "the run seed",
) -> None:
    """``--episodes N`` and ``--seed N`` for the commands whose defaults no config holds
    (each left out when its default is None)."""
    if episodes is not None:
        group.add_argument(
            "--episodes",
            type=int,
            default=episodes,
            metavar="N",
            help=f"{episodes_help} (default {episodes})",
        )
    if seed is not None:
        group.add_argument(
            "--seed", type=int, default=seed, metavar="N", help=f"{seed_help} (default {seed})"
        )


def add_run_options(
    group: OptionGroup,
    *,
    out: object = None,
    out_metavar: str = "RUN_DIR",
    out_help: str = "the run directory",
    overwrite: str | None = None,
    backend: bool = False,
    threads: int | None | bool = False,
    threads_note: str = "",
    quiet: str | None = "no progress bar",
) -> None:
    """How a command runs, each option only when asked for:

    * ``--out`` when ``out`` is :data:`REQUIRED` or a default (not None);
    * ``--overwrite`` when ``overwrite`` is its help text;
    * ``--backend inprocess|process|ray``, ``--workers N`` and ``--ray-address ADDRESS``
      when ``backend``;
    * ``--threads N`` when ``threads`` is its default (an int, or None: torch's choice),
      ``threads_note`` said after the default;
    * ``--quiet`` when ``quiet`` is its help text.
    """
    if out is REQUIRED:
        group.add_argument("--out", required=True, metavar=out_metavar, help=out_help)
    elif out is not None:
        group.add_argument(
            "--out", default=str(out), metavar=out_metavar, help=f"{out_help} (default {out})"
        )
    if overwrite is not None:
        group.add_argument("--overwrite", action="store_true", help=overwrite)
    if backend:
        from geoaac_gym.harness.backends import BACKENDS  # light: no torch, no MuJoCo

        group.add_argument(
            "--backend",
            choices=BACKENDS,
            default=None,
            help="where episodes run: in this process, a process pool or Ray workers, with "
            "the same records (default: a process pool of one worker per core, in this "
            "process on one core; GEOAAC_GYM_WORKERS=N sets the count)",
        )
        group.add_argument(
            "--workers",
            type=int,
            default=None,
            metavar="N",
            help="worker processes for --backend process/ray (default: one per core for "
            "process, 1 for ray); N > 1 without --backend runs a process pool",
        )
        group.add_argument(
            "--ray-address",
            metavar="ADDRESS",
            help="the Ray cluster --backend ray joins: its head's host:port, 'auto' (the "
            "cluster `ray start` runs on this machine) or ray://host:port (Ray Client); each "
            "worker takes one of its CPUs (default: RAY_ADDRESS if set, else a private local "
            "Ray of --workers CPUs)",
        )
    if threads is not False:
        shown = "torch's choice" if threads is None else threads
        group.add_argument(
            "--threads",
            type=int,
            default=threads,
            metavar="N",
            help=f"torch threads of this process (default {shown}{threads_note})",
        )
    if quiet is not None:
        group.add_argument("--quiet", action="store_true", help=quiet)


def check_out(path: str | Path) -> None:
    """A ``ValueError`` when the run directory ``path`` cannot be written."""
    from geoaac_gym.harness.rundir import check_writable

    problem = check_writable(Path(path))
    if problem:
        raise ValueError(problem)


# --- options derived from config dataclasses ---------------------------------------------------


def _option_type(hint: Any) -> tuple[type, int | str | None]:
    """(argparse ``type``, ``nargs``) of a field's type: ``X | None`` -> X, ``tuple[X, X]`` -> X, 2."""
    if typing.get_origin(hint) in (typing.Union, types.UnionType):
        kinds = [a for a in typing.get_args(hint) if a is not type(None)]
        if len(kinds) != 1:
            raise TypeError(f"no option type for {hint!r}")
        hint = kinds[0]
    if typing.get_origin(hint) is tuple:
        items = typing.get_args(hint)
        nargs: int | str = "+" if items[-1] is Ellipsis else len(items)
        return items[0], nargs
    if not isinstance(hint, type):
        raise TypeError(f"no option type for {hint!r}")
    return hint, None


def _field_default(cls: type, field: dataclasses.Field, defaults: Mapping[str, Any]) -> Any:
    if field.name in defaults:
        return defaults[field.name]
    if field.default is not dataclasses.MISSING:
        return field.default
    if field.default_factory is not dataclasses.MISSING:
        return field.default_factory()
    raise TypeError(f"{cls.__name__}.{field.name} has no default: give one in defaults=")


def add_dataclass_options(
    group: OptionGroup,
    cls: type,
    *,
    help: Mapping[str, str],
    only: Iterable[str] | None = None,
    exclude: Iterable[str] = (),
    defaults: Mapping[str, Any] | None = None,
    metavar: Mapping[str, Any] | None = None,
    choices: Mapping[str, Iterable[Any]] | None = None,
) -> list[str]:
    """Add an option ``--field-name`` for each field of the dataclass ``cls``, with the field's
    type and default; returns the field names.

    A bool that defaults to False is ``--name`` (store true), one that defaults to True
    ``--no-name``; ``X | None`` takes an X, ``tuple[X, X]`` two; an int's metavar is ``N``.

    Args:
        group: where the options go.
        cls: the config dataclass.
        help: each field's help text ("(default ...)" is appended unless it says its default).
        only: the fields to add (default all) ...
        exclude: ... less these.
        defaults: the defaults a command sets apart from the dataclass's.
        metavar: metavars by field.
        choices: the allowed values by field.
    """
    hints = typing.get_type_hints(cls)
    wanted = None if only is None else set(only)
    defaults, metavar, choices = defaults or {}, metavar or {}, choices or {}
    added = []
    for field in dataclasses.fields(cls):
        if (wanted is not None and field.name not in wanted) or field.name in exclude:
            continue
        default = _field_default(cls, field, defaults)
        kind, nargs = _option_type(hints[field.name])
        text = help[field.name]  # a KeyError: every option needs its help text
        if kind is bool:
            flag = option_name(("no_" if default else "") + field.name)
            action = "store_false" if default else "store_true"
            group.add_argument(flag, dest=field.name, action=action, default=default, help=text)
        else:
            if "default" not in text:
                text = f"{text} (default {'none' if default is None else default})"
            options: dict[str, Any] = {"type": kind, "default": default, "help": text}
            if nargs is not None:
                options["nargs"] = nargs
            if field.name in metavar or kind is int:
                options["metavar"] = metavar.get(field.name, "N")
            if field.name in choices:
                options["choices"] = tuple(choices[field.name])
            group.add_argument(option_name(field.name), dest=field.name, **options)
        added.append(field.name)
    return added


def config_from_args(cls: type, args: argparse.Namespace, **values: Any) -> Any:
    """``cls(...)`` from the parsed options of :func:`add_dataclass_options` (lists become
    tuples) and ``values``; a field with neither keeps its default. A ``ValueError`` of the
    dataclass names the option: ``episodes must be ...`` -> ``--episodes must be ...``."""
    kwargs, flags = {}, {}
    for field in dataclasses.fields(cls):
        if field.name in values:
            kwargs[field.name] = values[field.name]
        elif hasattr(args, field.name):
            value = getattr(args, field.name)
            kwargs[field.name] = tuple(value) if isinstance(value, list) else value
            flags[field.name] = option_name(field.name)
    try:
        return cls(**kwargs)
    except ValueError as exc:
        message = str(exc)
        for name, flag in flags.items():
            if message.startswith(name + " "):
                message = flag + message[len(name) :]
                break
        raise ValueError(message) from exc


# --- the command skeleton ----------------------------------------------------------------------


def _check_run_options(args: argparse.Namespace) -> None:
    """The options of :func:`add_run_options`: numbers in range, a backend that can run, a
    Ray address (``--ray-address``, else ``RAY_ADDRESS``) that answers; a ``--backend`` or
    ``--workers`` left out is set to the machine's
    (:func:`~geoaac_gym.harness.cores.resolve_backend`)."""
    from geoaac_gym.harness.cores import resolve_backend

    threads = getattr(args, "threads", None)
    if threads is not None:
        check_int(threads, "--threads", 1)
    if not hasattr(args, "backend"):
        return
    if args.workers is not None:
        check_int(args.workers, "--workers", 1)
    if args.backend == "inprocess" and args.workers not in (None, 1):
        raise ValueError("--workers > 1 needs --backend process or ray")
    args.backend, args.workers = resolve_backend(args.backend, args.workers)
    backend = args.backend
    address = getattr(args, "ray_address", None)
    if address is not None and backend != "ray":
        raise ValueError(f"--ray-address {address} needs --backend ray")
    if address is not None and not address.strip():
        raise ValueError("--ray-address must be an address, got ''")
    if backend == "ray":
        try:
            import ray  # noqa: F401
        except ImportError:
            raise ValueError("--backend ray needs Ray: pip install 'geoaac-gym[ray]'") from None
        from geoaac_gym.harness.backends import check_ray_address, ray_address

        check_ray_address(ray_address(address))  # before anything runs: fail fast


def _new_dirs(args: argparse.Namespace) -> list[Path]:
    """The directories of ``--out`` (and ``--video``) that do not exist yet, deepest first:
    those a failed command may remove again."""
    created = []
    for name in ("out", "video"):
        value = getattr(args, name, None)
        if not isinstance(value, str | Path):
            continue
        path = Path(value).absolute()
        while not path.exists() and path != path.parent:
            created.append(path)
            path = path.parent
    return created


def _remove_empty(dirs: Sequence[Path]) -> None:
    """Remove those of ``dirs`` (deepest first) that are empty directories."""
    for path in dirs:
        try:
            path.rmdir()  # only an empty directory
        except OSError:
            pass


#: What an interrupted command keeps: a ``str.format`` template of the parsed arguments, or a
#: function of them that also says what a rerun does.
Saved = str | Callable[[argparse.Namespace], str]


def interrupted(saved: str | None = None, *, resume: bool = True) -> int:
    """Say on stderr that Ctrl-C ended the command: how far the current job got (its
    :class:`~geoaac_gym.utils.progress.JobCount`, when a job registered one), ``saved`` (what
    is kept) and, with ``resume``, that rerunning resumes; returns :data:`INTERRUPTED` (130)."""
    from geoaac_gym.utils.progress import current_job

    job = current_job()
    parts = [job.interrupt_line() if job is not None else "interrupted"]
    if saved:
        parts.append(saved)
    if resume:
        parts.append("rerun the same command to resume")
    print("; ".join(parts), file=sys.stderr, flush=True)
    return INTERRUPTED


def run_command(
    parser: argparse.ArgumentParser,
    body: Callable[[argparse.Namespace], int | None],
    args: argparse.Namespace,
    errors: tuple[type[BaseException], ...] = (ValueError,),
    saved: Saved | None = None,
) -> int:
    """Check the run options, set the torch threads (``--threads``), run ``body(args)``; one of
    ``errors`` (a bad value, an unknown name, a run directory in use) ends the command with
    ``parser.error(message)``: exit status 2, no traceback. A failed command removes the
    ``--out`` directories it created, if it wrote nothing into them. Ctrl-C ends it with
    :func:`interrupted` (``saved``, formatted with the arguments: what is kept). Returns the
    exit status."""
    from geoaac_gym.utils.progress import track

    track(None)
    created = _new_dirs(args)
    usage_errors: tuple[type[BaseException], ...] = (*errors, MissingExtraError)
    try:
        _check_run_options(args)
        if getattr(args, "threads", None) is not None:
            import torch

            torch.set_num_threads(args.threads)
        return int(body(args) or 0)
    except KeyboardInterrupt:
        _remove_empty(created)
        if callable(saved):  # it says what a rerun does too
            return interrupted(saved(args), resume=False)
        return interrupted(saved.format(**vars(args)) if saved else None)
    except usage_errors as exc:  # a missing extra says how to install it
        _remove_empty(created)
        parser.error(str(exc))  # raises SystemExit(2)
    except BaseException:
        _remove_empty(created)
        raise


def set_command(
    parser: argparse.ArgumentParser,
    body: Callable[[argparse.Namespace], int | None],
    errors: tuple[type[BaseException], ...] = (ValueError,),
    *,
    saved: Saved | None = None,
) -> argparse.ArgumentParser:
    """Make ``body`` (parsed arguments -> exit status) the command of ``parser``, run by
    :func:`run_command`; ``saved`` says what an interrupted run keeps (``str.format``-ed with
    the parsed arguments: ``"finished episodes are saved in {out}"``, or a function of them
    that also says what a rerun does); returns ``parser``."""
    parser.set_defaults(func=lambda args: run_command(parser, body, args, errors, saved))
    return parser
