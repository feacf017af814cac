"""The fix confidence: the logistic fit, its file, the shipped models, p_right in replies and in merges."""

import json
import math

import numpy as np
import pytest

from fleet import wire
from matcher_worker import FEATURES, SCORES, fit_confidence, load_confidence
from matcher_worker._confidence import model_path


def _synthetic(rng, n):
    """Features of n fixes whose rightness follows a known logistic model (in the raw features)."""
    x = np.column_stack([rng.uniform(0.2, 0.9, n), rng.uniform(-0.1, 0.8, n), rng.uniform(0, 1, n),
                         rng.uniform(0, 0.3, n), rng.exponential(0.05, n), rng.uniform(6, 9, n),
                         rng.integers(0, 2, n)])
    logit = 8.0 * x[:, 1] - 4.0 * x[:, 2] - 20.0 * x[:, 4] + 0.5 * x[:, 5] - 4.0
    return x, rng.random(n) < 1.0 / (1.0 + np.exp(-logit)), logit


def test_fit_recovers_a_known_model_and_is_calibrated():
    rng = np.random.default_rng(0)
    x, right, truth = _synthetic(rng, 20_000)
    model = fit_confidence(x, right, score="oriented", l2=1e-4)
    x_new, right_new, truth_new = _synthetic(rng, 20_000)
    p = 1.0 / (1.0 + np.exp(-model.logit(x_new)))
    assert np.corrcoef(model.logit(x_new), truth_new)[0, 1] > 0.99  # the same ordering of fixes
    for lo in np.arange(0.0, 1.0, 0.2):  # calibrated: in each band of p, that share is right
        band = (p >= lo) & (p < lo + 0.2)
        assert abs(right_new[band].mean() - p[band].mean()) < 0.03
    one = dict(zip(FEATURES, x_new[0]))
    assert model.p_right(one) == pytest.approx(p[0])
    assert model.p_right({**one, "score": math.nan}) == 0.0


def test_model_file_round_trip_and_refusals(tmp_path):
    rng = np.random.default_rng(1)
    x, right, _ = _synthetic(rng, 2000)
    model = fit_confidence(x, right, score="paper", fitted_on={"maps": ["a"]})
    path = tmp_path / "model.json"
    path.write_text(model.to_json())
    back = load_confidence(path)
    assert back.score == "paper" and back.fitted_on == {"maps": ["a"]}
    np.testing.assert_allclose(back.logit(x[:50]), model.logit(x[:50]))
    data = json.loads(path.read_text())
    for change, message in [({"version": 99}, "format version"), ({"features": ["score"]}, "features"),
                            ({"scale": [0.0] * len(FEATURES)}, "scale positive")]:
        path.write_text(json.dumps({**data, **change}))
        with pytest.raises(ValueError, match=message):
            load_confidence(path)
    path.write_text("{not json")
    with pytest.raises(ValueError, match="not valid JSON"):
        load_confidence(path)
    with pytest.raises(ValueError, match="does not exist"):
        load_confidence(tmp_path / "missing.json")
    with pytest.raises(ValueError, match="all right or all wrong"):
        fit_confidence(x, np.ones(len(x), bool), score="paper")


@pytest.mark.parametrize("score", SCORES)
def test_each_score_ships_a_model_that_loads(score):
    model = load_confidence(model_path(score))
    assert model.score == score and model.fitted_on["maps"] and model.fitted_on["held_out"]


def test_matcher_results_carry_p_right_that_tells_right_from_wrong(small_floor, device):
    """On the test floor: a window around the truth gives a right fix with a higher p_right than a
    window around a template 1.5-4 m away, which holds only wrong places."""
    from matcher_worker import Matcher
    from robot_agent import edge_query
    from sim_fleet._camera import map_camera
    from fleet.query import SearchWindow

    matcher = Matcher(small_floor, device=device)
    camera, sim = map_camera(small_floor, device=device, options="plain")
    rng = np.random.default_rng(4)
    poses = small_floor.positions[rng.choice(small_floor.template_count, 12, replace=False)]
    yaws = rng.uniform(-math.pi, math.pi, len(poses))
    frames = sim.render(np.column_stack([poses, yaws]), seed=4)
    near, far = [], []
    for (x, y), yaw, frame in zip(poses, yaws, frames):
        try:
            query = edge_query(frame, camera, small_floor.cylinder, min_edge_fraction=0.0)
        except ValueError:
            continue
        distance = np.hypot(*(small_floor.positions - (x, y)).T)
        elsewhere = small_floor.positions[rng.choice(np.flatnonzero((distance > 1.5) & (distance < 4.0)))]
        right, wrong = matcher.match([query, query], [SearchWindow(x, y, yaw, 0.4, 0.2),
                                                      SearchWindow(*elsewhere, yaw, 0.4, 0.2)])
        for result, out in ((right, near), (wrong, far)):
            if result.status == "ok":
                assert 0.0 <= result.p_right <= 1.0 and set(result.features) == set(FEATURES)
                out.append(result.p_right)
    assert len(near) >= 6 and len(far) >= 3
    assert np.median(near) > np.median(far)


def _shard_reply(x, p_right, score):
    return wire.encode_reply(wire.LocalizeReply("ok", "r", "m", 1, 1, pose=(x, 0.0, 0.0), score=score,
                                                ambiguity=0.1, p_right=p_right))


def test_shard_merge_treats_shards_fixes_as_exclusive_claims():
    from scheduler._scheduler import merge_replies

    alone = merge_replies([_shard_reply(1.0, 0.9, 0.6)])
    assert alone.p_right == pytest.approx(0.9)
    # Two confident shards at different places cannot both be right: neither stays at 0.9.
    both = merge_replies([_shard_reply(1.0, 0.9, 0.6), _shard_reply(10.0, 0.9, 0.5)])
    assert both.pose[0] == 1.0 and both.p_right == pytest.approx(0.09 / 0.19)  # 0.9 * 0.1 of 0.9 * 0.1 twice + 0.1 * 0.1
    # One place seen by two overlapping shards is one claim.
    same = merge_replies([_shard_reply(1.0, 0.9, 0.6), _shard_reply(1.1, 0.8, 0.55)])
    assert same.p_right == pytest.approx(0.9)
    # A weak rival lowers it a little.
    weak = merge_replies([_shard_reply(1.0, 0.9, 0.6), _shard_reply(10.0, 0.1, 0.4)])
    assert 0.85 < weak.p_right < 0.9
    with pytest.raises(wire.WireError, match="p_right"):
        header = wire.encode_reply(wire.LocalizeReply("ok", pose=(0, 0, 0), score=0.5, p_right=0.5))
        wire.decode_reply(header.replace(b'"p_right":0.5', b'"p_right":1.5'))  # same length: the prefix holds
