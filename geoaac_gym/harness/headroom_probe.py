"""The probe of a headroom run's decisions: does what a strategy sees at a decision predict
which horizon is best there, beyond time, task and latency (``docs/headroom.md``)?

Each decision record (:mod:`geoaac_gym.harness.headroom`) gives two targets:

* ``best_h``: the one-step oracle's horizon, ``argmax_h Q(s, h)`` over the horizons run and the
  base's own step, with the oracle's tie rule
  (:func:`~geoaac_gym.harness.headroom_analysis.oracle_choice`: the base's horizon when the
  base is among the best, else the smallest best horizon), predicted by a multinomial
  logistic regression and scored by accuracy;
* ``gap``: ``max_h Q(s, h) - Q(s, h_base)``, predicted by ridge regression and scored by R²
  (one minus the squared error over the squares about the mean).

A decision where every candidate and the base have the same Q carries no label: it is counted
and left out. The models (:data:`MODELS`) read feature sets (:data:`FEATURE_SETS`): the
*baseline* (time in the episode and its square, the task, the latency), GeoAAC's geometry
(the profile, its evidence CDF F, ``k50``, ``k_hat``, ``q``), MS's entropy curve with
``k_ent`` and ``k_move``, SA's pointers ``mu_f``, ``mu_b`` with ``N_f``, ``N_b``; a set is used
on the decisions that record it, and its baseline is fitted on the same decisions.

Scores are out of fold: the episodes are split into folds (seeded, grouped by episode, so no
episode is in both a fit and its test), each fold predicted by the model fitted on the others
(features standardised on the fit's decisions, missing values at the fit's mean; an L2
penalty on the weights, not on the intercept, chosen from :data:`ALPHAS` by a cross-validation
of the fit's own episodes, so that a set of uninformative features shrinks to the featureless
model rather than overfit). Intervals are percentile bootstraps over
episodes of the out-of-fold scores (the fits held fixed); a difference to the baseline is
paired (the same resamples). The shuffled-label control permutes the targets within each task
(seeded) and runs the same folds: its scores are what the models find where there is nothing.

>>> def record(i, best):  # a decision where ``best`` (4 or 8) wins; the base runs 8
...     won = [int(best == 4), int(best == 8)]
...     return {"task": "a", "episode": i // 2, "horizons": [4, 8], "base_horizon": 8,
...             "outcomes": [[w] for w in won], "base_outcomes": [won[1]],
...             "features": {"t": i / 24, "delay": 0, "mode": "hold"}}
>>> probe = probe_decisions([record(i, b) for i, b in enumerate([4, 8] * 12)], resamples=200)
>>> probe["analysed"], probe["flat"], probe["classes"]
(24, 0, {'4': 12, '8': 12})
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from geoaac_gym.geometry import boundary
from geoaac_gym.harness.headroom_analysis import oracle_choice
from geoaac_gym.harness.headroom_features import json_value
from geoaac_gym.harness.stats import bootstrap_counts, percentile_ci, warnings_ignored

__all__ = [
    "ALPHAS",
    "FEATURE_SETS",
    "FOLDS",
    "INNER_FOLDS",
    "MODELS",
    "PROBE_JSON",
    "PROBE_MD",
    "PROBE_TAG",
    "TARGETS",
    "probe_decisions",
    "probe_markdown",
]

PROBE_MD = "probe.md"
PROBE_JSON = "probe.json"
#: SeedSequence tag of the folds (0) and the shuffled labels (1).
PROBE_TAG = 0x9B0BE
#: Folds of the cross-validation (fewer where there are fewer episodes).
FOLDS = 5
#: The L2 penalties a fit chooses from (on standardised features), and the folds it uses.
ALPHAS = (0.1, 1.0, 10.0, 100.0, 1000.0)
INNER_FOLDS = 3
#: What each feature set reads, for the report.
FEATURE_SETS = {
    "baseline": "t, t², the task (one-hot), the delay and the delay mode",
    "geoaac": "GeoAAC's profile (H), its evidence CDF F (H), k50, k_hat, q",
    "ms": "MS's entropy curve (H), k_ent, k_move",
    "sa": "SA's mu_f (H), mu_b (H), N_f, N_b",
}
#: The models: a name and the feature sets it reads (``none``: the fit's majority / mean).
MODELS = {
    "none": (),
    "baseline": ("baseline",),
    "geoaac": ("geoaac",),
    "baseline + geoaac": ("baseline", "geoaac"),
    "ms": ("ms",),
    "baseline + ms": ("baseline", "ms"),
    "sa": ("sa",),
    "baseline + sa": ("baseline", "sa"),
}
#: The targets: their metric's name.
TARGETS = {"best_h": "accuracy", "gap": "R²"}


# --- the targets and the features ------------------------------------------------------------


def _targets(record: Mapping[str, Any]) -> tuple[int, float, bool]:
    """(the oracle's horizon, the gap, whether every candidate and the base tie)."""
    successes = [int(sum(row)) for row in record["outcomes"]]
    base = int(sum(record["base_outcomes"]))
    k = len(record["base_outcomes"])
    pick = oracle_choice(successes, record["horizons"], base)
    best = int(record["base_horizon"]) if pick is None else pick
    flat = len(set(successes)) == 1 and successes[0] == base
    return best, (max(max(successes), base) - base) / k, flat


def _numbers(values: Any) -> list[float]:
    """A feature's values as floats (``None``, a non-finite number, as NaN)."""
    values = values if isinstance(values, list) else [values]
    return [math.nan if v is None else float(v) for v in values]


def _geoaac(found: Mapping[str, Any]) -> list[float]:
    profile = np.array(_numbers(found["profile"]))
    cdf = boundary(profile)[2] if np.isfinite(profile).all() else np.full(len(profile), np.nan)
    return [*profile, *cdf, *_numbers([found["k50"], found["k_hat"], found["q"]])]


_READERS = {
    "geoaac": _geoaac,
    "ms": lambda f: _numbers(f["entropy"]) + _numbers([f["k_ent"], f["k_move"]]),
    "sa": lambda f: _numbers(f["mu_f"]) + _numbers(f["mu_b"]) + _numbers([f["N_f"], f["N_b"]]),
}


def _feature_columns(records: Sequence[Mapping[str, Any]]) -> dict[str, np.ndarray]:
    """Each feature set's columns (n, p), NaN rows where a decision does not record it."""
    tasks = sorted({str(r["task"]) for r in records})
    baseline = []
    for r in records:
        f = r["features"]
        t = math.nan if f.get("t") is None else float(f["t"])
        onehot = [float(r["task"] == task) for task in tasks]
        baseline.append([t, t * t, *onehot, float(f["delay"]), float(f["mode"] == "async")])
    columns = {"baseline": np.array(baseline)}
    for name, read in _READERS.items():
        rows = [read(r["features"][name]) if name in r["features"] else None for r in records]
        width = max((len(row) for row in rows if row is not None), default=0)
        columns[name] = np.array([[math.nan] * width if row is None else row for row in rows])
    return columns


# --- the models ------------------------------------------------------------------------------


def _standardised(train: np.ndarray, test: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Both scaled by the fit's means and deviations (1 where constant), NaN at the mean."""
    with warnings_ignored(), np.errstate(all="ignore"):
        mean, scale = np.nanmean(train, axis=0), np.nanstd(train, axis=0)
    mean = np.where(np.isfinite(mean), mean, 0.0)
    scale = np.where(np.isfinite(scale) & (scale > 0), scale, 1.0)
    return np.nan_to_num((train - mean) / scale), np.nan_to_num((test - mean) / scale)


def _logistic(x: np.ndarray, y: np.ndarray, classes: int, alpha: float) -> np.ndarray:
    """Weights (p + 1, C) of the multinomial logistic regression of y (class indices) on x,
    L2 penalty ``alpha`` on all but the intercept (the last row): Newton's method with step
    halving on the penalised log-likelihood (strictly convex; the intercepts, which a common
    shift leaves unchanged, carry a vanishing penalty to pin them)."""
    design = np.hstack([x, np.ones((len(x), 1))])
    onehot = np.eye(classes)[y]
    size = design.shape[1]
    penalty = np.full((size, 1), float(alpha))
    penalty[-1] = 1e-9

    def objective(w: np.ndarray) -> tuple[float, np.ndarray]:
        z = design @ w
        z -= z.max(axis=1, keepdims=True)
        log_p = z - np.log(np.exp(z).sum(axis=1, keepdims=True))
        return -float(np.sum(onehot * log_p)) + 0.5 * float(np.sum(penalty * w * w)), log_p

    w = np.zeros((size, classes))
    value, log_p = objective(w)
    for _ in range(100):
        prob = np.exp(log_p)
        grad = design.T @ (prob - onehot) + penalty * w
        # The Hessian over (feature, class) pairs: x x^T (diag(p) - p p^T), summed over rows.
        hessian = np.empty((size, classes, size, classes))
        for a in range(classes):
            for b in range(classes):
                weight = prob[:, a] * ((a == b) - prob[:, b])
                hessian[:, a, :, b] = (design * weight[:, None]).T @ design
        hessian = hessian.reshape(size * classes, -1) + np.diag(np.repeat(penalty[:, 0], classes))
        step = np.linalg.solve(hessian, grad.ravel()).reshape(size, classes)
        scale = 1.0
        while True:
            trial, (found, trial_log_p) = w - scale * step, objective(w - scale * step)
            if found <= value or scale < 1e-8:
                break
            scale *= 0.5
        done = value - found < 1e-10 * (1.0 + abs(value))
        w, value, log_p = trial, found, trial_log_p
        if done:
            break
    return w


def _predict(
    x_fit: np.ndarray, y_fit: np.ndarray, x_test: np.ndarray, target: str, alpha: float
) -> np.ndarray:
    """One fold's predictions of ``target`` at ``x_test`` from the fit (x_fit, y_fit); no
    columns: the fit's majority class (the smallest on a tie) or mean."""
    if target == "best_h":
        classes, index = np.unique(y_fit, return_inverse=True)
        if x_fit.shape[1] == 0 or len(classes) == 1:
            return np.full(len(x_test), classes[np.argmax(np.bincount(index))])
        fit, test = _standardised(x_fit, x_test)
        w = _logistic(fit, index, len(classes), alpha)
        return classes[np.argmax(np.hstack([test, np.ones((len(test), 1))]) @ w, axis=1)]
    if x_fit.shape[1] == 0:
        return np.full(len(x_test), float(np.mean(y_fit)))
    fit, test = _standardised(x_fit, x_test)
    centred = y_fit - np.mean(y_fit)
    w = np.linalg.solve(fit.T @ fit + alpha * np.eye(fit.shape[1]), fit.T @ centred)
    return test @ w + np.mean(y_fit)


def _folds(clusters: np.ndarray, folds: int, seed: int) -> np.ndarray:
    """Each decision's fold: the episodes permuted (seeded) and dealt round the folds."""
    ids, index = np.unique(clusters, return_inverse=True)
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), PROBE_TAG, 0]))
    order = np.empty(len(ids), dtype=np.int64)
    order[rng.permutation(len(ids))] = np.arange(len(ids))
    return (order % min(folds, len(ids)))[index]


def _out_of_fold(
    x: np.ndarray,
    y: np.ndarray,
    clusters: np.ndarray,
    fold: np.ndarray,
    target: str,
    alpha: float | None = None,
) -> np.ndarray:
    """Each decision's prediction by the fit on the other folds, with the penalty ``alpha``
    (``None``: each fit's own, :func:`_tuned_alpha`)."""
    predictions = np.empty(len(y), dtype=np.float64)
    for f in np.unique(fold):
        test = fold == f
        fit_x, fit_y = x[~test], y[~test]
        penalty = _tuned_alpha(fit_x, fit_y, clusters[~test], target) if alpha is None else alpha
        predictions[test] = _predict(fit_x, fit_y, x[test], target, penalty)
    return predictions


def _tuned_alpha(x: np.ndarray, y: np.ndarray, clusters: np.ndarray, target: str) -> float:
    """The penalty of :data:`ALPHAS` of the best score in a cross-validation of the fit's own
    decisions (:data:`INNER_FOLDS` folds of its episodes); a tie takes the larger penalty."""
    inner = _folds(clusters, INNER_FOLDS, 0)
    if x.shape[1] == 0 or len(np.unique(inner)) < 2:
        return ALPHAS[-1]
    best, best_score = ALPHAS[-1], -math.inf
    for alpha in reversed(ALPHAS):
        found = _out_of_fold(x, y, clusters, inner, target, alpha)
        score = np.mean(found == y) if target == "best_h" else -np.mean((y - found) ** 2)
        if score > best_score:
            best, best_score = alpha, float(score)
    return best


def _scores(y: np.ndarray, predictions: np.ndarray, target: str, weights: np.ndarray) -> Any:
    """The metric in each resample of ``weights`` (B, n): accuracy or R²."""
    total = weights.sum(axis=1)
    if target == "best_h":
        return weights @ (predictions == y).astype(np.float64) / total
    mean = weights @ y / total
    squares = weights @ (y * y) - total * mean * mean
    with np.errstate(all="ignore"):
        return 1.0 - weights @ ((y - predictions) ** 2) / np.where(squares > 1e-12, squares, np.nan)


# --- the probe -------------------------------------------------------------------------------


def _shuffled(y: np.ndarray, tasks: np.ndarray, seed: int) -> np.ndarray:
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), PROBE_TAG, 1]))
    out = y.copy()
    for task in np.unique(tasks):
        rows = np.flatnonzero(tasks == task)
        out[rows] = y[rng.permutation(rows)]
    return out


def _interval(values: np.ndarray, level: float) -> list[float]:
    low, high = percentile_ci(values, level)
    return [float(low), float(high)]


def _present(columns: dict[str, np.ndarray], sets: Sequence[str]) -> np.ndarray:
    """The decisions that record every set of ``sets`` (a set of no columns: none)."""
    n = len(columns["baseline"])
    present = np.ones(n, dtype=bool)
    for name in sets:
        x = columns[name]
        present &= ~np.isnan(x).all(axis=1) if x.shape[1] else np.zeros(n, dtype=bool)
    return present


def _row(
    model: str,
    columns: dict[str, np.ndarray],
    data: dict[str, np.ndarray],
    target: str,
    settings: Mapping[str, Any],
    cache: dict[Any, tuple[float, np.ndarray]],
) -> dict[str, Any]:
    """One model's row of ``target``: its out-of-fold score, its difference to the baseline on
    the same decisions and its shuffled-label control, with intervals (``cache``: the scores
    already found, by feature sets, target and decisions)."""
    sets, level = MODELS[model], settings["level"]
    keep = np.flatnonzero(_present(columns, sets))
    clusters = data["clusters"][keep]
    ids, index = np.unique(clusters, return_inverse=True)
    row: dict[str, Any] = {"model": model, "decisions": len(keep), "episodes": len(ids)}
    if len(ids) < 2:
        return {**row, "value": math.nan}
    counts = bootstrap_counts(len(ids), int(settings["resamples"]), int(settings["seed"]))
    weights = counts[:, index].astype(np.float64)
    fold = _folds(clusters, int(settings["folds"]), int(settings["seed"]))

    def scores(names: Sequence[str], labels: str) -> tuple[float, np.ndarray]:
        key = (tuple(names), labels, keep.tobytes())
        if key not in cache:
            x = np.hstack([columns[n][keep] for n in names]) if names else np.empty((len(keep), 0))
            y = data[labels][keep]
            predictions = _out_of_fold(x, y, clusters, fold, target)
            whole = _scores(y, predictions, target, np.ones((1, len(y))))[0]
            cache[key] = float(whole), _scores(y, predictions, target, weights)
        return cache[key]

    value, boot = scores(sets, target)
    base, base_boot = scores(MODELS["baseline"], target)
    control, control_boot = scores(sets, "shuffled_" + target)
    return {
        **row,
        "value": value,
        "ci": _interval(boot, level),
        "baseline": base,
        "diff": value - base,
        "diff_ci": _interval(boot - base_boot, level),
        "control": control,
        "control_ci": _interval(control_boot, level),
    }


def probe_decisions(
    records: Sequence[Mapping[str, Any]],
    *,
    folds: int = FOLDS,
    seed: int = 0,
    resamples: int = 2000,
    level: float = 0.95,
) -> dict[str, Any]:
    """The probe of decision records (see the module): the counts, per target each model's
    row (:data:`MODELS`), and the answers in words; JSON-ready (NaN as ``None``)."""
    if not records:
        raise ValueError("no decision records: nothing to probe")
    targets = [_targets(r) for r in records]
    labelled = [r for r, (_, _, flat) in zip(records, targets, strict=True) if not flat]
    kept = [t for t in targets if not t[2]]
    episodes: dict[tuple[str, int], int] = {}
    for r in records:
        episodes.setdefault((str(r["task"]), int(r["episode"])), len(episodes))
    settings = {"folds": folds, "seed": seed, "resamples": resamples}
    found: dict[str, Any] = {
        "decisions": len(records),
        "episodes": len(episodes),
        "flat": len(records) - len(labelled),
        "analysed": len(labelled),
        "analysed_by_task": dict(sorted(Counter(str(r["task"]) for r in labelled).items())),
        "classes": {str(h): n for h, n in sorted(Counter(best for best, _, _ in kept).items())},
        **settings,
        "level": level,
        "alphas": ALPHAS,
        "inner_folds": INNER_FOLDS,
        "feature_sets": FEATURE_SETS,
        "targets": {},
    }
    if labelled:
        tasks = np.array([str(r["task"]) for r in labelled])
        data = {
            "clusters": np.array([episodes[(str(r["task"]), int(r["episode"]))] for r in labelled]),
            "best_h": np.array([float(best) for best, _, _ in kept]),
            "gap": np.array([gap for _, gap, _ in kept]),
        }
        for target in TARGETS:
            data["shuffled_" + target] = _shuffled(data[target], tasks, seed)
        columns = _feature_columns(labelled)
        for target, metric in TARGETS.items():
            cache: dict[Any, tuple[float, np.ndarray]] = {}
            rows = [_row(m, columns, data, target, found, cache) for m in MODELS]
            found["targets"][target] = {"metric": metric, "rows": rows}
    found["answers"] = _answers(found)
    return _json(found)


def _json(value: Any) -> Any:
    """``value`` as JSON holds it: NaN as ``None``, numbers rounded to 6 decimals."""
    if isinstance(value, Mapping):
        return {str(k): _json(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_json(v) for v in value]
    return json_value(value)


# --- the answer and the report ---------------------------------------------------------------

_SET_NAMES = {"geoaac": "GeoAAC's geometry", "ms": "MS's entropy features", "sa": "SA's pointers"}
_TARGET_NAMES = {"best_h": "the oracle's best horizon", "gap": "the Q gap max_h Q − Q(h_base)"}


def _answer(target: str, metric: str, key: str, row: Mapping[str, Any], percent: int) -> str:
    """The answer in words for one feature set: ``baseline + key`` against the baseline."""
    what = f"Adding {_SET_NAMES[key]} to time, task and latency"
    aim = _TARGET_NAMES[target]
    if row["value"] is None or "diff_ci" not in row or None in row["diff_ci"]:
        return f"{what}: not recorded on two episodes or more, no answer for {aim}."
    d, (low, high) = row["diff"], row["diff_ci"]
    control = _cell(row["control"], row["control_ci"])
    scores = (
        f"{metric} {row['value']:.3f} against {row['baseline']:.3f}, difference {d:+.3f}, "
        f"{percent}% interval [{low:+.3f}, {high:+.3f}]; shuffled-label control {control}; "
        f"{row['decisions']} decisions"
    )
    if low > 0:
        return f"{what} predicts {aim} better ({scores})."
    if high < 0:
        return f"{what} predicts {aim} worse, the added features overfit ({scores})."
    bound = max(abs(low), abs(high))
    return (
        f"{what}: no detectable difference in predicting {aim}, the interval bounds it to "
        f"±{bound:.3f} ({scores})."
    )


def _answers(found: Mapping[str, Any]) -> list[str]:
    if not found["targets"]:
        return [f"No decision has a label (all {found['decisions']} are flat): nothing to probe."]
    percent = round(100 * found["level"])
    answers = []
    for target, result in found["targets"].items():
        rows = {row["model"]: _json(row) for row in result["rows"]}
        for key in _SET_NAMES:
            answers.append(
                _answer(target, result["metric"], key, rows[f"baseline + {key}"], percent)
            )
    return answers


def _cell(value: Any, ci: Sequence[Any] | None, signed: bool = False) -> str:
    """``value [low, high]``; ``n/a`` without a value, the value alone without an interval."""
    if value is None:
        return "n/a"
    form = "+.3f" if signed else ".3f"
    if ci is None or None in ci:
        return f"{value:{form}}"
    return f"{value:{form}} [{ci[0]:{form}}, {ci[1]:{form}}]"


def probe_markdown(probe: Mapping[str, Any]) -> str:
    """The text of :func:`probe_decisions`: the counts, the answers, one table per target."""
    percent = round(100 * probe["level"])
    by_task = ", ".join(f"{t}: {n}" for t, n in probe["analysed_by_task"].items()) or "none"
    classes = ", ".join(f"h = {h}: {n}" for h, n in probe["classes"].items()) or "none"
    lines = [
        "# Probe: do the strategies' features predict where the horizon matters?",
        "",
        f"{probe['decisions']} decisions of {probe['episodes']} episodes. {probe['flat']} have "
        "the same Q for every candidate and the base (no label) and are left out; "
        f"{probe['analysed']} are analysed ({by_task}). The oracle's best horizon there: "
        f"{classes}.",
        "",
        f"Out-of-fold scores of {probe['folds']}-fold cross-validation grouped by episode "
        f"(seed {probe['seed']}); each fit's L2 penalty (on standardised features) chosen from "
        f"{', '.join(f'{a:g}' for a in probe['alphas'])} by a {probe['inner_folds']}-fold "
        "cross-validation of its own episodes (a tie takes the larger); "
        f"{percent}% percentile bootstrap intervals over episodes ({probe['resamples']} "
        "resamples), paired for the difference to the baseline; shuffled-label control: the "
        "targets permuted within each task (seeded), the same folds.",
        "",
        "## The answer",
        "",
        *(f"- {answer}" for answer in probe["answers"]),
    ]
    for target, result in probe["targets"].items():
        metric = result["metric"]
        lines += [
            "",
            f"## {target}: {_TARGET_NAMES[target]} ({metric})",
            "",
            f"| model | decisions | {metric} | − baseline (same decisions) | shuffled control |",
            "| --- | ---: | --- | --- | --- |",
        ]
        for row in result["rows"]:
            lines.append(
                f"| {row['model']} | {row['decisions']} | {_cell(row['value'], row.get('ci'))} | "
                f"{_cell(row.get('diff'), row.get('diff_ci'), signed=True)} | "
                f"{_cell(row.get('control'), row.get('control_ci'))} |"
            )
    lines += ["", "Feature sets:", ""]
    lines += [f"- {name}: {text}" for name, text in probe["feature_sets"].items()]
    lines += ["- none: no features (the fit's majority class, or its mean): the chance level"]
    return "\n".join(lines) + "\n"
