"""What a sweep evaluates (:class:`SweepSpec`), checked once, and what it says before it runs.

A spec's selectors are built when it is made, so that a bad name fails there. A selector
that is, on some of its tasks, the same rule as another selector of the sweep
(:meth:`~geoaac_gym.selectors.HorizonSelector.same_rule_as`: ``geoaac-latency`` without
async latency decides as ``geoaac``) is not run on those tasks (:attr:`SweepSpec.same_rules`):
its episodes would be the other's, record for record. :func:`sweep_notes` says so, and names
each learned rule the sweep runs on another policy than the one it was trained for
(:func:`learned_transfers`).
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Iterable, Sequence
from typing import TYPE_CHECKING, Any

from geoaac_gym.policies.pretrained import policy_name
from geoaac_gym.tasks import Latency, TaskName, task_spec
from geoaac_gym.utils.validation import check_int, check_known_keys

if TYPE_CHECKING:
    from geoaac_gym.selectors import HorizonSelector

__all__ = ["SweepSpec", "control_source", "learned_transfers", "sweep_notes"]


def _check_task(task: object) -> str:
    """``task`` if it names a known task with valid ``@perturbation`` / latency suffixes."""
    from geoaac_gym.envs.perturbations import parse_perturbation

    if not isinstance(task, str):
        raise ValueError(f"tasks must hold task names, got {task!r}")
    try:
        task_spec(task)
        for perturbation in TaskName.parse(task).perturbations:
            parse_perturbation(perturbation)
    except ValueError as exc:
        raise ValueError(f"tasks: {exc}") from None
    return task


def _built_selector(name: object) -> HorizonSelector:
    """The selector ``name`` names, built once so that a bad name fails with the spec."""
    from geoaac_gym.selectors import make_selector

    if not isinstance(name, str):
        raise ValueError(f"selectors must hold selector names, got {name!r}")
    try:
        return make_selector(name)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"selectors: {exc}") from None


def control_source(name: str) -> str | None:
    """The ``of`` of a ``shuffled[of=...]`` selector name that the sweep fills (no
    ``horizons=``); ``None`` for any other name.

    >>> control_source("shuffled[of=geoaac]"), control_source("shuffled[of=ms,horizons=4:1]")
    ('geoaac', None)
    """
    from geoaac_gym.selectors import parse_selector_name

    base, options = parse_selector_name(name)
    if base.strip().lower() != "shuffled" or "horizons" in options:
        return None
    return str(options.get("of"))


def _latency_words(latency: Latency | None) -> str:
    """How a task runs its chunks, in words: ``"without latency"``, ``"hold latency (@delay-4)"``."""
    if latency is None:
        return "without latency"
    if latency.mode == "hold":
        return f"hold latency (@{latency.suffix})"
    return f"@{latency.suffix} (no delay)" if not latency.delay else f"@{latency.suffix}"


def _same_rules(
    tasks: Sequence[str], selectors: Sequence[str], built: Sequence[HorizonSelector]
) -> dict[tuple[str, str], str]:
    """``{(task, label): the label of the selector of the sweep it is the same rule as there}``;
    a ``ValueError`` when that rule is not a selector of the sweep. A control of a method
    that is another's rule on a task is that one's control there."""
    from geoaac_gym.selectors import Shuffled

    labels = {name: selector.label for name, selector in zip(selectors, built, strict=True)}
    present = set(labels.values())
    out: dict[tuple[str, str], str] = {}
    controls = [(n, s) for n, s in zip(selectors, built, strict=True) if control_source(n)]
    rules = [(n, s) for n, s in zip(selectors, built, strict=True) if not control_source(n)]
    for task in tasks:
        latency = TaskName.parse(task).latency
        for name, selector in [*rules, *controls]:
            of = control_source(name)
            if of is None:
                same = selector.same_rule_as(latency)
            else:
                source = out.get((task, of))
                same = None if source is None else Shuffled.describe({"of": source}).label
            if same is None or same == labels[name]:
                continue
            if same not in present:
                raise ValueError(
                    f"selectors: {name!r} is the same rule as {same!r} on {task} (under "
                    f"{_latency_words(latency)}): add {same!r} to the selectors (the sweep then "
                    f"runs that rule once, under its label) or leave {name!r} out"
                )
            out[task, labels[name]] = same
    return out


@dataclasses.dataclass(frozen=True)
class SweepSpec:
    """What a sweep evaluates; everything an episode's record depends on, besides the code.

    Attributes:
        policy: a bundled policy name or a checkpoint directory
            (:func:`geoaac_gym.policies.load`).
        tasks: task names (``"metaworld/push-v3"``, ``"metaworld/push-v3@shift-0.2"``).
        selectors: selector names for :func:`~geoaac_gym.selectors.make_selector`
            (``"fixed-8"``, ``"geoaac"``, ``"ms"``, ``"sa"``); their labels must differ.
        episodes: episodes per (task, selector); episode ``i`` is reset with
            ``episode_seed(seed, i)`` for every selector (paired episodes).
        seed: the run seed.
        num_envs: envs stepped side by side in one :func:`evaluate` call (batched
            inference); does not change the records.
        stop_on_success: end an episode at its first successful step.
        max_episode_steps: the episode limit; ``None``: the task's.

    >>> import json
    >>> spec = SweepSpec("ckpt", ["metaworld/reach-v3"], ["fixed-8", "geoaac"], episodes=4)
    >>> SweepSpec.from_dict(json.loads(json.dumps(spec.to_dict()))) == spec
    True
    >>> spec.methods
    ('fixed-8', 'geoaac')
    >>> tasks = ["metaworld/reach-v3@delay-4", "metaworld/reach-v3@async-4"]
    >>> SweepSpec("ckpt", tasks, ["geoaac", "geoaac-latency"], episodes=4).same_rules
    {('metaworld/reach-v3@delay-4', 'geoaac-latency'): 'geoaac'}
    """

    policy: str
    tasks: tuple[str, ...]
    selectors: tuple[str, ...]
    episodes: int
    seed: int = 1000
    num_envs: int = 1
    stop_on_success: bool = True
    max_episode_steps: int | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "policy", policy_name(self.policy))
        for name in ("tasks", "selectors"):
            value = getattr(self, name)
            if isinstance(value, str) or not isinstance(value, Sequence):
                raise ValueError(f"{name} must be a list of names, got {value!r}")
            if not value:
                raise ValueError(f"{name} must name at least one {name[:-1]}, got none")
            if len(set(value)) != len(value):
                raise ValueError(f"{name} must not repeat a name, got {list(value)!r}")
            object.__setattr__(self, name, tuple(value))
        for task in self.tasks:
            _check_task(task)
        built = [_built_selector(s) for s in self.selectors]
        labels = [s.label for s in built]
        for selector in self.selectors:
            of = control_source(selector)
            if of is not None and of not in labels:
                raise ValueError(
                    f"selectors: {selector!r} draws the horizons of {of!r}, which is not a "
                    f"selector of this sweep: add {of!r} to the selectors, or give the control "
                    f"its horizon counts (shuffled[of={of},horizons=h:count/...])"
                )
        if len(set(labels)) != len(labels):
            raise ValueError(
                f"selectors {list(self.selectors)!r} name the same selector twice (labels {labels})"
            )
        check_int(self.episodes, "episodes", 1)
        check_int(self.seed, "seed", 0)
        check_int(self.num_envs, "num_envs", 1)
        if not isinstance(self.stop_on_success, bool):
            raise ValueError(f"stop_on_success must be a bool, got {self.stop_on_success!r}")
        if self.max_episode_steps is not None:
            check_int(self.max_episode_steps, "max_episode_steps", 1)
        object.__setattr__(self, "_same_rules", _same_rules(self.tasks, self.selectors, built))

    @functools.cached_property
    def methods(self) -> tuple[str, ...]:
        """The selectors' labels (``EvaluationResult.selector``), the ``method`` of a record."""
        from geoaac_gym.selectors import method_spec

        return tuple(method_spec(s).label for s in self.selectors)

    @property
    def same_rules(self) -> dict[tuple[str, str], str]:
        """``{(task, method): the method of this sweep it is the same rule as on that task}``:
        the (task, method) pairs the sweep does not run (the other's episodes stand for them)."""
        same: dict[tuple[str, str], str] = self.__dict__["_same_rules"]
        return same

    @property
    def total_episodes(self) -> int:
        """Episodes of the grid the sweep runs: tasks × selectors × episodes, less those of
        :attr:`same_rules`."""
        return (len(self.tasks) * len(self.selectors) - len(self.same_rules)) * self.episodes

    def to_dict(self) -> dict[str, Any]:
        """A JSON-serialisable dict (lists for the tuples)."""
        data = dataclasses.asdict(self)
        data["tasks"], data["selectors"] = list(self.tasks), list(self.selectors)
        return data

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> SweepSpec:
        """The spec of :meth:`to_dict`'s dict; unknown keys are an error."""
        check_known_keys(data, "SweepSpec", (f.name for f in dataclasses.fields(cls)))
        return cls(**data)


def _where(tasks: Sequence[str], every: Sequence[str]) -> str:
    """``"on all 10 tasks"``, ``"on metaworld/reach-v3@delay-4"``, ``"on a, b and 3 more"``."""
    if len(tasks) == len(every) and len(every) > 1:
        return f"on all {len(every)} tasks"
    shown = ", ".join(tasks[:2])
    return f"on {shown}" + (f" and {len(tasks) - 2} more" if len(tasks) > 2 else "")


def sweep_notes(spec: SweepSpec) -> list[str]:
    """The lines a sweep prints before it runs: each selector it does not run on some tasks
    (:attr:`SweepSpec.same_rules`) and why, and each learned rule it runs on another policy
    than its own (:func:`learned_transfers`).

    >>> tasks = ["metaworld/reach-v3@delay-4", "metaworld/push-v3@delay-4"]
    >>> print(*sweep_notes(SweepSpec("ckpt", tasks, ["geoaac", "geoaac-latency"], 2)))
    not running geoaac-latency on all 2 tasks: under hold latency (@delay-4) it is the same rule as geoaac, which this sweep runs (its episodes would be geoaac's, record for record)
    """
    groups: dict[tuple[str, str], list[str]] = {}
    for (task, method), same in spec.same_rules.items():
        groups.setdefault((method, same), []).append(task)
    lines = []
    for (method, same), tasks in groups.items():
        words = " or ".join(dict.fromkeys(_latency_words(TaskName.parse(t).latency) for t in tasks))
        lines.append(
            f"not running {method} {_where(tasks, spec.tasks)}: under {words} it is the same "
            f"rule as {same}, which this sweep runs (its episodes would be {same}'s, record "
            "for record)"
        )
    for method, trained in learned_transfers(spec.policy, spec.selectors).items():
        lines.append(
            f"{method} is a transfer: it was trained on the chunks of the policy {trained}, "
            f"and runs here on {spec.policy}"
        )
    return lines


def learned_transfers(policy: str, selectors: Iterable[str]) -> dict[str, str]:
    """``{label: the policy it was trained on}`` of the learned rules among ``selectors``
    whose export's training metadata names another policy than ``policy`` (a rule whose
    export cannot be read here, or that names none, is left out).

    >>> learned_transfers("metaworld-mt10-multimodal", ["geoaac", "learned[path=mt10]"])
    {'learned[path=mt10]': 'metaworld-mt10'}
    >>> learned_transfers("metaworld-mt10", ["learned[path=mt10]"])
    {}
    """
    from geoaac_gym.selectors import LearnedHorizon, MethodKind, make_selector, method_spec

    out = {}
    for name in selectors:
        try:
            if method_spec(name).kind is not MethodKind.LEARNED:
                continue
            selector = make_selector(name)
        except ValueError:
            continue
        trained = selector.trained_policy if isinstance(selector, LearnedHorizon) else None
        if trained is not None and not _same_policy(trained, policy):
            out[selector.label] = trained
    return out


def _same_policy(first: str, second: str) -> bool:
    """Whether two policy arguments name one checkpoint (the same name, or one directory)."""
    if first == second:
        return True
    from geoaac_gym.policies.pretrained import resolve_checkpoint

    try:
        return resolve_checkpoint(first).resolve() == resolve_checkpoint(second).resolve()
    except ValueError:
        return False
