"""A plain Gymnasium loop: the bundled policy, GeoAAC as the horizon, MetaWorld push.

Each env.step takes one generation (ChunkPrediction) and runs as many of its actions as
GeoAAC decides; info says how many and why. Run: MUJOCO_GL=egl .venv/bin/python examples/raw_gym_loop.py
"""

import numpy as np

import geoaac_gym
from geoaac_gym.envs import episode_seed
from geoaac_gym.policies import load

policy = load("metaworld-mt10")
env = geoaac_gym.make("metaworld/push-v3", selector="geoaac")
obs, info = env.reset(seed=episode_seed(1000, 0))
rng = np.random.default_rng(0)
steps, done = 0, False
while not done:
    pred = policy.predict(obs, task="metaworld/push-v3", rng=rng)  # chunk + velocity trace
    obs, reward, terminated, truncated, info = env.step(pred)
    steps += info["env_steps"]
    d = info["diagnostics"]
    print(f"step {steps:3d}: horizon {info['horizon']:2d} (k50 {d['k50']}, motion {d['k_motion']})")
    done = terminated or truncated or info["success"]
print("success" if info["success"] else "failure", "after", steps, "steps")
