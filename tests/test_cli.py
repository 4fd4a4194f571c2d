"""``geoaac_gym.cli``: every command parses, shares its common options, derives its config
options from the library's dataclasses, and reports a bad value as a usage error (exit 2).

Fast: no command here runs a rollout (the commands' own jobs are tested in test_sweep,
test_compare, test_collect, test_train, test_study, test_report, test_calibration).
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib
import json
import re
from pathlib import Path

import pytest

from geoaac_gym import cli
from geoaac_gym.cli import common

#: Every parser: the commands, and the analyses under ``analyze``.
PARSERS = [(name,) for name in cli.COMMANDS] + [
    ("analyze", "calibration"),
    ("analyze", "calibration-check"),
]

REACH = "metaworld/reach-v3"
#: The study's configuration (``geoaac-gym study --config``).
STUDY_CONFIG = str(Path(__file__).resolve().parents[1] / "experiments" / "study" / "config.py")


def command_parser(*names: str) -> argparse.ArgumentParser:
    """The parser of ``geoaac-gym NAMES...``, built as ``geoaac-gym NAMES --help`` builds it."""
    parser = cli.build_parser(list(names))
    for name in names:
        (sub,) = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
        parser = sub.choices[name]
    return parser


def options(parser: argparse.ArgumentParser) -> dict[str, argparse.Action]:
    """``{option string: action}`` of ``parser``'s options (``--help`` left out)."""
    return {
        flag: action
        for action in parser._actions
        for flag in action.option_strings
        if flag not in ("-h", "--help")
    }


# --- every command -----------------------------------------------------------------------------


@pytest.mark.parametrize("names", PARSERS, ids=" ".join)
def test_every_command_has_help_without_markup(names, capsys):
    assert cli.main([*names, "--help"]) == 0
    out = capsys.readouterr().out
    assert out.startswith(f"usage: geoaac-gym {' '.join(names)} ")
    assert ":data:`" not in out and "``" not in out
    assert not re.search(r":[a-z]+:`", out), out  # no :mod:`x`, :func:`x`, ...
    description = command_parser(*names).description
    assert description and description.rstrip()[-1] in ".)", description  # not mid-sentence


@pytest.mark.parametrize(
    "name, module",
    [
        ("train", "geoaac_gym.policies.train"),
        ("train-horizon", "geoaac_gym.harness.train_horizon"),
        ("evaluate-experts", "geoaac_gym.harness.experts"),
        ("report", "geoaac_gym.harness.report"),
    ],
)
def test_help_is_the_clis_own_not_a_library_docstring(name, module, monkeypatch):
    before = command_parser(name).description
    monkeypatch.setattr(importlib.import_module(module), "__doc__", "Title.\n\nEdited.")
    assert command_parser(name).description == before and "Edited" not in before


def test_top_level_help_lists_every_command(capsys):
    assert cli.main(["--help"]) == 0
    out = capsys.readouterr().out
    assert all(name in out for name in cli.COMMANDS)
    assert cli.main([]) == 2  # no command: the help, as a usage error


def test_parser_function_names_dashed_commands():
    assert cli.parser_function("evaluate-policy") == "add_evaluate_policy_parser"
    assert cli.parser_function("sweep") == "add_sweep_parser"
    for name, (module, _) in cli.COMMANDS.items():
        assert callable(getattr(importlib.import_module(module), cli.parser_function(name)))


def test_the_side_entry_points_are_commands():
    assert {"evaluate-experts", "evaluate-policy", "train-sac-expert"} <= set(cli.COMMANDS)


# --- the common options ------------------------------------------------------------------------

#: (option, commands that have it, its default there).
COMMON = [
    ("--suite", ("sweep", "eval", "compare", "collect", "evaluate-policy"), []),
    ("--task", ("sweep", "eval", "compare", "collect", "train", "evaluate-policy"), []),
    ("--policy", ("sweep", "eval", "compare"), "metaworld-mt10"),
    ("--num-envs", ("sweep", "eval", "compare"), 10),
    ("--backend", ("sweep", "eval", "compare", "study"), None),  # the machine's cores
    ("--workers", ("sweep", "eval", "compare", "study"), None),
    ("--ray-address", ("sweep", "eval", "compare", "study"), None),
    ("--threads", ("sweep", "eval", "compare", "study", "train-sac-expert"), 1),
    ("--threads", ("train",), None),
    ("--quiet", ("sweep", "eval", "compare", "study", "collect", "train"), False),
    ("--overwrite", ("sweep", "eval", "compare", "collect", "train"), False),
    ("--seed", ("sweep", "eval", "compare", "evaluate-policy"), 1000),
    ("--seed", ("collect", "train", "train-sac-expert"), 0),
]


@pytest.mark.parametrize(("flag", "commands", "default"), COMMON, ids=lambda x: str(x)[:40])
def test_common_options_agree(flag, commands, default):
    actions = [options(command_parser(c))[flag] for c in commands]
    assert [a.default for a in actions] == [default] * len(actions)
    shapes = {(type(a).__name__, a.type, a.choices, a.metavar, a.nargs) for a in actions}
    assert len(shapes) == 1, shapes  # the same definition everywhere


def test_analysis_shares_the_common_options():
    calibration = options(command_parser("analyze", "calibration"))
    compare = options(command_parser("compare"))
    for flag in ("--policy", "--suite", "--task", "--threads", "--quiet", "--seed"):
        assert calibration[flag].metavar == compare[flag].metavar, flag
    assert calibration["--policy"].default == compare["--policy"].default
    assert calibration["--seed"].default == 3000  # CalibrationConfig's, not the evaluation's


def test_required_options():
    assert not options(command_parser("sweep"))["--policy"].required  # as eval and compare
    assert options(command_parser("sweep"))["--out"].required
    assert options(command_parser("eval"))["--out"].required
    assert options(command_parser("compare"))["--out"].default == "runs/compare"
    assert options(command_parser("evaluate-policy"))["--out"].required
    assert options(command_parser("study"))["--config"].required


# --- options derived from the config dataclasses -----------------------------------------------


def _configs():
    from geoaac_gym.envs.collect import CollectConfig
    from geoaac_gym.harness.calibration import CalibrationConfig
    from geoaac_gym.harness.sweep import SweepSpec
    from geoaac_gym.policies.train import TrainConfig

    return [
        # (parser, dataclass, fields that are no options, CLI defaults set apart on purpose)
        (("collect",), CollectConfig, (), {}),
        (("train",), TrainConfig, (), {}),
        (("analyze", "calibration"), CalibrationConfig, ("policy", "tasks"), {}),
        (("sweep",), SweepSpec, ("policy", "tasks", "selectors"), {"episodes": 50, "num_envs": 10}),
        (
            ("compare",),
            SweepSpec,
            ("policy", "tasks", "selectors", "stop_on_success", "max_episode_steps"),
            {"episodes": 10, "num_envs": 10},
        ),
    ]


@pytest.mark.parametrize("index", range(5))
def test_dataclass_options_have_the_dataclass_defaults(index):
    names, cls, not_options, overrides = _configs()[index]
    parser = command_parser(*names)
    flags = options(parser)
    for field in dataclasses.fields(cls):
        if field.name in not_options:
            continue
        flag = "--" + ("no-" if field.default is True else "") + field.name.replace("_", "-")
        assert flag in flags, (names, flag)
        assert flags[flag].dest == field.name
        expected = overrides.get(field.name, field.default)
        assert parser.get_default(field.name) == expected, (names, field.name)


def test_defaults_follow_the_dataclass(monkeypatch):
    """A change of a dataclass default reaches the CLI: the options are derived, not copied."""
    from geoaac_gym.envs.collect import CollectConfig
    from geoaac_gym.policies.train import TrainConfig

    for cls, name, value in ((TrainConfig, "steps", 1234), (CollectConfig, "dart_noise", 0.25)):
        field = {f.name: f for f in dataclasses.fields(cls)}[name]
        monkeypatch.setattr(field, "default", value)
    assert command_parser("train").get_default("steps") == 1234
    assert command_parser("collect").get_default("dart_noise") == 0.25
    assert "(default 1234)" in command_parser("train").format_help()


@dataclasses.dataclass(frozen=True)
class Toy:
    count: int = 3
    ratio: float = 0.5
    limit: int | None = None
    span: tuple[float, float] | None = None
    on: bool = True
    off: bool = False
    style: str = "a"
    needed: int = dataclasses.field(default=0)

    def __post_init__(self) -> None:
        if self.count < 1:
            raise ValueError(f"count must be an integer >= 1, got {self.count}")


def _toy_parser(**kwargs) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="toy")
    help = {f.name: f"the {f.name}" for f in dataclasses.fields(Toy)}
    help["limit"] = "the limit (default: none)"
    common.add_dataclass_options(parser, Toy, help=help, choices={"style": "ab"}, **kwargs)
    return parser


def test_add_dataclass_options_and_config_from_args():
    parser = _toy_parser(exclude=("needed",))
    args = parser.parse_args([])
    assert common.config_from_args(Toy, args) == Toy()
    args = parser.parse_args(
        ["--count", "5", "--ratio", "2", "--limit", "7", "--span", "1", "2", "--no-on", "--off"]
    )
    assert common.config_from_args(Toy, args, style="b") == Toy(
        5, 2.0, 7, (1.0, 2.0), False, True, "b"
    )
    text = parser.format_help()
    assert "--count N" in text and "(default 3)" in text and "(default 0.5)" in text
    assert "the limit (default: none)" in text and "--limit N" in text
    with pytest.raises(ValueError, match=r"^--count must be an integer >= 1, got 0$"):
        common.config_from_args(Toy, parser.parse_args(["--count", "0"]))
    with pytest.raises(SystemExit):
        parser.parse_args(["--style", "c"])
    assert "needed" not in vars(args)
    with pytest.raises(KeyError):  # every option needs its help text
        common.add_dataclass_options(argparse.ArgumentParser(), Toy, help={})


def test_a_field_without_default_needs_one():
    @dataclasses.dataclass
    class NoDefault:
        size: int

    with pytest.raises(TypeError, match="no default"):
        common.add_dataclass_options(argparse.ArgumentParser(), NoDefault, help={"size": "s"})
    parser = argparse.ArgumentParser()
    common.add_dataclass_options(parser, NoDefault, help={"size": "s"}, defaults={"size": 4})
    assert parser.get_default("size") == 4


def test_plain_and_describe_render_markup():
    text = "See :mod:`geoaac_gym.harness.sweep` and :func:`~a.b.load`, ``x`` and :data:`Y`::"
    assert common.plain(text) == "See geoaac_gym.harness.sweep and load, x and Y:"
    doc = "Title.\n\n\nA ``literal``\nline.\n\n::\n\n    code here\n\n>>> 1\n1\n\n* one\n  more\n* two"
    assert common.describe(doc) == "Title.\n\nA literal line.\n\n* one more\n* two"


# --- bad values: exit 2, a message naming the option, no traceback -----------------------------

BAD = [
    (["sweep", "--policy", "p", "--task", REACH, "--selector", "fixed-4", "--out", "{tmp}",
      "--episodes", "0"], "--episodes must be an integer >= 1, got 0"),
    (["sweep", "--policy", "p", "--task", REACH, "--selector", "fixed-4", "--out", "{tmp}",
      "--threads", "0"], "--threads must be an integer >= 1, got 0"),
    (["sweep", "--policy", "p", "--task", REACH, "--selector", "fixed-4", "--out", "{tmp}",
      "--backend", "inprocess", "--workers", "2"], "--workers > 1 needs --backend process or ray"),
    (["sweep", "--policy", "p", "--task", REACH, "--selector", "fixed-4", "--out", "{tmp}",
      "--backend", "process", "--workers", "0"], "--workers must be an integer >= 1, got 0"),
    (["sweep", "--policy", "p", "--task", REACH, "--selector", "fixed-4", "--out", "{tmp}",
      "--block-size", "0"], "--block-size must be an integer >= 1, got 0"),
    (["compare", "--episodes", "many"], "argument --episodes: invalid int value: 'many'"),
    (["eval", "--task", REACH, "--out", "{tmp}", "--num-envs", "0"], "--num-envs must be an integer >= 1"),
    (["collect", "--task", REACH, "--out", "{tmp}", "--episodes", "0"],
     "--episodes must be an integer >= 1, got 0"),
    (["collect", "--task", REACH, "--out", "{tmp}", "--dart-noise", "-1"],
     "--dart-noise must be a finite number >= 0"),
    (["collect", "--task", REACH, "--out", "{tmp}", "--speed-range", "2", "1"],
     "--speed-range must be (lo, hi) with 0 < lo <= hi"),
    (["collect", "--task", REACH, "--out", "{tmp}", "--demo-style", "fancy"],
     "argument --demo-style: invalid choice: 'fancy'"),
    (["train", "--data", "{tmp}", "--out", "{tmp}", "--lr", "0"], "--lr must be a positive number"),
    (["train", "--data", "{tmp}", "--out", "{tmp}", "--time-sampling", "x"],
     "argument --time-sampling: invalid choice"),
    (["analyze", "calibration", "--out", "{tmp}", "--samples", "2"],
     "--samples must be an integer >= 3, got 2"),
    (["study", "--config", STUDY_CONFIG, "--workers", "0"], "--workers must be an integer >= 1, got 0"),
    (["evaluate-experts", "--episodes", "0"], "--episodes must be an integer >= 1, got 0"),
    (["evaluate-policy", "p", "--task", REACH, "--out", "{tmp}/r.json", "--horizons", "0"],
     "--horizons must be an integer >= 1, got 0"),
    (["evaluate-policy", "p", "--task", "metaworld/nope-v3", "--out", "{tmp}/r.json"],
     "--task metaworld/nope-v3: unknown task 'metaworld/nope-v3'"),
    (["evaluate-policy", "p", "--suite", "metaworld-mt05", "--out", "{tmp}/r.json"],
     "--suite metaworld-mt05: unknown suite 'metaworld-mt05'. Did you mean metaworld-mt50 or"),
    (["sweep", "--task", "reach-v3", "--selector", "fixed-4", "--out", "{tmp}"],
     "--task reach-v3: unknown task 'reach-v3'. Did you mean metaworld/reach-v3? Tasks are metaworld/..."),
    (["sweep", "--task", "reach-v3", "--selector", "fixed-4", "--out", "{tmp}"],
     "Did you mean metaworld/reach-v3"),
    (["sweep", "--task", "robotics/FetchReach-v4", "--task", "robotics/FetchPush-v4@shift-0.2",
      "--selector", "fixed-4", "--out", "{tmp}/new/run"],
     "metaworld-mt10 was not trained on robotics/FetchReach-v4, robotics/FetchPush-v4@shift-0.2 "
     "(its tasks: metaworld/reach-v3"),
    (["sweep", "--task", "robotics/FetchReach-v4", "--task", "robotics/FetchPush-v4@shift-0.2",
      "--selector", "fixed-4", "--out", "{tmp}/new/run"],
     "; the bundled policy `fetch` knows them: --policy fetch"),
    (["sweep", "--suite", "fetch", "--selector", "fixed-4", "--out", "{tmp}/new/run"],
     "; the bundled policy `fetch` knows robotics/FetchReach-v4, robotics/FetchPush-v4, "
     "robotics/FetchPickAndPlace-v4: --policy fetch"),
    (["collect", "--suite", "mt10", "--out", "{tmp}"], "Did you mean metaworld-mt10?"),
    (["analyze", "calibration", "--suite", "Fetch", "--out", "{tmp}"], "Did you mean fetch?"),
    (["study", "--config", STUDY_CONFIG, "shift-02"], "REGIME shift-02: unknown regime. Did you mean shift-0.2"),
    (["study", "--config", "{tmp}/study.py", "--list"], "out/study.py: no such file (a Python file"),
    (["study", "--list"], "the following arguments are required: --config"),
    (["train-sac-expert", "--env", "Reacher-v5", "--steps", "0"], "--steps must be an integer >= 1"),
    (["train-sac-expert", "--env", "Walker-v5", "--steps", "10"], "argument --env: invalid choice"),
]  # fmt: skip


@pytest.mark.parametrize(
    ("argv", "message"), BAD, ids=lambda x: " ".join(x)[:60] if isinstance(x, list) else ""
)
def test_bad_values_are_usage_errors(argv, message, tmp_path, capsys):
    argv = [a.format(tmp=tmp_path / "out") for a in argv]
    assert cli.main(argv) == 2
    err = capsys.readouterr().err
    command = argv[0] if argv[0] != "analyze" else "analyze calibration"
    assert f"geoaac-gym {command}: error: " in err and message in err, err
    assert "Traceback" not in err
    assert not (tmp_path / "out").exists()  # refused before anything was written


# --- the command skeleton: failures leave no empty directories; Ctrl-C --------------------------


def _skeleton(body, **kwargs) -> tuple[argparse.ArgumentParser, argparse.Namespace]:
    parser = argparse.ArgumentParser(prog="geoaac-gym demo")
    common.add_run_options(parser, out="unused", quiet="q")
    common.set_command(parser, body, **kwargs)
    return parser, parser.parse_args([])


def test_a_failed_command_removes_the_directories_it_made_empty(tmp_path, capsys):
    out = tmp_path / "a" / "b" / "run"

    def fails_after_mkdir(args):
        common.check_out(args.out)  # makes --out (and its parents)
        raise ValueError("--episodes must be an integer >= 1, got 0")

    parser, args = _skeleton(fails_after_mkdir)
    args.out = str(out)
    with pytest.raises(SystemExit) as exit_:
        args.func(args)
    assert exit_.value.code == 2 and "--episodes must be" in capsys.readouterr().err
    assert not (tmp_path / "a").exists()  # every directory the command made is gone

    (tmp_path / "kept").mkdir()
    args.out = str(tmp_path / "kept" / "run")

    def fails_after_writing(args):
        common.check_out(args.out)
        (tmp_path / "kept" / "run" / "run.json").write_text("{}")
        raise ValueError("later")

    parser, _ = _skeleton(fails_after_writing)
    with pytest.raises(SystemExit):
        parser.get_default("func")(args)
    assert (tmp_path / "kept" / "run" / "run.json").exists()  # something written: kept


def test_ctrl_c_is_one_line_and_status_130(tmp_path, capsys):
    from geoaac_gym.utils.progress import JobCount, track

    def interrupted_body(args):
        job = track(JobCount(480, done=None))
        job.done = 200
        job.update(3)
        raise KeyboardInterrupt

    _, args = _skeleton(interrupted_body, saved="finished episodes are saved in {out}")
    args.out = str(tmp_path / "run")
    assert args.func(args) == 130
    err = capsys.readouterr().err
    assert err == (
        f"interrupted after 3 episodes (203/480 done); finished episodes are saved in "
        f"{tmp_path / 'run'}; rerun the same command to resume\n"
    )

    def before_any_job(args):
        raise KeyboardInterrupt

    _, args = _skeleton(before_any_job)
    assert args.func(args) == 130
    assert capsys.readouterr().err == "interrupted; rerun the same command to resume\n"


def test_progress_words():
    from geoaac_gym.utils.progress import JobCount, Progress, current_job, plural

    assert [plural(n, "episode") for n in (0, 1, 2)] == ["0 episodes", "1 episode", "2 episodes"]
    assert JobCount(480).resume_line() is None  # a fresh run says nothing
    assert JobCount(480, done=200).resume_line() == "resuming: 200/480 episodes already done"
    assert JobCount(1, done=1).resume_line() == "nothing to do: all 1 episode already done"
    job = JobCount(480, done=200)
    job.update(280)
    assert job.finish_line(125.4, "runs/x") == "ran 280 episodes in 125 s (480/480 done) -> runs/x"
    job = JobCount(2, done=1)
    job.update(1)
    assert job.finish_line(0.2) == "ran 1 episode in 0 s (2/2 done)"
    with Progress(50, "train", done=20, unit="step", enabled=False) as bar:
        bar.update(1)
        bar.resume(4)  # known later: done before, not run now
    assert current_job() is bar.job
    assert bar.job.interrupt_line() == "interrupted after 1 step (25/50 done)"


def test_policy_obs_of_another_env_names_the_likely_mismatch():
    import numpy as np

    from geoaac_gym.policies import load

    policy = load("metaworld-mt10")
    with pytest.raises(ValueError) as error:
        policy.predict_batch(np.zeros((1, 28)), tasks=REACH)
    message = str(error.value)
    assert message.startswith("obs must have shape (B, 39), got (1, 28): 28 numbers per ")
    assert "its tasks are metaworld/reach-v3" in message and "fetch" in message


# --- the new commands, through cli.main --------------------------------------------------------


def test_evaluate_experts_runs_through_main(tmp_path, monkeypatch, capsys):
    from geoaac_gym.cli import experts

    calls = []

    def fake(task, episodes, seed0):
        calls.append((task, episodes, seed0))
        row = {"task": task, "episodes": episodes, "n_success": 1, "success_rate": 1.0}
        return {**row, "mean_return": 2.0, "mean_length": 3.0, "wall_s": 0.1}

    monkeypatch.setattr(experts, "evaluate_task", fake)
    monkeypatch.setattr(experts, "format_table", lambda rows: f"table of {len(rows)}")
    path = tmp_path / "experts.json"
    argv = [
        "evaluate-experts",
        "--episodes",
        "3",
        "--seed0",
        "7",
        "--tasks",
        REACH,
        "robotics/FetchReach-v4",
    ]
    assert cli.main([*argv, "--json", str(path)]) == 0
    assert calls == [(REACH, 3, 7), ("robotics/FetchReach-v4", 3, 7)]
    assert "table of 2" in capsys.readouterr().out
    data = json.loads(path.read_text())
    assert data["meta"]["episodes"] == 3 and data["meta"]["seed0"] == 7
    assert [r["task"] for r in data["results"]] == [REACH, "robotics/FetchReach-v4"]


def test_evaluate_policy_runs_through_main(tmp_path, monkeypatch, capsys):
    from geoaac_gym.cli import model_card

    calls = []
    monkeypatch.setattr(model_card, "run", lambda *a: calls.append(a) or {"fake": True})
    monkeypatch.setattr(model_card, "markdown_table", lambda result: f"card {result}")
    out = tmp_path / "results.json"
    argv = ["evaluate-policy", "fetch", "--task", REACH, "--horizons", "1", "8", "--out", str(out)]
    assert cli.main([*argv, "--no-experts"]) == 0
    assert calls == [("fetch", [REACH], [1, 8], 50, 1000, out, 25, False)]
    assert "card {'fake': True}" in capsys.readouterr().out


def test_train_sac_expert_defaults():
    from geoaac_gym.envs.experts import DATA_DIR

    parser = command_parser("train-sac-expert")
    assert parser.get_default("out") == str(DATA_DIR)  # envs/experts_data, where experts load from
    assert options(parser)["--env"].choices == ["Pusher-v5", "Reacher-v5"]
    assert parser.get_default("save_every") == 25000 and parser.get_default("threads") == 1


def test_train_sac_expert_resumes_its_run_refuses_another_seed_and_overwrite_restarts(
    tmp_path, capsys
):
    pytest.importorskip("stable_baselines3")
    ckpt, out = tmp_path / "ckpt", tmp_path / "out"
    ckpt.mkdir()
    for name in ("Reacher-v5.zip", "Reacher-v5_buffer.pkl"):
        (ckpt / name).write_bytes(b"")  # a saved run: never loaded, the rerun is refused first
    meta = {"seed": 1, "learning_starts": 100, "wall_time_s": 1.0}
    (ckpt / "Reacher-v5_meta.json").write_text(json.dumps(meta))
    args = ["train-sac-expert", "--env", "Reacher-v5", "--steps", "10", "--eval-episodes", "1"]
    args += ["--ckpt-dir", str(ckpt), "--out", str(out)]
    assert cli.main([*args, "--seed", "2"]) == 2
    assert "--seed (1 there, 2 now)" in capsys.readouterr().err
    assert cli.main([*args, "--seed", "1", "--learning-starts", "50"]) == 2
    assert "--learning-starts (100 there, 50 now)" in capsys.readouterr().err
    assert cli.main([*args, "--seed", "2", "--overwrite"]) == 0  # the saved run is dropped
    assert "resuming" not in capsys.readouterr().out
    saved = json.loads((ckpt / "Reacher-v5_meta.json").read_text())
    assert saved["seed"] == 2 and saved["training_steps"] == 10
    assert cli.main([*args, "--seed", "2", "--steps", "20"]) == 0  # the same command resumes
    assert "resuming: 10/20 steps already done" in capsys.readouterr().out
    assert json.loads((ckpt / "Reacher-v5_meta.json").read_text())["training_steps"] == 20


def test_eval_takes_an_episode_limit(tmp_path):
    assert command_parser("eval").get_default("max_episode_steps") is None
    code = cli.main(
        ["eval", "--task", "metaworld/reach-v3", "--selector", "fixed-8", "--episodes", "1",
         "--max-episode-steps", "16", "--out", str(tmp_path), "--quiet"]
    )  # fmt: skip
    assert code == 0
    (record,) = [json.loads(line) for line in (tmp_path / "episodes.jsonl").open()]
    assert record["length"] == 16 and record["horizons"] == [8, 8]


def test_a_missing_extra_is_a_usage_error_not_a_traceback(tmp_path, capsys):
    if importlib.util.find_spec("lerobot") is not None:
        pytest.skip("checks the message where lerobot is not installed")
    (tmp_path / "pi0").mkdir()
    (tmp_path / "pi0" / "config.json").write_text("{}")
    code = cli.main(
        ["eval", "--policy", f"lerobot:{tmp_path / 'pi0'}", "--task", "metaworld/push-v3",
         "--episodes", "1", "--out", str(tmp_path / "run")]
    )  # fmt: skip
    assert code == 2
    err = capsys.readouterr().err
    assert 'pip install "geoaac-gym[lerobot]"' in err and "Traceback" not in err
    assert not (tmp_path / "run").exists()  # the failed command left no empty run directory
