"""Evaluate your own flow policy with GeoAAC and a fixed horizon, in about 20 lines.

A policy needs ``chunk_size``, ``action_dim``, ``tasks`` (``()`` for a single-task
policy), ``denoising_steps`` (T of its velocity trace) and ``predict_batch`` returning a
ChunkBatch (the ``ChunkPolicy`` protocol); ``trace_euler`` records the velocity trace of its Euler sampler. Here the
"policy" is a toy flow that steers the MetaWorld hand towards the goal (obs[36:39]).
Run: MUJOCO_GL=egl .venv/bin/python examples/evaluate_own_policy.py
"""

import numpy as np

from geoaac_gym import ChunkBatch
from geoaac_gym.harness.evaluation import evaluate
from geoaac_gym.policies import trace_euler


class ToyFlowPolicy:
    chunk_size, action_dim, tasks, denoising_steps = 16, 4, (), 8

    def predict_batch(self, obs, *, rngs, **_):
        preds = []
        for o, rng in zip(obs, rngs, strict=True):
            target = np.tile(np.append(np.clip(10 * (o[36:39] - o[0:3]), -1, 1), -1.0), (16, 1))
            flow = lambda x, tau, target=target: target - x  # noqa: E731 - rectified flow to the target
            preds.append(trace_euler(flow, rng.standard_normal((16, 4)) * 0.3, steps=8))
        return ChunkBatch.from_predictions(preds)


for selector in ("fixed-8", "geoaac"):
    result = evaluate(ToyFlowPolicy(), "metaworld/reach-v3", selector, episodes=5, seed=1000)
    summary = result.summary()
    print(
        f"{selector}: success {summary['success_rate']:.2f}, mean horizon {summary['mean_horizon']:.1f}"
    )
