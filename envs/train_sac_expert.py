"""Train a Stable-Baselines3 SAC expert for a Gymnasium MuJoCo task and export its actor.

The library side (export, verification, evaluation, saving) of ``geoaac-gym train-sac-expert``
(:mod:`geoaac_gym.cli.sac_expert`)::

    geoaac-gym train-sac-expert --env Reacher-v5 --steps 30000 --seed 0 --out envs/experts_data/

It saves ``<out>/sac_<env>.npz``, the float32 weights of the deterministic actor
(``W0, b0, W1, b1, ...`` of the ReLU MLP, ``W_mu, b_mu``, ``action_low, action_high``; loaded
with ``allow_pickle=False`` by :class:`~geoaac_gym.envs.experts.MLPActor`), and
``<out>/sac_<env>.json``: architecture, training settings, the final evaluation, the success
criterion and five observation / SB3 action pairs the tests compare against. SB3's own
``.zip`` holds pickles: it goes to ``--ckpt-dir`` only (with the replay buffer, for
``--resume``), never to the repository. Success is the registry's criterion
(:data:`~geoaac_gym.envs.registry.SUCCESS_RADIUS`) on an episode's final state.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

from geoaac_gym.envs.registry import SUCCESS_RADIUS, goal_distance
from geoaac_gym.utils.io_utils import atomic_write, write_json

SUCCESS_THRESHOLDS = SUCCESS_RADIUS  # the registry's criterion, so info["success"] agrees
SUCCESS_CRITERIA = {
    "Reacher-v5": "final ||fingertip - target||_xy < 0.02 (obs[8:10])",
    "Pusher-v5": "final ||object - goal||_xy < 0.05 (get_body_com('object') - get_body_com('goal'))",
}
DEFAULT_LEARNING_STARTS = {"Reacher-v5": 1000, "Pusher-v5": 5000}


def final_distance(env_id: str, env: gym.Env, obs: np.ndarray) -> float:
    """The distance the success criterion of ``env_id`` thresholds, on the current state."""
    return goal_distance(env.unwrapped, env_id)


def evaluate(
    env_id: str, act: Callable[[np.ndarray], np.ndarray], episodes: int, seed0: int = 0
) -> dict[str, Any]:
    """Run ``act(obs) -> action`` for ``episodes`` episodes, reset with seeds ``seed0 + i``:
    mean and std of the return, success rate and mean final distance."""
    env = gym.make(env_id)
    returns, successes, dists = [], [], []
    for i in range(episodes):
        obs, _ = env.reset(seed=seed0 + i)
        ret, done = 0.0, False
        while not done:
            obs, r, term, trunc, _ = env.step(act(obs))
            ret += float(r)
            done = term or trunc
        d = final_distance(env_id, env, obs)
        returns.append(ret)
        dists.append(d)
        successes.append(d < SUCCESS_THRESHOLDS[env_id])
    env.close()
    return {
        "episodes": episodes,
        "seeds": [seed0, seed0 + episodes - 1],
        "mean_return": float(np.mean(returns)),
        "std_return": float(np.std(returns)),
        "success_rate": float(np.mean(successes)),
        "mean_final_distance": float(np.mean(dists)),
    }


def export_actor(model: Any) -> tuple[dict[str, np.ndarray], list[int]]:
    """The deterministic actor's weights of an SB3 SAC ``model`` as float32 arrays, and the
    hidden sizes; a ``TypeError`` for an actor other than the plain MLP one."""
    import torch.nn as nn

    actor = model.actor
    if not isinstance(actor.mu, nn.Linear):
        raise TypeError("only the plain (non-gSDE, unclipped) SAC actor can be exported")
    if type(actor.features_extractor).__name__ != "FlattenExtractor":
        raise TypeError("only Box observations with the FlattenExtractor can be exported")
    arrays: dict[str, np.ndarray] = {}
    hidden: list[int] = []
    linears = [m for m in actor.latent_pi if isinstance(m, nn.Linear)]
    for m in actor.latent_pi:
        if not isinstance(m, (nn.Linear, nn.ReLU)):
            raise TypeError(f"unexpected layer {m!r} (only Linear + ReLU are exported)")
    for i, lin in enumerate(linears):
        arrays[f"W{i}"] = lin.weight.detach().cpu().numpy().astype(np.float32)
        arrays[f"b{i}"] = lin.bias.detach().cpu().numpy().astype(np.float32)
        hidden.append(int(lin.out_features))
    arrays["W_mu"] = actor.mu.weight.detach().cpu().numpy().astype(np.float32)
    arrays["b_mu"] = actor.mu.bias.detach().cpu().numpy().astype(np.float32)
    arrays["action_low"] = np.asarray(model.action_space.low, dtype=np.float32)
    arrays["action_high"] = np.asarray(model.action_space.high, dtype=np.float32)
    return arrays, hidden


def numpy_actor(arrays: dict[str, np.ndarray], obs: np.ndarray) -> np.ndarray:
    """The same forward pass as ``geoaac_gym.envs.experts.MLPActor`` (kept dependency-free)."""
    h = np.asarray(obs, dtype=np.float32)
    i = 0
    while f"W{i}" in arrays:
        h = np.maximum(h @ arrays[f"W{i}"].T + arrays[f"b{i}"], 0.0)
        i += 1
    a = np.tanh(h @ arrays["W_mu"].T + arrays["b_mu"])
    low, high = arrays["action_low"], arrays["action_high"]
    return low + 0.5 * (a + 1.0) * (high - low)


class PrintProgress:
    """A tiny progress 'bar' as an SB3 callback: one line every ``every`` steps."""

    def __new__(cls, total: int, every: int = 1000) -> Any:
        from stable_baselines3.common.callbacks import BaseCallback

        class _Cb(BaseCallback):
            def _on_training_start(self) -> None:
                self.t0 = time.time()
                self.n0 = self.model.num_timesteps

            def _on_step(self) -> bool:
                n = self.model.num_timesteps
                if n % every == 0 or n == total:
                    done = n - self.n0
                    dt = max(time.time() - self.t0, 1e-9)
                    rate = done / dt
                    eta = (total - n) / rate if rate > 0 else float("nan")
                    frac = n / total
                    bar = "#" * int(30 * frac) + "-" * (30 - int(30 * frac))
                    buf = self.model.ep_info_buffer or ()
                    ret = np.mean([e["r"] for e in buf]) if buf else float("nan")
                    print(
                        f"[{bar}] {n}/{total} {100 * frac:5.1f}% {rate:6.1f} steps/s "
                        f"eta {eta / 60:5.1f} min  ep_return(last {len(buf)}) {ret:8.2f}",
                        flush=True,
                    )
                return True

        return _Cb()


def save_expert(
    model: Any, env_id: str, out: Path, meta: dict[str, Any], eval_episodes: int
) -> dict[str, Any]:
    """Verify the NumPy actor against SB3 (a ``RuntimeError`` beyond 1e-5), evaluate it over
    ``eval_episodes`` episodes and write ``sac_<env_id>.npz`` + ``.json`` to ``out``; returns
    what the JSON holds. ``meta`` (training settings) is stored as is."""
    arrays, hidden = export_actor(model)
    rng = np.random.default_rng(0)
    env = gym.make(env_id)
    # Reference observations: states the policy actually visits, plus a few random ones.
    obs_list = []
    o, _ = env.reset(seed=12345)
    for _ in range(60):
        obs_list.append(o)
        a, _ = model.predict(o, deterministic=True)
        o, *_ = env.step(a)
    env.close()
    obs_batch = np.concatenate(
        [np.asarray(obs_list), rng.normal(size=(20, len(obs_list[0])))], axis=0
    ).astype(np.float32)
    sb3_actions, _ = model.predict(obs_batch, deterministic=True)
    np_actions = numpy_actor(arrays, obs_batch)
    err = float(np.max(np.abs(sb3_actions - np_actions)))
    if err > 1e-5:
        raise RuntimeError(f"NumPy actor differs from SB3 predict by {err:.2e} > 1e-5")
    ev = evaluate(env_id, lambda ob: numpy_actor(arrays, ob), eval_episodes)
    out.mkdir(parents=True, exist_ok=True)
    stem = f"sac_{env_id}"
    atomic_write(out / f"{stem}.npz", lambda f: np.savez(f, allow_pickle=False, **arrays))
    ref_idx = [0, 10, 25, 50, 70]
    info = {
        "env_id": env_id,
        "algorithm": "stable_baselines3.SAC (MlpPolicy)",
        "architecture": {
            "obs_dim": int(obs_batch.shape[1]),
            "hidden": hidden,
            "activation": "relu",
            "action_dim": int(arrays["W_mu"].shape[0]),
            "output": "low + (tanh(W_mu h + b_mu) + 1) / 2 * (high - low)",
            "dtype": "float32",
            "n_params": int(sum(v.size for k, v in arrays.items() if not k.startswith("action"))),
        },
        **meta,
        "success_criterion": SUCCESS_CRITERIA[env_id],
        "success_threshold": SUCCESS_THRESHOLDS[env_id],
        "final_eval": ev,
        "numpy_vs_sb3_max_abs_err": err,
        "reference": {
            "obs": obs_batch[ref_idx].astype(float).tolist(),
            "sb3_action": np.asarray(sb3_actions)[ref_idx].astype(float).tolist(),
        },
    }
    write_json(out / f"{stem}.json", info)
    print(
        f"saved {out / stem}.npz/.json: return {ev['mean_return']:.2f} "
        f"success {ev['success_rate']:.2f} (numpy vs sb3 err {err:.1e})",
        flush=True,
    )
    return info
