"""The one resume rule of the long-running commands, and what a refused rerun is told.

Running a command again continues the run it finds in its output directory (it says so in
one line: "resuming: 420/1000 episodes already done"); ``--overwrite`` starts over. An
option that changes what the run records must match the run it continues: a rerun that
changes one is refused with an error that names each such option and both values
(:func:`changed_settings`). Options that change only how the run goes (``--num-envs`` of an
evaluation, ``--save-every``, ``--threads``) may differ.

>>> changed_settings({"episodes": 2, "seed": 0}, {"episodes": 3, "seed": 0})
'--episodes (2 there, 3 now)'
>>> changed_settings({"tasks": ["a"]}, {"tasks": ["b"]}, {"tasks": "--task"})
"--task (['a'] there, ['b'] now)"
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from geoaac_gym.utils.progress import Progress

__all__ = ["changed_settings", "option_name", "say_resuming"]


def option_name(field: str) -> str:
    """The command-line option of a config field: ``num_envs`` -> ``--num-envs``."""
    return "--" + field.replace("_", "-")


def changed_settings(
    saved: Mapping[str, Any], wanted: Mapping[str, Any], names: Mapping[str, str] | None = None
) -> str:
    """The settings whose value in ``saved`` (the run there) is not the one in ``wanted``
    (this run), each as ``"OPTION (saved there, wanted now)"``, joined by ``", "`` (``""``
    when none differs); a setting only one of them holds is ``None`` in the other. A setting
    is named by ``names``, else by its option (:func:`option_name`)."""
    names = names or {}
    keys = [*wanted, *(key for key in saved if key not in wanted)]
    return ", ".join(
        f"{names.get(key, option_name(key))} ({saved.get(key)!r} there, {wanted.get(key)!r} now)"
        for key in keys
        if saved.get(key) != wanted.get(key)
    )


def say_resuming(bar: Progress) -> None:
    """Write above ``bar`` how much of its job a resumed run finds done (``"resuming:
    420/1000 steps already done"``, :meth:`~geoaac_gym.utils.progress.JobCount.resume_line`);
    nothing for a fresh run."""
    line = None if bar.job is None else bar.job.resume_line()
    if line:
        bar.write(line)
