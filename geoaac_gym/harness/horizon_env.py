"""The horizon as an action: :class:`HorizonSelectionEnv`, a Gymnasium env in which an agent
picks each chunk's horizon, registered as ``geoaac_gym/HorizonSelection-v0`` (reference:
docs/learned.md).

Example (it loads the bundled MT10 policy and a MetaWorld env)::

    >>> import geoaac_gym, gymnasium as gym  # doctest: +SKIP
    >>> env = gym.make("geoaac_gym/HorizonSelection-v0", task="metaworld/push-v3@async-4")  # doctest: +SKIP
    >>> obs, info = env.reset(seed=5000)  # doctest: +SKIP
    >>> obs.shape, env.action_space  # doctest: +SKIP
    ((38,), Discrete(16))
"""

from __future__ import annotations

from typing import Any, SupportsFloat

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from geoaac_gym.execution import DecisionStep
from geoaac_gym.harness.evaluation import env_kwargs
from geoaac_gym.make import HORIZON_ENV_ID, make
from geoaac_gym.policies.base import ChunkPolicy, check_policy
from geoaac_gym.seeding import episode_seed, policy_rng
from geoaac_gym.selectors.base import HorizonSelector
from geoaac_gym.selectors.learned import feature_size, horizon_features
from geoaac_gym.types import ActionLayout, ChunkPrediction, Decision
from geoaac_gym.utils.observations import stack_observations
from geoaac_gym.utils.validation import check_int, check_number
from geoaac_gym.wrappers import ChunkedExecutionWrapper

__all__ = ["HORIZON_ENV_ID", "HorizonSelectionEnv"]


class _AgentChoice(HorizonSelector):
    """The wrapper's selector inside the env: the agent decides (``step_with_decision``)."""

    name = "agent"

    def _select(self, pred: ChunkPrediction, layout: ActionLayout, step: DecisionStep) -> Decision:
        raise RuntimeError("HorizonSelectionEnv decides every horizon through its action")


class HorizonSelectionEnv(gym.Env):
    """A task, a chunk policy and a latency mode as an MDP whose action is the horizon.

    One step is one decision of the evaluation's rollout loop: the observation is
    :func:`~geoaac_gym.selectors.learned.horizon_features` of the predicted chunk, the action
    ``a`` in ``Discrete(H)`` runs the horizon ``a + 1`` in a
    :class:`~geoaac_gym.ChunkedExecutionWrapper` with the task's latency, and the reward is::

        success_bonus · [the episode's first success is in this step] - inference_cost
            + reward_scale · Σ the task's rewards of the step's control steps

    Args:
        task: a task of :mod:`geoaac_gym.envs`, with its ``@`` suffixes
            (``"metaworld/push-v3@async-4"``: the latency is the name's).
        policy: a chunk policy (:class:`~geoaac_gym.policies.ChunkPolicy`) or a name for
            :func:`geoaac_gym.policies.load` (``"metaworld-mt10"``, a checkpoint directory).
        geometry: ``False``: the ablation's observation, latency and time only
            (:func:`~geoaac_gym.selectors.learned.horizon_features`).
        inference_cost: the cost of one decision, >= 0 (default: a hundred inferences are
            worth one success).
        success_bonus: the reward of the episode's first success, >= 0.
        reward_scale: the weight of the task's own reward, >= 0 (default 0: the episode ends
            at the first success, so a dense task reward would pay for delaying it).
        stop_on_success: end the episode at its first success (``terminated``).
        max_task_steps: the task's episode limit in control steps; default the task's (not
            ``max_episode_steps``, which ``gym.make`` keeps for its own ``TimeLimit`` on
            decisions).
        motion_scale: the scale of the motion feature; ``None``: the layout's
            (:func:`~geoaac_gym.selectors.learned.max_chunk_motion`).

    ``reset(seed=s)`` starts run ``s`` at episode 0; each later ``reset()`` moves to the next
    episode (``options={"episode": i}`` picks one); a first ``reset()`` without a seed draws
    the run seed from ``np_random``. Episode ``i`` of run ``s`` meets the states and noise of
    episode ``i`` of ``evaluate(..., seed=s)`` (:mod:`geoaac_gym.seeding`).

    ``info`` of a step: ``horizon`` (what ran: async latency clamps it), ``requested_horizon``
    (``a + 1``), ``env_steps``, ``task_reward``, ``success``, ``is_success`` (at the
    episode's end, for SB3), ``inferences``, ``episode_index`` (not ``episode``, which SB3's
    monitors write) and ``episode_seed``; of ``reset``: ``episode_index`` and ``episode_seed``.
    """

    metadata = {"render_modes": []}

    def __init__(
        self,
        task: str,
        policy: ChunkPolicy | str = "metaworld-mt10",
        *,
        geometry: bool = True,
        inference_cost: float = 0.01,
        success_bonus: float = 1.0,
        reward_scale: float = 0.0,
        stop_on_success: bool = True,
        max_task_steps: int | None = None,
        motion_scale: float | None = None,
    ) -> None:
        if isinstance(policy, str):
            from geoaac_gym.policies import load

            policy = load(policy)
        check_policy(policy)
        self.policy, self.task = policy, task
        self.geometry = bool(geometry)
        self.inference_cost = check_number(inference_cost, "inference_cost", 0.0)
        self.success_bonus = check_number(success_bonus, "success_bonus", 0.0)
        self.reward_scale = check_number(reward_scale, "reward_scale", 0.0)
        self.stop_on_success = bool(stop_on_success)
        self.motion_scale = (
            None
            if motion_scale is None
            else check_number(motion_scale, "motion_scale", 0.0, strict=True)
        )
        if max_task_steps is not None:
            check_int(max_task_steps, "max_task_steps", low=1)
        #: The chunked env the decisions run in.
        self.chunked = make(
            task,
            selector=_AgentChoice(),
            **env_kwargs(policy, task, max_episode_steps=max_task_steps),
        )
        limit = self.chunked.context.max_episode_steps
        if limit is None:
            raise ValueError(f"task {task!r} has no episode limit (max_episode_steps)")
        self.max_steps: int = limit
        self.chunk_size = self.chunked.chunk_size
        self.action_space = spaces.Discrete(self.chunk_size)
        size = feature_size(self.chunk_size)
        self.observation_space = spaces.Box(0.0, 1.0, (size,), dtype=np.float32)
        self._task_arg = task if policy.tasks else None
        self._run_seed: int | None = None
        self.episode = -1
        self.episode_seed: int | None = None
        self._rng: np.random.Generator | None = None
        self._pred: ChunkPrediction | None = None
        self._task_obs: Any = None
        self._inferences = 0
        self._succeeded = self._done = False

    @property
    def prediction(self) -> ChunkPrediction | None:
        """The chunk the next action decides on (``None`` before the first ``reset``)."""
        return self._pred

    # --- the features -----------------------------------------------------------------------

    def _features(self) -> np.ndarray:
        if self._pred is None:
            raise RuntimeError("HorizonSelectionEnv: call reset() before step()")
        return horizon_features(
            self._pred,
            self.chunked.layout,
            inference_delay=self.chunked.inference_delay,
            delay_mode=self.chunked.delay_mode,
            step=self.chunked.decision_step().env_steps,
            max_steps=self.max_steps,
            geometry_features=self.geometry,
            scale=self.motion_scale,
        )

    def _predict(self) -> None:
        guidance = {}
        if self.chunked.delay_mode == "rtc":
            guidance["prefixes"] = [self.chunked.prefix]
        batch = self.policy.predict_batch(
            stack_observations([self._task_obs]),
            tasks=self._task_arg,
            rngs=[self._rng],
            **guidance,
        )
        self._pred = batch[0]

    # --- the Gymnasium API ------------------------------------------------------------------

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """Start the next episode of the run (``seed``: a new run, at episode 0)."""
        super().reset(seed=seed)
        options = dict(options or {})
        unknown = sorted(set(options) - {"episode"})
        if unknown:
            raise ValueError(f"reset options are {{'episode': i}}, got the keys {unknown}")
        if seed is not None:
            self._run_seed, self.episode = check_int(seed, "seed"), -1
        elif self._run_seed is None:
            self._run_seed = int(self.np_random.integers(2**31))
        if "episode" in options:
            self.episode = check_int(options["episode"], "options['episode']")
        else:
            self.episode += 1
        self.episode_seed = episode_seed(self._run_seed, self.episode)
        self._rng = policy_rng(self.episode_seed)
        self._task_obs, _ = self.chunked.reset(seed=self.episode_seed)
        if hasattr(self.policy, "reset"):
            self.policy.reset()  # as evaluate() does with one env
        self._inferences = 0
        self._succeeded = self._done = False
        self._predict()
        return self._features(), {"episode_index": self.episode, "episode_seed": self.episode_seed}

    def step(
        self, action: int | np.integer | np.ndarray
    ) -> tuple[np.ndarray, SupportsFloat, bool, bool, dict[str, Any]]:
        """Run horizon ``action + 1`` of the current chunk (``action`` an integer, or a 0-d
        integer array, in ``[0, H - 1]``); predict the next one."""
        if self._pred is None or self._done:
            raise RuntimeError("step() needs a running episode: call reset() first")
        scalar = np.asarray(action)
        if scalar.shape != () or scalar.dtype.kind not in "iu" or not 0 <= scalar < self.chunk_size:
            raise ValueError(
                f"action must be an integer in [0, {self.chunk_size - 1}] (horizon action + 1), "
                f"got {action!r}"
            )
        requested = int(scalar) + 1
        obs, task_reward, terminated, truncated, info = self.chunked.step_with_decision(
            self._pred, Decision(requested)
        )
        self._task_obs = obs
        self._inferences += 1
        first_success = bool(info["success"]) and not self._succeeded
        self._succeeded = self._succeeded or bool(info["success"])
        reward = (
            self.success_bonus * first_success
            - self.inference_cost
            + self.reward_scale * float(task_reward)
        )
        terminated = bool(terminated) or (self.stop_on_success and self._succeeded)
        truncated = bool(truncated) and not terminated
        self._done = terminated or truncated
        if not self._done:
            self._predict()
        out = {
            "horizon": int(info["horizon"]),
            "requested_horizon": requested,
            "env_steps": int(info["env_steps"]),
            "task_reward": float(task_reward),
            "success": self._succeeded,
            "inferences": self._inferences,
            "episode_index": self.episode,
            "episode_seed": self.episode_seed,
        }
        if self._done:
            out["is_success"] = self._succeeded
        # At the end, the last chunk's features at the final step: no inference is wasted.
        return self._features(), float(reward), terminated, truncated, out

    def close(self) -> None:
        chunked: ChunkedExecutionWrapper | None = getattr(self, "chunked", None)
        if chunked is not None:
            chunked.close()
            del self.chunked
        super().close()
