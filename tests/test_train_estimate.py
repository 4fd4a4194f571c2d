"""``geoaac-gym train`` says how long the rest of a run takes, from the rate of its first steps."""

from __future__ import annotations

import re

import numpy as np

from geoaac_gym.policies.train import ESTIMATE_AFTER, TrainConfig, train

TINY = dict(d_model=16, num_layers=1, num_heads=2, ff_mult=1, obs_hidden=16, batch_size=8)


def demonstrations() -> list[dict[str, np.ndarray | str]]:
    rng = np.random.default_rng(0)
    return [
        {"task": "a", "observations": rng.normal(size=(6, 3)), "actions": rng.normal(size=(5, 2))}
        for _ in range(2)
    ]


def test_a_run_says_how_long_its_remaining_steps_take(tmp_path, capsys):
    steps = ESTIMATE_AFTER + 10
    config = TrainConfig(steps=steps, save_every=steps, chunk_size=4, **TINY)
    train(demonstrations(), tmp_path / "c", config, progress=True)
    err = capsys.readouterr().err
    pattern = (
        rf"train: \d+\.\d steps/s over the first {ESTIMATE_AFTER} steps; "
        r"the remaining 10 take about \d+ s\b"
    )
    assert len(re.findall(pattern, err)) == 1, err

    train(demonstrations(), tmp_path / "quiet", config, progress=False)
    assert "steps/s" not in capsys.readouterr().err  # no progress, no estimate
