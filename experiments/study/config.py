"""The study: every horizon selector in every execution regime (``docs/results.md``).

Run it with ``python experiments/study/run.py REGIME`` (or ``geoaac-gym study --config
experiments/study/config.py REGIME``); the results go to ``results/study/`` at the root of
the repository, wherever it is run from.

The evaluation regimes (``kind="evaluation"``) run 50 paired episodes per task from run seed
1000: the first round's eleven methods (:data:`STUDY_METHODS`), then the second round's
(:func:`evaluation_methods`): the null controls ``shuffled[of=geoaac|ms|sa]``, our variants
``geoaac-scaled`` (at each policy's motion scale, :data:`MOTION_SCALES`) and, under async
latency, ``geoaac-latency``, the tuned configurations (:data:`TUNED`), then the learned
rules (:data:`LEARNED`). Tuning regimes run on seeds kept apart (run seed 5000):
``tuning-hold-4`` (the first round: 8 configurations each of GeoAAC, MS and SA) and
``tuning-async-4`` (the second, off the ceiling: 6 each of GeoAAC with alpha on M's scale,
MS, SA and the privileged ``phase-reference``). The ``scale-*`` regimes measure the chunk
motion M of the other policies on tuning seeds
(:func:`~geoaac_gym.harness.study_tuning.median_chunk_motion`).

>>> sorted(REGIMES)[:3]
['async-4', 'clean', 'fetch']
>>> REGIMES["hold-4"].suite, REGIMES["hold-4"].seed
('metaworld-mt10@delay-4', 1000)
"""

from __future__ import annotations

from pathlib import Path

from experiments.study.summary import PREVIEW_UNTIL, render_summary
from geoaac_gym.harness.study import Regime, Study

#: Where the study's results live: ``results/study`` at the root of the repository.
RESULTS = Path(__file__).resolve().parents[2] / "results" / "study"

#: The methods of every evaluation regime, in report order.
STUDY_METHODS = (
    *(f"fixed-{h}" for h in (1, 2, 4, 8, 12, 16)),
    *("ms", "sa", "geoaac", "geoaac-uncorrected", "geoaac-nomotion"),
)

#: The tuning budget: 8 configurations per adaptive method, each grid holding the default
#: (GeoAAC k_min=4, alpha=3; MS move_threshold=3; SA attention step 3). SA's attention step
#: has T = 8 possible values: all of them. fixed-8 runs on the same seeds as a yardstick.
TUNING_METHODS = (
    "fixed-8",
    *(f"geoaac[k_min={k},alpha={a}]" for k in (2, 4, 6, 8) for a in (1.5, 3.0)),
    *(f"ms[move_threshold={m}]" for m in (0.5, 1.0, 1.5, 2.0, 3.0, 4.0, 6.0, 8.0)),
    *(f"sa[attention_step={s}]" for s in range(1, 9)),
)

#: The second round's tuning budget, on seeds apart from the evaluation (5000) in a
#: regime off the ceiling: 6 configurations each for GeoAAC (its motion scale alpha on the
#: scale of the chunk motion M, median ~15 action units), MS, SA and the privileged phase
#: reference, each grid holding the method's default; fixed-4/8/12 as yardsticks.
SECOND_TUNING_METHODS = (
    *(f"fixed-{h}" for h in (4, 8, 12)),
    *(f"geoaac[k_min={k},alpha={a}]" for k in (4, 8) for a in (3.0, 8.0, 16.0)),
    *(f"ms[move_threshold={m}]" for m in (1.0, 2.0, 3.0, 4.0, 6.0, 8.0)),
    *(f"sa[attention_step={s}]" for s in (1, 2, 3, 4, 6, 8)),
    *(
        f"phase-reference[near={n},far={f}]"
        for n, f in ((4, 8), (4, 12), (8, 4), (8, 12), (12, 4), (12, 8))
    ),
)

#: The null control of each adaptive method: its horizons at random times.
CONTROLS = tuple(f"shuffled[of={m}]" for m in ("geoaac", "ms", "sa"))
#: The families the second round tunes on ``tuning-async-4``.
TUNED_FAMILIES = ("geoaac", "ms", "sa", "phase-reference")

MT10, MULTIMODAL = "metaworld-mt10", "metaworld-mt10-multimodal"
FETCH_TASKS = ",".join(f"robotics/{t}-v4" for t in ("FetchReach", "FetchPush", "FetchPickAndPlace"))

#: ``geoaac-scaled``'s alpha per policy: the median chunk motion on tuning seeds
#: (:func:`~geoaac_gym.harness.study_tuning.median_chunk_motion` of
#: :data:`MOTION_SCALE_SOURCES`), held to the committed episodes by ``tests/test_study.py``.
MOTION_SCALES = {MT10: 15.1, MULTIMODAL: 11.3, "fetch": 6.4}
#: Where each policy's motion scale is measured: (regime, method).
MOTION_SCALE_SOURCES = {
    MT10: ("tuning-hold-4", "geoaac[alpha=3.0,k_min=4]"),
    MULTIMODAL: ("scale-multimodal", "geoaac"),
    "fetch": ("scale-fetch", "geoaac"),
}
#: The second round's tuned configurations:
#: :func:`~geoaac_gym.harness.study_tuning.tuned_configurations` of the committed
#: ``tuning-async-4`` episodes, written here after it ran (a test holds them to the episodes).
TUNED = {
    "geoaac": "geoaac[alpha=16.0,k_min=4]",
    "ms": "ms[move_threshold=3.0]",
    "sa": "sa[attention_step=1]",
    "phase-reference": "phase-reference[far=4,near=12]",
}
#: The learned horizon rules: the rule bundled for the MT10 policy and its
#: ablation without the geometry features, trained with ``geoaac-gym train-horizon`` on
#: tuning seeds (``geoaac_gym/selectors/learned_rules/``). Every evaluation regime runs both
#: and the rule's shuffled control; under the multimodal and Fetch policies the MT10 rule
#: is a transfer (the same chunk size and action layout, another policy).
LEARNED = ("learned[path=mt10]", "learned[path=mt10-nogeometry]")

#: Every tuning and motion-scale regime: seeds apart from the evaluation.
TUNING_SEED = 5000
#: The reference of the tuning regimes: GeoAAC's default configuration.
TUNING_REFERENCE = "geoaac[alpha=3.0,k_min=4]"


def evaluation_methods(policy: str, suite: str) -> tuple[str, ...]:
    """The methods of an evaluation regime: the first round's (:data:`STUDY_METHODS`), then
    the second round's: the null controls, our variants (``geoaac-latency`` only under
    async latency: elsewhere it is ``geoaac`` bit for bit), the tuned privileged reference and
    the tuned configurations of GeoAAC, MS and SA that are not their defaults (a default
    would run the same rule again under another label); then the learned rules
    (:data:`LEARNED`) with the first one's shuffled control."""
    from geoaac_gym.selectors import make_selector
    from geoaac_gym.tasks import TaskName

    ours = [f"geoaac-scaled[alpha={MOTION_SCALES[policy]}]"]
    latency = TaskName.parse(suite).latency
    if latency is not None and latency.mode in ("async", "rtc"):
        ours.append("geoaac-latency")
    tuned = [
        name
        for family, name in TUNED.items()
        if family != "phase-reference" and make_selector(name).label_options
    ]
    learned = (LEARNED[0], f"shuffled[of={LEARNED[0]}]", *LEARNED[1:])
    return (*STUDY_METHODS, *CONTROLS, *ours, TUNED["phase-reference"], *tuned, *learned)


def _evaluation(name: str, policy: str, suite: str, description: str) -> Regime:
    """An evaluation regime: 50 paired episodes per task from run seed 1000, 25 envs side by
    side, GeoAAC the reference of the paired tests."""
    return Regime(
        name,
        policy,
        suite,
        description,
        evaluation_methods(policy, suite),
        episodes=50,
        seed=1000,
        num_envs=25,
        reference="geoaac",
        kind="evaluation",
    )


def _tuning(
    name: str, suite: str, description: str, selectors: tuple[str, ...], **kw: int
) -> Regime:
    """A tuning regime of the MT10 policy: 10 episodes per task on the tuning seeds, GeoAAC's
    default configuration the reference."""
    return Regime(
        name,
        MT10,
        suite,
        description,
        selectors,
        episodes=10,
        seed=TUNING_SEED,
        reference=TUNING_REFERENCE,
        kind="tuning",
        **kw,
    )


def _scale(name: str, policy: str, suite: str, episodes: int) -> Regime:
    """A motion-scale regime: GeoAAC alone with ``policy`` on the tuning seeds."""
    return Regime(
        f"scale-{name}",
        policy,
        suite,
        f"GeoAAC's chunk motion M with the {name} policy on tuning seeds (the motion "
        "scale of geoaac-scaled)",
        selectors=("geoaac",),
        episodes=episodes,
        seed=TUNING_SEED,
        num_envs=25,
        reference="geoaac",
        kind="scale",
    )


def _shift(s: str) -> Regime:
    return _evaluation(
        f"shift-{s}",
        MT10,
        f"metaworld-mt10@shift-{s}",
        f"MT10, objects and goals start outside the training range, in a band {s} of its "
        f"width (LIBERO-Pro Shift-{s})",
    )


#: The regimes, in the order ``--all`` runs them and the summary lists them.
REGIMES: dict[str, Regime] = {
    r.name: r
    for r in (
        _evaluation("clean", MT10, "metaworld-mt10", "MT10, no perturbation"),
        *(_shift(s) for s in ("0.2", "0.3", "0.4")),
        _evaluation(
            "hold-4",
            MT10,
            "metaworld-mt10@delay-4",
            "MT10, 50 ms inference latency (4 control steps), the robot holding still meanwhile",
        ),
        _evaluation(
            "async-4",
            MT10,
            "metaworld-mt10@async-4",
            "MT10, 50 ms inference latency, the previous chunk running on meanwhile",
        ),
        _evaluation("multimodal", MULTIMODAL, "metaworld-mt10", "multimodal demonstrations, MT10"),
        _evaluation(
            "multimodal-hold-4",
            MULTIMODAL,
            "metaworld-mt10@delay-4",
            "multimodal demonstrations, MT10, 50 ms latency (hold)",
        ),
        _evaluation(
            "fetch",
            "fetch",
            FETCH_TASKS,
            "Fetch Reach, Push and PickAndPlace (the tasks with a scripted expert)",
        ),
        _tuning(
            "tuning-hold-4",
            "metaworld-mt10@delay-4",
            "sensitivity of each adaptive method's parameters, on seeds apart from the evaluation",
            TUNING_METHODS,
            num_envs=25,
        ),
        _tuning(
            "tuning-async-4",
            "metaworld-mt10@async-4",
            "second round's tuning, off the ceiling (fixed horizons 76-92 % in async-4): equal "
            "budgets, seeds apart from the evaluation",
            SECOND_TUNING_METHODS,
            num_envs=10,
        ),
        # Fetch's episodes hold about 2 decisions each: more episodes per task
        _scale("multimodal", MULTIMODAL, "metaworld-mt10", 5),
        _scale("fetch", "fetch", FETCH_TASKS, 20),
    )
}

STUDY = Study(
    regimes=REGIMES,
    results=RESULTS,
    render_summary=render_summary,
    preview_until=PREVIEW_UNTIL,
)
