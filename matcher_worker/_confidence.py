"""How likely a fix is right: ``p_right`` from the matcher's evidence, by a fitted logistic model.

A score alone does not say whether a fix is right: texture and clutter move right and wrong
scores alike, and a busy template collects hits wherever edges fall. The matcher has more to go
on (:data:`FEATURES`, computed in :meth:`Matcher._refine`):

``score``       the best score in [0, 1];
``corrected``   the same less its chance level, ``(s - e) / (1 - e)``, with ``e`` what the query's
                edges would score at random places of their rows in the best template;
``ambiguity``   the best rival's score over the best's (another place, or the same place turned);
``sharpness``   how far the best template's neighbours fall below it, ``1 - mean(neighbours) / best``;
``rise``        how much higher the score surface climbs just outside a narrowed window (the 3 x 3
                neighbouring templates at +-2 shifts of the best), ``max / best - 1``: the peak lies
                beyond the window, so the window is in the wrong place (0 for a global search);
``log_edges``   ``log`` of the query's edge count;
``global``      1 for a global search, 0 for a narrowed one.

``p_right`` is the logistic ``1 / (1 + exp(-(w . z + b)))`` of the standardised features ``z``,
the probability that the fix lies within max(0.5 m, the grid) and 5 degrees of the truth. The
weights are fitted (:func:`fit_confidence`, ``bench/calibrate.py``) on simulated frames of
several maps and cameras and kept, versioned, in ``confidence-<score>.json`` beside this module.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

FEATURES = ("score", "corrected", "ambiguity", "sharpness", "rise", "log_edges", "global")
FORMAT_VERSION = 1
RIGHT_YAW_DEG = 5.0
RIGHT_MIN_XY_M = 0.5


def roc_auc(p: np.ndarray, right: np.ndarray) -> float:
    """ROC AUC of (N,) ``p`` for (N,) bool ``right``: the chance that a right fix has a higher ``p``
    than a wrong one (ties count half); NaN without both kinds."""
    p, right = np.asarray(p, np.float64), np.asarray(right, bool)
    pos, neg = p[right], p[~right]
    if not len(pos) or not len(neg):
        return float("nan")
    values = np.concatenate([pos, neg])
    order = np.argsort(values, kind="stable")
    ranks = np.empty(len(order))
    ranks[order] = np.arange(1, len(order) + 1)
    for v in np.unique(values):  # average ranks of ties
        tied = values == v
        ranks[tied] = ranks[tied].mean()
    return float((ranks[: len(pos)].sum() - len(pos) * (len(pos) + 1) / 2) / (len(pos) * len(neg)))


def right_radius_m(grid_m: float) -> float:
    """A fix within this of the truth (and :data:`RIGHT_YAW_DEG`) counts as right: max(0.5 m, the grid)."""
    return max(RIGHT_MIN_XY_M, float(grid_m))


@dataclass(frozen=True)
class ConfidenceModel:
    """A fitted logistic model of ``P(fix right | features)``.

    Attributes:
        score: the similarity it was fitted for (``oriented`` or ``paper``).
        weights: (F,) over the standardised :data:`FEATURES`.
        bias: the intercept.
        mean, scale: (F,) the standardisation: ``z = (x - mean) / scale``.
        fitted_on: what it was fitted on (maps, presets, seeds, counts), for the record.
        version: the file format's version.
    """

    score: str
    weights: np.ndarray
    bias: float
    mean: np.ndarray
    scale: np.ndarray
    fitted_on: dict = field(default_factory=dict)
    version: int = FORMAT_VERSION

    def p_right(self, features: dict[str, float]) -> float:
        """The probability that a fix with these ``features`` (every name of :data:`FEATURES`) is right."""
        x = np.array([float(features[name]) for name in FEATURES])
        if not np.all(np.isfinite(x)):
            return 0.0
        return float(1.0 / (1.0 + math.exp(-float(np.clip(self.logit(x), -50.0, 50.0)))))

    def logit(self, x: np.ndarray) -> np.ndarray:
        """(...) log-odds of (..., F) raw feature rows."""
        return standardise(x, self.mean, self.scale) @ self.weights + self.bias

    def to_json(self) -> str:
        return json.dumps({
            "version": self.version, "score": self.score, "features": list(FEATURES),
            "weights": self.weights.tolist(), "bias": self.bias, "mean": self.mean.tolist(),
            "scale": self.scale.tolist(), "fitted_on": self.fitted_on,
        }, indent=2) + "\n"


# Standardised features are clipped to this many standard deviations: a query far outside what the
# model was fitted on (a 64 x 48 camera's few edges) must not drive p_right to 0 or 1 on its own.
Z_CLIP = 4.0


def standardise(x: np.ndarray, mean: np.ndarray, scale: np.ndarray) -> np.ndarray:
    return np.clip((np.asarray(x, np.float64) - mean) / scale, -Z_CLIP, Z_CLIP)


def model_path(score: str) -> Path:
    """The fitted model shipped for ``score``."""
    return Path(__file__).with_name(f"confidence-{score}.json")


def load_confidence(path: str | Path) -> ConfidenceModel:
    """Reads a model written by :meth:`ConfidenceModel.to_json`.

    Raises:
        ValueError: missing, unreadable, of another format version, or for other features.
    """
    try:
        data = json.loads(Path(path).read_text())
    except FileNotFoundError:
        raise ValueError(f"confidence model {path} does not exist; fit one with bench/calibrate.py") from None
    except json.JSONDecodeError as error:
        raise ValueError(f"confidence model {path} is not valid JSON: {error}") from None
    if data.get("version") != FORMAT_VERSION:
        raise ValueError(f"confidence model {path} has format version {data.get('version')!r}, "
                         f"this matcher reads {FORMAT_VERSION}")
    if tuple(data.get("features", ())) != FEATURES:
        raise ValueError(f"confidence model {path} was fitted on features {data.get('features')}, "
                         f"this matcher computes {list(FEATURES)}")
    arrays = [np.asarray(data[k], np.float64) for k in ("weights", "mean", "scale")]
    if any(a.shape != (len(FEATURES),) or not np.all(np.isfinite(a)) for a in arrays) or np.any(arrays[2] <= 0):
        raise ValueError(f"confidence model {path}: weights, mean and scale must be {len(FEATURES)} finite "
                         "numbers (scale positive)")
    return ConfidenceModel(str(data["score"]), arrays[0], float(data["bias"]), arrays[1], arrays[2],
                           dict(data.get("fitted_on", {})))


def fit_confidence(x: np.ndarray, right: np.ndarray, *, score: str, l2: float = 1e-2,
                   fitted_on: dict | None = None) -> ConfidenceModel:
    """Logistic regression of ``right`` on the feature rows ``x`` (Newton's method, an L2 penalty).

    Args:
        x: (M, F) raw features, columns in :data:`FEATURES` order.
        right: (M,) bool, whether each fix was right.

    Raises:
        ValueError: shapes disagree, or the rows hold only right or only wrong fixes.
    """
    x = np.asarray(x, np.float64)
    y = np.asarray(right, np.float64)
    if x.ndim != 2 or x.shape[1] != len(FEATURES) or y.shape != (len(x),):
        raise ValueError(f"need (M, {len(FEATURES)}) features and (M,) labels, got {x.shape} and {y.shape}")
    if y.min() == y.max():
        raise ValueError("the fixes are all right or all wrong: nothing to tell apart")
    mean = x.mean(axis=0)
    scale = x.std(axis=0)
    scale[scale < 1e-9] = 1.0
    z = np.column_stack([standardise(x, mean, scale), np.ones(len(x))])
    beta = np.zeros(z.shape[1])
    penalty = np.full(z.shape[1], l2 * len(x))
    penalty[-1] = 0.0  # the intercept is not shrunk
    for _ in range(100):
        p = 1.0 / (1.0 + np.exp(-np.clip(z @ beta, -50, 50)))
        gradient = z.T @ (p - y) + penalty * beta
        hessian = (z * (p * (1 - p))[:, None]).T @ z + np.diag(penalty)
        step = np.linalg.solve(hessian, gradient)
        beta -= step
        if np.max(np.abs(step)) < 1e-9:
            break
    return ConfidenceModel(score, beta[:-1], float(beta[-1]), mean, scale, dict(fitted_on or {}))
