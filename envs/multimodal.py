"""Multimodal scripted demonstrations: several distinct ways to do a MetaWorld task.

:class:`MultimodalExpert` wraps the scripted expert of a MetaWorld task and, per episode,
draws an :class:`EpisodePlan`: a path strategy of :data:`STRATEGIES` (``"direct"``, a detour
to the left or right of the line to the expert's first approach point, or a ``"high"``
approach) and, independently, pauses. The distributions are :class:`MultimodalParams`; the
strategies, pauses and measured success rates are described in ``envs/DEMONSTRATIONS.md``
("Multimodal demonstrations"). For ``geoaac-gym collect --demo-style multimodal``.

An episode's plan depends on its seed alone (:func:`plan_rng`, a stream of its own).

>>> expert = MultimodalExpert("metaworld/reach-v3", 7)
>>> expert.reset()
>>> expert.strategy in STRATEGIES
True
>>> again = MultimodalExpert("metaworld/reach-v3", 7)
>>> again.reset()
>>> again.info() == expert.info()
True
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np

from geoaac_gym.envs.experts import MetaWorldExpert
from geoaac_gym.tasks import split_name
from geoaac_gym.utils.validation import check_int

__all__ = [
    "APPROACHES",
    "PLAN_STREAM",
    "STRATEGIES",
    "Approach",
    "EpisodePlan",
    "MultimodalExpert",
    "MultimodalParams",
    "approach_of",
    "draw_plan",
    "plan_rng",
    "via_point",
]

#: The path strategies, in the order the generator indexes them.
STRATEGIES = ("direct", "detour-left", "detour-right", "high")

#: The stream key that separates the plan generator from the env's and DART's.
PLAN_STREAM = 0x3D0DE

# Where via-points may lie: inside MetaWorld's mocap box ([-0.5, 0.5] x [0.4, 1] x
# [0.05, 0.5]) with a margin, so a via-point can always be reached.
_VIA_LOW = np.array([-0.45, 0.42, 0.06])
_VIA_HIGH = np.array([0.45, 0.95, 0.48])


def plan_rng(seed: int) -> np.random.Generator:
    """The plan generator of an episode reset with ``seed`` (a stream of its own)."""
    return np.random.default_rng(np.random.SeedSequence([check_int(seed, "seed"), PLAN_STREAM]))


# --- where each expert goes first -------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Approach:
    """The scripted expert's first approach point, ``obs[target] + (dx, dy, clearance)``: where
    the policy in ``metaworld/policies`` moves the hand before it descends or pushes (its
    ``_desired_pos`` first branch)."""

    target: tuple[int, int] = (4, 7)  #: obs slice of the object (4:7) or goal (36:39)
    offset: tuple[float, float] = (0.0, 0.0)  #: xy offset of the approach point
    clearance: float = 0.2  #: height of the approach point above the target
    #: A detour via-point stays this far (xy) from ``obs[target] + keep_center``, where the
    #: expert would skip its approach and descend at once (door-open's drops onto the handle
    #: within 0.12 m of it, from either side).
    keep_out: float = 0.0
    keep_center: tuple[float, float] = (0.0, 0.0)

    def point(self, obs: np.ndarray) -> np.ndarray:
        """The approach point in the state ``obs``."""
        lo, hi = self.target
        return np.asarray(obs[lo:hi], dtype=np.float64) + np.array([*self.offset, self.clearance])

    def keep_out_center(self, obs: np.ndarray) -> np.ndarray:
        """The xy centre of the region a detour via-point must stay out of."""
        lo, _ = self.target
        return np.asarray(obs[lo : lo + 2], dtype=np.float64) + np.asarray(self.keep_center)


#: The MT10 experts' approach points (from their ``_desired_pos``); other tasks: the default.
APPROACHES: dict[str, Approach] = {
    "reach-v3": Approach(target=(36, 39), clearance=0.0),  # straight to the goal
    "push-v3": Approach(offset=(-0.005, 0.0), clearance=0.2),
    "pick-place-v3": Approach(offset=(-0.005, 0.0), clearance=0.1),
    "door-open-v3": Approach(
        offset=(0.01, 0.02), clearance=0.2, keep_out=0.15, keep_center=(-0.05, 0.0)
    ),
    "drawer-open-v3": Approach(clearance=0.28, keep_out=0.09),
    "drawer-close-v3": Approach(offset=(0.0, -0.075), clearance=0.21),
    "button-press-topdown-v3": Approach(clearance=0.1),
    "peg-insert-side-v3": Approach(clearance=0.3),
    "window-open-v3": Approach(offset=(-0.03, -0.03), clearance=0.22),
    "window-close-v3": Approach(offset=(0.03, -0.03), clearance=0.17),
}


def approach_of(env_name: str) -> Approach:
    """The :class:`Approach` of a MetaWorld task (``"push-v3"``); a generic one off MT10."""
    return APPROACHES.get(env_name, Approach())


# --- the plan ----------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class MultimodalParams:
    """The distributions a plan is drawn from (lengths in metres, times in env steps)."""

    detour_offset: tuple[float, float] = (0.08, 0.15)  #: lateral offset m ~ U(lo, hi)
    detour_fraction: tuple[float, float] = (0.3, 0.6)  #: where along the line, f ~ U
    height_jitter: float = 0.02  #: detour via-point height + U(-j, j)
    high_lift: tuple[float, float] = (0.08, 0.15)  #: raise of the high via-point ~ U
    high_fraction: tuple[float, float] = (0.7, 1.0)  #: where along the line, f ~ U
    via_tolerance: float = 0.02  #: the via phase ends within this distance ...
    via_max_steps: int = 80  #: ... or after this many moving steps
    via_gain: float = 10.0  #: proportional gain toward the via-point (push's p)
    pause_prob: float = 0.5  #: probability that an episode has pauses
    max_pauses: int = 2  #: 1 .. max_pauses pauses, uniformly
    pause_length: tuple[int, int] = (5, 25)  #: steps, uniform, inclusive
    pause_window: tuple[int, int] = (10, 80)  #: pause starts ~ U{lo .. hi - 1}: mid-task
    #: A pause due within this many steps after the gripper command changed waits
    #: until then: a pause mid-grasp would let the fingers close before the object is between
    #: them (peg-insert-side closes while still descending).
    pause_settle: int = 20

    def __post_init__(self) -> None:
        for name in ("detour_offset", "detour_fraction", "high_lift", "high_fraction"):
            lo, hi = getattr(self, name)
            if not 0 <= lo <= hi:
                raise ValueError(f"{name} must be (lo, hi) with 0 <= lo <= hi")
        if not 0 <= self.pause_prob <= 1:
            raise ValueError(f"pause_prob must be in [0, 1], got {self.pause_prob!r}")
        if self.max_pauses < 1 or self.via_max_steps < 0 or self.pause_settle < 0:
            raise ValueError("max_pauses must be >= 1, via_max_steps and pause_settle >= 0")
        if not 1 <= self.pause_length[0] <= self.pause_length[1]:
            raise ValueError(f"pause_length must be 1 <= lo <= hi, got {self.pause_length!r}")
        if not 0 <= self.pause_window[0] < self.pause_window[1]:
            raise ValueError(f"pause_window must be 0 <= lo < hi, got {self.pause_window!r}")


@dataclasses.dataclass(frozen=True)
class EpisodePlan:
    """One episode's draw: the strategy, its magnitudes and the pause schedule."""

    strategy: str
    fraction: float  #: where along the hand-to-approach line the via-point lies
    offset: float  #: lateral offset (detours), metres
    height: float  #: detours: height jitter; high: the lift; metres
    #: ``(earliest start step, length)``, in order, disjoint; a start may be postponed (see
    #: ``MultimodalParams.pause_settle``): ``MultimodalExpert.info()["pauses"]`` are the real.
    pauses: tuple[tuple[int, int], ...]


def _uniform(rng: np.random.Generator, bounds: tuple[float, float]) -> float:
    return float(rng.uniform(bounds[0], bounds[1]))


def _draw_pauses(rng: np.random.Generator, p: MultimodalParams) -> tuple[tuple[int, int], ...]:
    """A pause schedule; always draws the same number of values (a fixed stream layout)."""
    has = rng.random() < p.pause_prob
    count = int(rng.integers(1, p.max_pauses + 1))
    lengths = rng.integers(p.pause_length[0], p.pause_length[1] + 1, size=p.max_pauses)
    starts = np.sort(rng.integers(p.pause_window[0], p.pause_window[1], size=p.max_pauses))
    if not has:
        return ()
    pauses: list[tuple[int, int]] = []
    for start, length in zip(starts[:count], lengths[:count], strict=True):
        if pauses:  # keep them disjoint: a later one starts after the previous ends
            start = max(int(start), pauses[-1][0] + pauses[-1][1] + 1)
        pauses.append((int(start), int(length)))
    return tuple(pauses)


def draw_plan(
    rng: np.random.Generator, params: MultimodalParams, strategy: str | None = None
) -> EpisodePlan:
    """Draw an episode plan; ``strategy`` fixes the strategy (the rest is drawn as usual).

    Every value is drawn whatever the strategy, so a fixed strategy and a drawn one see the
    same magnitudes and pauses from the same generator state.
    """
    index = int(rng.integers(len(STRATEGIES)))
    detour_f = _uniform(rng, params.detour_fraction)
    offset = _uniform(rng, params.detour_offset)
    jitter = _uniform(rng, (-params.height_jitter, params.height_jitter))
    high_f = _uniform(rng, params.high_fraction)
    lift = _uniform(rng, params.high_lift)
    pauses = _draw_pauses(rng, params)
    name = STRATEGIES[index] if strategy is None else strategy
    if name == "high":
        return EpisodePlan(name, high_f, 0.0, lift, pauses)
    if name == "direct":
        return EpisodePlan(name, 0.0, 0.0, 0.0, pauses)
    return EpisodePlan(name, detour_f, offset, jitter, pauses)


def via_point(
    plan: EpisodePlan,
    hand: np.ndarray,
    approach: np.ndarray,
    keep_center: np.ndarray | None = None,
    keep_out: float = 0.0,
) -> np.ndarray | None:
    """The via-point of ``plan`` from the first state (``None`` for ``direct``).

    ``approach`` is the expert's first approach point; a detour via-point is pushed out
    radially to ``keep_out`` from ``keep_center`` (xy) when it falls closer.
    """
    if plan.strategy == "direct":
        return None
    on_line = hand + plan.fraction * (approach - hand)
    if plan.strategy == "high":
        # Above both the start and the approach point: a line that descends (the object
        # under the hand) would otherwise leave the via-point barely above the start.
        top = max(float(hand[2]), float(approach[2])) + plan.height
        return np.clip(np.array([on_line[0], on_line[1], top]), _VIA_LOW, _VIA_HIGH)
    d = (approach - hand)[:2]
    norm = float(np.linalg.norm(d))
    # Target right under the hand: no line to step beside; take "away from the base" (+y).
    d = d / norm if norm > 0.01 else np.array([0.0, 1.0])
    left = np.array([-d[1], d[0]])  # +90 degrees: the left side, looking along d from above
    side = 1.0 if plan.strategy == "detour-left" else -1.0
    via = on_line + np.array([*(side * plan.offset * left), plan.height])
    if keep_center is not None and keep_out > 0:
        away = via[:2] - keep_center
        dist = float(np.linalg.norm(away))
        if dist < keep_out:
            away = away / dist if dist > 1e-9 else -d  # on the centre: back toward the hand
            via[:2] = keep_center + keep_out * away
    return np.clip(via, _VIA_LOW, _VIA_HIGH)


# --- the expert ---------------------------------------------------------------------------------


def _env_name(task: str) -> str:
    """``"metaworld/push-v3@shift-0.3"`` or ``"push-v3"`` -> ``"push-v3"``."""
    base, _ = split_name(task)
    family, sep, name = base.partition("/")
    if not sep:
        return family
    if family != "metaworld":
        raise ValueError(
            f"multimodal demonstrations are for MetaWorld tasks (metaworld/<name>); got {task!r}"
        )
    return name


def _as_rng(rng: np.random.Generator | int | None) -> np.random.Generator:
    if isinstance(rng, np.random.Generator):
        return rng
    return np.random.default_rng() if rng is None else plan_rng(rng)


class MultimodalExpert:
    """A MetaWorld scripted expert that takes one of several paths per episode, and pauses.

    Call :meth:`reset` at every episode start (it draws the plan), then ``expert(obs)`` every
    step from the reset's observation on: the via-point is placed from the first observation
    and the step count times the pauses. Until the via-point is reached (within
    ``via_tolerance``, or after ``via_max_steps`` moving steps) the hand heads for it with
    the expert's gripper command, then the expert acts; a pause is zero deltas with the last
    gripper command held. :meth:`info` describes the current episode.

    Args:
        task: ``"metaworld/<name>-v3"`` (a perturbation suffix is allowed) or ``"<name>-v3"``.
        rng: the plan generator: a ``numpy.random.Generator``, or an int seed (through
            :func:`plan_rng`), or ``None`` (fresh entropy: not reproducible).
        strategy: fix the strategy (one of :data:`STRATEGIES`); ``None``: draw it per episode
            (uniformly).
        params: the plan distributions; default :class:`MultimodalParams()`.
    """

    def __init__(
        self,
        task: str,
        rng: np.random.Generator | int | None = None,
        strategy: str | None = None,
        params: MultimodalParams | None = None,
    ) -> None:
        if strategy is not None and strategy not in STRATEGIES:
            raise ValueError(f"unknown strategy {strategy!r}; choose from {', '.join(STRATEGIES)}")
        self.env_name = _env_name(task)
        self._expert = MetaWorldExpert(self.env_name)
        self.name = f"multimodal/{self._expert.name}"
        self.approach = approach_of(self.env_name)
        self.params = params or MultimodalParams()
        self.fixed_strategy = strategy
        self._rng = _as_rng(rng)
        self.plan: EpisodePlan | None = None
        self._clear()

    def _clear(self) -> None:
        self._step = 0  # env steps since the reset
        self._via: np.ndarray | None = None
        self._via_steps = 0  # moving steps spent toward the via-point
        self._via_done = False
        self._reached = False
        self._grip: float | None = None  # the last gripper command given
        self._grip_changed = -(10**9)  # the step at which the command last changed
        self._next_pause = 0  # index into plan.pauses
        self._pause_left = 0  # steps left of the pause in progress
        self._pauses: list[tuple[int, int]] = []  # (start, length) as executed

    @property
    def strategy(self) -> str | None:
        """The current episode's strategy (``None`` before the first plan)."""
        return None if self.plan is None else self.plan.strategy

    def reset(self, rng: np.random.Generator | int | None = None) -> None:
        """Start an episode: draw its plan (from ``rng`` when given, which then stays)."""
        if rng is not None:
            self._rng = _as_rng(rng)
        self.plan = draw_plan(self._rng, self.params, self.fixed_strategy)
        self._clear()

    def info(self) -> dict[str, Any]:
        """The current episode's plan, JSON-ready: strategy, magnitudes, via-point, pauses
        (before any :meth:`reset`, it draws the plan first)."""
        if self.plan is None:
            self.reset()
        plan = self.plan
        assert plan is not None
        return {
            "strategy": plan.strategy,
            "fraction": plan.fraction,
            "offset": plan.offset,
            "height": plan.height,
            "via_point": None if self._via is None else [float(v) for v in self._via],
            "via_steps": self._via_steps,
            "via_reached": self._reached,
            "pauses": [list(p) for p in self._pauses],
            "planned_pauses": [list(p) for p in plan.pauses],
        }

    def __call__(self, obs: Any) -> np.ndarray:
        if self.plan is None:
            self.reset()
        plan = self.plan
        assert plan is not None
        obs = np.asarray(obs, dtype=np.float64)
        hand = obs[0:3]
        if self._step == 0:
            a = self.approach
            self._via = via_point(plan, hand, a.point(obs), a.keep_out_center(obs), a.keep_out)
            self._via_done = self._via is None
        step, self._step = self._step, self._step + 1
        expert = self._expert(obs)
        if self._pausing(step):
            grip = float(expert[3]) if self._grip is None else self._grip
            action = np.array([0.0, 0.0, 0.0, grip], dtype=np.float32)
        elif not self._via_done and self._toward_via(hand):
            move = np.clip(self.params.via_gain * (self._via - hand), -1.0, 1.0)
            action = np.append(move, expert[3]).astype(np.float32)  # the expert's gripper
        else:
            action = expert
        if self._grip is not None and float(action[3]) != self._grip:
            self._grip_changed = step  # the fingers start moving now: no pause for a while
        self._grip = float(action[3])
        return action

    def _pausing(self, step: int) -> bool:
        """Whether the action at env step ``step`` is a pause (starts the next one when due)."""
        if self._pause_left > 0:
            self._pause_left -= 1
            return True
        plan = self.plan
        assert plan is not None
        if self._next_pause >= len(plan.pauses):
            return False
        start, length = plan.pauses[self._next_pause]
        after_last = not self._pauses or step > sum(self._pauses[-1])  # one step between
        settled = step - self._grip_changed >= self.params.pause_settle
        if step < start or not after_last or not settled:
            return False
        self._next_pause += 1
        self._pauses.append((step, length))
        self._pause_left = length - 1
        return True

    def _toward_via(self, hand: np.ndarray) -> bool:
        """Whether this step still heads for the via-point (ends the phase otherwise)."""
        assert self._via is not None
        if float(np.linalg.norm(self._via - hand)) < self.params.via_tolerance:
            self._via_done = self._reached = True
        elif self._via_steps >= self.params.via_max_steps:
            self._via_done = True  # bounded: the expert must keep time to finish
        else:
            self._via_steps += 1
        return not self._via_done
