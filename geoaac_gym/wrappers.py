"""Chunked execution: one ``step`` takes a whole predicted chunk and runs the horizon a selector picks."""

from __future__ import annotations

import copy
import dataclasses
from collections.abc import Mapping
from typing import Any, SupportsFloat

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from geoaac_gym.execution import DecisionStep, ExecutionContext
from geoaac_gym.planner import DELAY_MODES, StepPlan, plan_step
from geoaac_gym.selectors import HorizonSelector, PrivilegedSelector, make_selector
from geoaac_gym.types import ActionLayout, ActionPrefix, ChunkPrediction, Decision
from geoaac_gym.utils.validation import check_int

__all__ = ["DELAY_MODES", "ChunkedExecutionWrapper"]


class ChunkedExecutionWrapper(
    gym.Wrapper[Any, Mapping[str, Any], Any, Any], gym.utils.RecordConstructorArgs
):
    """Executes an action chunk for as many sub-steps as a horizon selector decides.

    Each :meth:`step` takes one flow-matching generation — a
    :class:`~geoaac_gym.types.ChunkPrediction` or the equivalent dict — asks the selector for
    a horizon k (1 <= k <= H) and, if it wants, the actions to run (``Decision.actions``),
    runs them on the inner env (clipped to its action space) and returns the observation
    after the last one, like Gymnasium's ``RepeatAction`` with the repeats chosen per chunk.
    It stops early when the inner env terminates or truncates.

    The :attr:`action_space` is a ``Dict`` of exactly the fields the selector reads:
    ``actions`` (H, D); ``velocities`` (T, H, D) for GeoAAC; ``samples`` (N, H, D) for MS;
    ``attention`` (H, H) for SA. The selector gets the wrapper's
    :class:`~geoaac_gym.execution.ExecutionContext` once (:attr:`context`), the reset seed
    at every :meth:`reset` and a :class:`~geoaac_gym.execution.DecisionStep` with every
    decision (:meth:`decision_step`), never the env.

    ``info`` is the last sub-step's info plus ``horizon``, ``executed`` (sub-steps run),
    ``substep_rewards`` (the returned reward is their sum), ``success``, ``diagnostics``,
    ``selector`` (its label), ``env_steps`` and ``executed_chunk`` (the (H, D) chunk the
    executed actions come from); with a delay ``held`` or ``overlap``, ``requested_horizon``
    and ``clamped``; with ``return_substeps=True`` ``substep_observations`` and
    ``substep_infos``.

    Inference latency (``inference_delay=d``): with ``delay_mode="hold"`` each step first
    runs d hold actions (zeros, the gripper repeating its last command); with ``"async"`` the
    robot keeps executing the previous chunk's queued actions while the next is computed, and
    the horizon is clamped to ``d + 1 <= h <= H - d``; ``"rtc"`` is async with :attr:`prefix`
    offered to a guided policy. ``docs/latency.md`` draws the timelines.

    Example:
        >>> import gymnasium as gym, numpy as np
        >>> from geoaac_gym import ChunkedExecutionWrapper
        >>> env = ChunkedExecutionWrapper(gym.make("Reacher-v5"), "fixed-4", chunk_size=16)
        >>> env.action_space
        Dict('actions': Box(-1.0, 1.0, (16, 2), float32))
        >>> obs, info = env.reset(seed=0)
        >>> obs, reward, terminated, truncated, info = env.step({"actions": np.zeros((16, 2))})
        >>> info["horizon"], info["executed"], len(info["substep_rewards"])
        (4, 4, 4)
        >>> env.decision_step().decision, env.decision_step().env_steps
        (1, 4)

    Args:
        env: the env to execute on; its action space must be a ``Box`` of shape (D,).
        selector: a :class:`~geoaac_gym.selectors.HorizonSelector` or a name for
            :func:`~geoaac_gym.selectors.make_selector` (``"geoaac"``, ``"fixed-8"``, ``"ms"``,
            ``"package.module:Class[key=value,...]"``).
        chunk_size: H, the actions per predicted chunk.
        denoising_steps: T, the integration steps of the velocity trace.
        num_samples: N, stochastic chunks per decision (MS); default the selector's.
        layout: the :class:`~geoaac_gym.types.ActionLayout`; ``None`` uses the env's
            ``action_layout`` (every task of :mod:`geoaac_gym.envs` has one), else
            :meth:`ActionLayout.for_box`. Missing bounds come from the action space.
        times: (T,) flow times of the trace, ascending or descending; ``None`` = ``t / T``.
        return_substeps: also return every sub-step's observation and info.
        selector_kwargs: passed to :func:`make_selector` when ``selector`` is a name.
        inference_delay: d, control steps one inference takes; 0: none.
        delay_mode: ``"hold"``, ``"async"`` or ``"rtc"``.
        hold_action: (D,) the hold action's non-gripper values (default zeros).

    Change logs:
        * v0.1.0 - Initially added.
        * v0.2.0 - ``inference_delay``, ``delay_mode``, ``hold_action``; ``info["env_steps"]``
          and ``info["executed_chunk"]``; ``layout=None`` uses the env's ``action_layout``.
        * v0.3.0 - :meth:`step_with_decision`.
        * v0.4.0 - ``delay_mode="rtc"`` and :attr:`prefix`.
        * v0.5.0 - :attr:`episode_seed`.
        * v0.6.0 - :attr:`context` and :meth:`decision_step` for the strategy instead of the
          env; ``Decision.actions`` may replace the chunk's first k >= horizon actions.
    """

    def __init__(
        self,
        env: gym.Env,
        selector: str | HorizonSelector = "geoaac",
        chunk_size: int = 16,
        denoising_steps: int = 8,
        num_samples: int | None = None,
        layout: ActionLayout | None = None,
        times: Any = None,
        return_substeps: bool = False,
        selector_kwargs: dict[str, Any] | None = None,
        inference_delay: int = 0,
        delay_mode: str = "hold",
        hold_action: Any = None,
    ) -> None:
        gym.utils.RecordConstructorArgs.__init__(
            self,
            selector=selector,
            chunk_size=chunk_size,
            denoising_steps=denoising_steps,
            num_samples=num_samples,
            layout=layout,
            times=times,
            return_substeps=return_substeps,
            selector_kwargs=selector_kwargs,
            inference_delay=inference_delay,
            delay_mode=delay_mode,
            hold_action=hold_action,
        )
        gym.Wrapper.__init__(self, env)
        inner = env.action_space
        if not isinstance(inner, spaces.Box) or len(inner.shape) != 1:
            raise ValueError(f"env.action_space must be a Box of shape (D,), got {inner}")
        self.selector = make_selector(selector, **(selector_kwargs or {}))
        self.chunk_size = check_int(chunk_size, "chunk_size", low=1)
        self.denoising_steps = check_int(denoising_steps, "denoising_steps", low=1)
        self.num_samples = check_int(
            num_samples if num_samples is not None else max(self.selector.samples_per_decision, 2),
            "num_samples",
            low=1,
        )
        self.layout = _resolve_layout(env, layout)
        self.times = None
        if times is not None:
            self.times = ChunkPrediction(
                np.zeros((1, 1)), velocities=np.zeros((self.denoising_steps, 1, 1)), times=times
            ).times
        self.return_substeps = bool(return_substeps)
        self.action_space = self._chunk_action_space(inner)
        self._expected = self._field_shapes(inner.shape[0])
        self._low, self._high, self._dtype = inner.low, inner.high, inner.dtype
        self._set_latency(inference_delay, delay_mode)
        self._hold = _hold_values(hold_action, inner)
        self._last_action: np.ndarray | None = None
        self._pending: np.ndarray | None = None  # async: the actions queued for the next step
        self._prefix: ActionPrefix | None = None  # rtc: what the next chunk is guided towards
        self._episode_over = False
        self._decisions = 0  # decisions made in the episode
        self._env_steps = 0  # control steps run in the episode
        self._tail: np.ndarray | None = None  # the last chunk from its executed horizon on
        #: Entry points that build this wrapper themselves (set by ``make_chunked_env``).
        self._root_entry_points: tuple[Any, ...] = ()
        #: How this wrapper executes chunks: what its strategy is told (once, here).
        self.context = ExecutionContext(
            chunk_size=self.chunk_size,
            layout=self.layout,
            inference_delay=self.inference_delay,
            delay_mode=self.delay_mode,
            max_episode_steps=getattr(env.spec, "max_episode_steps", None),
            control_rate=_control_rate(env),
        )
        self.selector.bind(self.context)
        self._probe = (
            self.selector.probe(env) if isinstance(self.selector, PrivilegedSelector) else None
        )

    def _field_shapes(self, dim: int) -> dict[str, tuple[int, ...]]:
        """The shape each prediction field must have in this env."""
        horizon = self.chunk_size
        return {
            "actions": (horizon, dim),
            "velocities": (self.denoising_steps, horizon, dim),
            "samples": (self.num_samples, horizon, dim),
            "attention": (horizon, horizon),
        }

    def _set_latency(self, inference_delay: int, delay_mode: str) -> None:
        check_int(inference_delay, "inference_delay")
        if delay_mode not in DELAY_MODES:
            raise ValueError(f"delay_mode must be one of {list(DELAY_MODES)}, got {delay_mode!r}")
        self.inference_delay = int(inference_delay)
        self.delay_mode = delay_mode
        #: The ``seed`` of the latest :meth:`reset` (``None`` before one, or without a seed).
        self.episode_seed: int | None = None
        if delay_mode != "hold" and 2 * self.inference_delay + 1 > self.chunk_size:
            raise ValueError(
                f"delay_mode={delay_mode!r} with inference_delay={inference_delay} needs "
                f"chunk_size >= 2 * inference_delay + 1 = {2 * self.inference_delay + 1}, "
                f"got {self.chunk_size}"
            )

    def _chunk_action_space(self, inner: spaces.Box) -> spaces.Dict:
        """The ``Dict`` of exactly the fields the selector reads, shaped (H, D), (T, H, D), ..."""
        horizon = self.chunk_size
        fields = set(self.selector.required_fields)
        action_fields: dict[str, spaces.Space] = {
            "actions": spaces.Box(
                np.tile(inner.low, (horizon, 1)),
                np.tile(inner.high, (horizon, 1)),
                dtype=inner.dtype,
            )
        }
        trace = (self.denoising_steps, horizon, inner.shape[0])
        if "velocities" in fields:
            action_fields["velocities"] = spaces.Box(-np.inf, np.inf, trace, dtype=np.float32)
        if "samples" in fields:
            action_fields["samples"] = spaces.Box(
                np.tile(inner.low, (self.num_samples, horizon, 1)),
                np.tile(inner.high, (self.num_samples, horizon, 1)),
                dtype=inner.dtype,
            )
        if "attention" in fields:
            action_fields["attention"] = spaces.Box(0.0, 1.0, (horizon, horizon), dtype=np.float32)
        return spaces.Dict(action_fields)

    @property
    def spec(self) -> gym.envs.registration.EnvSpec | None:  # type: ignore[override]  # an attribute in gym.Wrapper
        """The spec ``gym.make(env.spec)`` rebuilds this env from: the registered spec for a
        wrapper built by ``geoaac_gym/Chunked-v0``, else the inner env's spec plus this
        wrapper, as for any Gymnasium wrapper."""
        if self._cached_spec is None and self._root_entry_points:
            own = self.env.unwrapped.spec
            if own is not None and any(own.entry_point == e for e in self._root_entry_points):
                self._cached_spec = copy.deepcopy(own)
        return super().spec

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[Any, dict[str, Any]]:
        """Resets the inner env and the selector's per-episode state."""
        self.episode_seed = None if seed is None else int(seed)
        self.selector.reset(seed=self.episode_seed)
        self._episode_over = False
        self._decisions, self._env_steps, self._tail = 0, 0, None
        self._last_action = None
        self._pending = None
        self._prefix = None
        return self.env.reset(seed=seed, options=options)

    @property
    def prefix(self) -> ActionPrefix | None:
        """With ``delay_mode="rtc"``: the last chunk's actions from the horizon on, clipped, the
        first d of them committed, for ``policy.predict(obs, prefix=env.prefix)``. ``None``
        before the first chunk of an episode and in the other modes."""
        return self._prefix

    def hold_action(self) -> np.ndarray:
        """The action that holds still: ``hold_action`` (zeros) with the gripper's last command."""
        hold = self._hold.copy()
        gripper = self.layout.gripper
        if gripper is not None and self._last_action is not None:
            hold[gripper] = self._last_action[gripper]
        return hold

    def _hold_lead(self, delay: int) -> np.ndarray | None:
        """The d hold actions the planner may lead with; built only when it will use them
        (hold mode, or the first async chunk of an episode: nothing queued yet)."""
        if not delay or (self.delay_mode != "hold" and self._pending is not None):
            return None
        return np.tile(self.hold_action(), (delay, 1))

    def _prediction(self, action: ChunkPrediction | Mapping[str, Any]) -> ChunkPrediction:
        if isinstance(action, Mapping):
            if (
                self.times is not None
                and "times" not in action
                and action.get("velocities") is not None
            ):
                action = {**action, "times": self.times}
            action = ChunkPrediction.from_dict(action)
        elif not isinstance(action, ChunkPrediction):
            raise ValueError(
                f"step() takes a ChunkPrediction or a dict of its fields, got {type(action).__name__}"
            )
        elif self.times is not None and action.times is None and action.velocities is not None:
            action = dataclasses.replace(action, times=self.times)
        for name in ("actions", *self.selector.required_fields):
            value = getattr(action, name)
            if value is not None and value.shape != self._expected[name]:
                raise ValueError(self._shape_error(name, value.shape))
        return action

    def _shape_error(self, name: str, shape: tuple[int, ...]) -> str:
        """What a field of the wrong shape should have been, in this env's terms."""
        horizon, dim = self._expected["actions"]
        env = f"this env's actions have D={dim} dims (chunk_size={horizon})"
        why = {
            "actions": env,
            "velocities": f"{env}, denoising_steps={self.denoising_steps}",
            "samples": f"{env}, num_samples={self.num_samples}",
            "attention": f"chunk_size={horizon}",
        }.get(name, env)
        return f"{why}: {name} must have shape {self._expected[name]}, got {shape}"

    def step(
        self, action: ChunkPrediction | Mapping[str, Any]
    ) -> tuple[Any, SupportsFloat, bool, bool, dict[str, Any]]:
        """Runs the selector's horizon of the chunk; see the class docstring for ``info``."""
        self._check_open("step")
        pred = self._prediction(action)
        return self._execute(pred, self.selector.select(pred, self.layout, self.decision_step()))

    def decision_step(self) -> DecisionStep:
        """What this wrapper tells its strategy at the next decision: the decision's index,
        the control steps run so far, the previous chunk's tail (and a privileged
        strategy's reading of the simulator)."""
        return DecisionStep(
            decision=self._decisions,
            env_steps=self._env_steps,
            tail=self._tail,
            privileged=None if self._probe is None else self._probe(),
        )

    def step_with_decision(
        self, action: ChunkPrediction | Mapping[str, Any], decision: Decision
    ) -> tuple[Any, SupportsFloat, bool, bool, dict[str, Any]]:
        """Runs a chunk with a horizon decided already, without asking the selector.

        :meth:`step` is ``selector.select(action, env.layout)`` followed by this (the same
        validation, sub-steps and ``info``), so a caller can decide for many envs with one
        :meth:`~geoaac_gym.selectors.HorizonSelector.select_batch` and then run each. The
        decision must come from a selector configured as this wrapper's, with
        ``layout=env.layout``; a ``stateful`` selector must decide through :meth:`step`.

        Example:
            >>> import gymnasium as gym, numpy as np
            >>> from geoaac_gym import ChunkBatch, ChunkedExecutionWrapper
            >>> envs = [ChunkedExecutionWrapper(gym.make("Reacher-v5"), "fixed-4") for _ in range(2)]
            >>> for seed, env in enumerate(envs):
            ...     _ = env.reset(seed=seed)
            >>> batch = ChunkBatch(np.zeros((2, 16, 2)))  # one chunk per env
            >>> decisions = envs[0].selector.select_batch(batch, envs[0].layout)
            >>> steps = [env.step_with_decision(batch[i], decisions[i]) for i, env in enumerate(envs)]
            >>> [info["horizon"] for *_, info in steps]
            [4, 4]

        Raises:
            ValueError: ``decision`` is no :class:`~geoaac_gym.types.Decision`, its horizon
                is outside ``[1, chunk_size]``, or its ``actions`` are not (H, D); ``action``
                as for :meth:`step`.
        """
        self._check_open("step_with_decision")
        pred = self._prediction(action)
        if not isinstance(decision, Decision):
            raise ValueError(f"decision must be a Decision, got {type(decision).__name__}")
        if not 1 <= decision.horizon <= self.chunk_size:
            raise ValueError(
                f"decision.horizon must be in [1, chunk_size={self.chunk_size}], "
                f"got {decision.horizon}"
            )
        return self._execute(pred, decision)

    def _check_actions(self, decision: Decision) -> None:
        """``decision.actions``: ``None``, or (k, D) with ``horizon <= k <= H``."""
        if decision.actions is None:
            return
        horizon, dim = self._expected["actions"]
        shape = np.shape(decision.actions)
        if len(shape) != 2 or shape[1] != dim or not decision.horizon <= shape[0] <= horizon:
            raise ValueError(
                f"decision.actions must be None or have shape (k, {dim}) with "
                f"horizon={decision.horizon} <= k <= chunk_size={horizon}, got {shape}"
            )

    @staticmethod
    def _executed_chunk(pred: ChunkPrediction, decision: Decision) -> np.ndarray:
        """The chunk a decision runs: its ``actions`` in place of the prediction's first ones."""
        if decision.actions is None:
            return pred.actions
        actions = np.asarray(decision.actions, dtype=np.float64)
        if len(actions) == len(pred.actions):
            return actions
        return np.concatenate([actions, pred.actions[len(actions) :]])

    def _check_open(self, method: str) -> None:
        if self._episode_over:
            raise RuntimeError(
                f"{method}() called after the episode terminated or truncated; call reset() first"
            )

    def _execute(
        self, pred: ChunkPrediction, decision: Decision
    ) -> tuple[Any, SupportsFloat, bool, bool, dict[str, Any]]:
        """Run ``decision`` on the validated ``pred``: plan the sub-steps, step, build ``info``."""
        self._check_actions(decision)
        chunk = self._executed_chunk(pred, decision)
        delay = self.inference_delay
        plan = plan_step(
            chunk,
            decision.horizon,
            delay=delay,
            mode=self.delay_mode,
            pending=self._pending,
            hold=self._hold_lead(delay),
            low=self._low,
            high=self._high,
            dtype=self._dtype,
        )
        horizon = plan.horizon
        self._pending = plan.queued
        if self.delay_mode == "rtc" and delay and plan.tail is not None:
            self._prefix = ActionPrefix(plan.tail, delay)

        run = self._run(plan)
        obs, info, rewards, lead_run = run.obs, run.info, run.rewards, run.lead_run
        self._decisions += 1
        self._env_steps += len(rewards)
        self._tail = chunk[horizon:]
        info = dict(info)
        info.update(
            horizon=horizon,
            executed=len(rewards)
            if self.delay_mode != "hold" and delay
            else len(rewards) - lead_run,
            substep_rewards=rewards,
            success=run.success,
            diagnostics=decision.diagnostics,
            selector=self.selector.label,
            env_steps=len(rewards),
            executed_chunk=chunk,
        )
        if delay:
            if self.delay_mode == "hold":
                info["held"] = lead_run
            else:
                info.update(
                    overlap=lead_run, requested_horizon=plan.requested, clamped=plan.clamped
                )
        if self.return_substeps:
            info["substep_observations"] = run.observations
            info["substep_infos"] = run.infos
        return obs, sum(rewards), run.terminated, run.truncated, info

    def _run(self, plan: StepPlan) -> _SubSteps:
        """Step the inner env through the plan's lead, then its own actions, until the
        episode ends; remembers the last action sent (the hold action's gripper)."""
        run = _SubSteps()
        keep = self.return_substeps
        step = self.env.step
        rewards = run.rewards
        for phase in (plan.lead, plan.own):
            if phase is None:
                continue
            for sub_action in phase:
                run.obs, reward, run.terminated, run.truncated, run.info = step(sub_action)
                rewards.append(float(reward))
                if not run.success and (run.info.get("success") or run.info.get("is_success")):
                    run.success = True
                if keep:
                    run.observations.append(run.obs)
                    run.infos.append(run.info)
                if run.terminated or run.truncated:
                    break
            if phase is plan.lead:
                run.lead_run = len(rewards)
            if run.terminated or run.truncated:
                break
        self._episode_over = bool(run.terminated or run.truncated)
        if len(rewards) > run.lead_run:
            self._last_action = plan.own[len(rewards) - run.lead_run - 1]
        elif run.lead_run and plan.lead is not None:
            self._last_action = plan.lead[run.lead_run - 1]
        return run


@dataclasses.dataclass
class _SubSteps:
    """What the inner env returned over one chunked step."""

    obs: Any = None
    info: dict[str, Any] = dataclasses.field(default_factory=dict)
    rewards: list[float] = dataclasses.field(default_factory=list)
    terminated: bool = False
    truncated: bool = False
    success: bool = False
    lead_run: int = 0  # sub-steps of the lead (hold or queued actions) that ran
    observations: list[Any] = dataclasses.field(default_factory=list)
    infos: list[dict[str, Any]] = dataclasses.field(default_factory=list)


def _control_rate(env: gym.Env) -> float | None:
    """Control steps per second: the env's ``render_fps`` (MuJoCo envs set it to 1 / dt)."""
    fps = env.metadata.get("render_fps")
    return float(fps) if isinstance(fps, (int, float)) and fps > 0 else None


def _resolve_layout(env: gym.Env, layout: ActionLayout | None) -> ActionLayout:
    """``layout``, else the env's own ``action_layout``, else the box default; with bounds."""
    inner = env.action_space
    assert isinstance(inner, spaces.Box)  # checked by the wrapper before
    if layout is None:  # the task's own layout when the env carries one (geoaac_gym.envs)
        try:
            layout = env.get_wrapper_attr("action_layout")
        except AttributeError:
            layout = ActionLayout.for_box(inner)
    if not isinstance(layout, ActionLayout):
        raise ValueError(f"layout must be an ActionLayout or None, got {type(layout).__name__}")
    if layout.low is None:
        layout = layout.with_bounds(inner.low, inner.high)
    layout.check(inner.shape[0])
    return layout


def _hold_values(hold_action: Any, inner: spaces.Box) -> np.ndarray:
    """The hold action's values (default zeros), checked and clipped to the action space."""
    dim = inner.shape[0]
    if hold_action is None:
        hold = np.zeros(dim)
    else:
        hold = np.asarray(hold_action, dtype=np.float64)
        if hold.shape != (dim,) or not np.isfinite(hold).all():
            raise ValueError(
                f"hold_action must be a finite array of shape ({dim},), got {np.shape(hold_action)}"
            )
    return np.minimum(np.maximum(hold, inner.low), inner.high).astype(inner.dtype)
