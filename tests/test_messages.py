"""Messages that say what went wrong and what to do: a control of a misspelt method, an
unknown task, an unknown learned rule, an interrupted ``train``, its final evaluation, and a
``collect`` that extends an earlier one."""

from __future__ import annotations

import json
from types import SimpleNamespace

import pytest

from geoaac_gym.cli import main
from geoaac_gym.harness.sweep import SweepSpec
from geoaac_gym.selectors import make_selector
from geoaac_gym.tasks import TASKS

REACH = "metaworld/reach-v3"


def test_a_control_of_a_misspelt_method_names_it_and_the_method_meant() -> None:
    with pytest.raises(ValueError) as caught:
        SweepSpec("ckpt", [REACH], ["geoaac", "shuffled[of=geoac]"], episodes=2)
    message = str(caught.value)
    assert "of='geoac' names no known selector" in message and "Did you mean 'geoaac'?" in message
    assert "add it" not in message
    with pytest.raises(ValueError, match=r"of='geoac' names no known selector"):
        make_selector("shuffled[of=geoac]")


def test_a_control_of_a_method_the_sweep_does_not_run_says_what_to_add() -> None:
    with pytest.raises(ValueError) as caught:
        SweepSpec("ckpt", [REACH], ["geoaac", "shuffled[of=ms]"], episodes=2)
    message = str(caught.value)
    assert (
        "draws the horizons of 'ms', which is not a selector of this sweep: add 'ms' to " in message
    )
    assert "shuffled[of=ms,horizons=h:count/...]" in message and "['geoaac'" not in message


def test_an_unknown_task_names_the_close_ones_and_how_to_list_them_not_all(
    tmp_path, capsys
) -> None:
    out = tmp_path / "out"
    assert (
        main(["sweep", "--task", "metaworld/pusj-v3", "--selector", "geoaac", "--out", str(out)])
        == 2
    )
    err = capsys.readouterr().err
    message = err.split("error: ", 1)[1]
    assert "unknown task 'metaworld/pusj-v3'. Did you mean metaworld/push-v3" in message
    assert f"all {len(TASKS)} of them: python -c" in message
    assert sum(task in message for task in TASKS) <= 4, message  # the close ones, not all


def test_an_unknown_learned_rule_lists_the_bundled_ones() -> None:
    with pytest.raises(
        ValueError, match=r"the bundled rules: mt10, mt10-nogeometry\. Did you mean 'mt10'"
    ):
        make_selector("learned[path=mt11]")


def _train_args(tmp_path, *extra: str) -> list[str]:
    data = tmp_path / "data"
    data.mkdir(exist_ok=True)
    (data / "manifest.json").write_text("{}")
    return [
        "train",
        "--data",
        str(data),
        "--out",
        str(tmp_path / "ckpt"),
        "--save-every",
        "500",
        *extra,
    ]


def test_an_interrupted_train_claims_no_checkpoint_before_the_first_save(
    tmp_path, monkeypatch, capsys
):
    from geoaac_gym.cli import train as train_cli
    from geoaac_gym.envs import collect

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(collect, "load_demonstrations", lambda path: [])
    monkeypatch.setattr(train_cli, "train", interrupted)
    assert main(_train_args(tmp_path)) == 130
    err = capsys.readouterr().err
    assert "nothing is saved yet (the first save comes at step 500, --save-every)" in err
    assert "are in" not in err and "rerunning the same command starts from step 0" in err
    state = tmp_path / "ckpt" / "train" / "training_state"
    state.mkdir(parents=True)
    (state / "training_state.json").write_text(json.dumps({"step": 1500}))
    assert main(_train_args(tmp_path)) == 130
    err = capsys.readouterr().err
    assert "the checkpoint and training state of step 1500 (the last save" in err
    assert f"are in {tmp_path / 'ckpt'}; rerun the same command to resume from step 1500" in err


@pytest.mark.parametrize("quiet", [False, True])
def test_the_final_evaluation_of_train_prints_each_task_once(tmp_path, monkeypatch, capsys, quiet):
    from geoaac_gym.cli import train as train_cli
    from geoaac_gym.envs import collect
    from geoaac_gym.harness import evaluation

    def trained(demos, out, config, *, evaluate_fn, **kwargs):
        result = evaluate_fn(None, [REACH, "metaworld/push-v3"])
        return {"training": {"step": 4, "seconds": 1.0, "final_loss": 0.5}, "evaluation": result}

    monkeypatch.setattr(collect, "load_demonstrations", lambda path: [])
    monkeypatch.setattr(train_cli, "train", trained)
    monkeypatch.setattr(evaluation, "evaluate", lambda *a, **k: SimpleNamespace(success_rate=0.5))
    assert main(_train_args(tmp_path, *(["--quiet"] if quiet else []))) == 0
    captured = capsys.readouterr()
    printed = captured.out + captured.err
    for task in (REACH, "metaworld/push-v3"):
        assert sum(task in line for line in printed.splitlines()) == 1, printed
    assert "fixed-8 success over 10 episodes per task: mean 0.500" in captured.out


def test_extending_a_collect_says_it_resumes(tmp_path, capsys) -> None:
    args = ["collect", "--task", REACH, "--max-episode-steps", "150", "--out", str(tmp_path / "d")]
    assert main([*args, "--episodes", "1", "--quiet"]) == 0
    assert "resuming" not in capsys.readouterr().err
    assert main([*args, "--episodes", "2", "--quiet"]) == 0
    err = capsys.readouterr().err
    assert err.count("resuming") == 1 and f"{REACH}: resuming: 1/2 episodes already done" in err
    assert main([*args, "--episodes", "2", "--quiet"]) == 0
    assert f"{REACH}: nothing to do: all 2 episodes already done" in capsys.readouterr().err
