"""Bradley-Terry teacher: answer frequencies against the link within binomial error."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.special import expit
from scipy.stats import norm

from riskrl.envs.tabular import random_mdp
from riskrl.errors import InvalidParameterError, InvalidParameterTypeError
from riskrl.preferences import BradleyTerryTeacher, Trajectory, visit_count_embedding

MODEL = random_mdp(2, 2, 3, rng=0)
EMB = visit_count_embedding(MODEL)  # dim 4


def _phi(n, diff):
    phi1 = np.zeros((n, EMB.dim))
    phi1[:, 0] = diff
    return phi1, np.zeros((n, EMB.dim))


@pytest.mark.parametrize("link, sigma", [("logistic", expit), ("probit", norm.cdf),
                                         ("linear", lambda x: np.clip((1 + x) / 2, 0, 1))])
@pytest.mark.parametrize("temperature", [0.5, 2.0])
@pytest.mark.parametrize("mistake", [0.0, 0.2])
def test_frequencies_match_the_link(link, sigma, temperature, mistake):
    w = np.array([0.8, 0.0, 0.0, 0.0])
    teacher = BradleyTerryTeacher(w, EMB, temperature=temperature, mistake_prob=mistake,
                                  link=link, rng=3)
    n = 40_000
    answers = teacher.prefer_features(*_phi(n, 0.5))  # r1 - r2 = 0.4
    p = sigma(0.4 / temperature)
    p = (1 - mistake) * p + mistake * (1 - p)
    assert answers.dtype == np.int64 and set(np.unique(answers)) <= {0, 1}
    assert abs(answers.mean() - p) < 4.5 * np.sqrt(p * (1 - p) / n)
    assert teacher.probability_features(*_phi(1, 0.5))[0] == pytest.approx(p)
    assert teacher.n_queries_ == n


@pytest.mark.parametrize("diff, expected", [(3.0, 1.0), (-3.0, 0.0)])
def test_linear_link_saturates_outside_the_unit_interval(diff, expected):
    """sigma(x) = clip((1 + x) / 2, 0, 1): a probability even for |<w, phi1 - phi2>| > 1."""
    w = np.array([1.0, 0.0, 0.0, 0.0])
    teacher = BradleyTerryTeacher(w, EMB, link="linear", mistake_prob=0.2, rng=0)
    p = 0.8 * expected + 0.2 * (1 - expected)
    assert teacher.probability_features(*_phi(1, diff))[0] == pytest.approx(p)
    answers = teacher.prefer_features(*_phi(20_000, diff))
    assert abs(answers.mean() - p) < 4.5 * np.sqrt(p * (1 - p) / 20_000)


def test_prefer_on_trajectories_and_reward():
    w = np.array([1.0, -2.0, 0.5, 0.0])
    teacher = BradleyTerryTeacher(w, EMB, rng=0)
    t1 = Trajectory(np.array([0, 0, 1, 1]), np.array([0, 0, 0]))  # cells 0, 0, 2
    t2 = Trajectory(np.array([0, 1, 1, 0]), np.array([1, 0, 0]))  # cells 1, 2, 2
    assert teacher.reward(t1) == pytest.approx(2.5)
    assert teacher.reward(t2) == pytest.approx(-1.0)
    assert teacher.preference_probability(t1, t2) == pytest.approx(expit(3.5))
    n = 4000
    freq = np.mean([teacher.prefer(t1, t2) for _ in range(n)])
    p = expit(3.5)
    assert abs(freq - p) < 4.5 * np.sqrt(p * (1 - p) / n)
    # Broadcasting: one phi2 against many phi1.
    out = teacher.prefer_features(np.ones((5, 3, 4)), np.zeros(4))
    assert out.shape == (5, 3)


def test_same_seed_same_answers():
    a = BradleyTerryTeacher(np.ones(4), EMB, rng=7).prefer_features(*_phi(100, 0.3))
    b = BradleyTerryTeacher(np.ones(4), EMB, rng=7).prefer_features(*_phi(100, 0.3))
    c = BradleyTerryTeacher(np.ones(4), EMB, rng=8).prefer_features(*_phi(100, 0.3))
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)


@pytest.mark.parametrize("kwargs, err, match", [
    ({"w_star": np.ones(5)}, InvalidParameterError, "dim"),
    ({"w_star": np.array([1.0, np.nan, 0, 0])}, InvalidParameterError, "finite"),
    ({"w_star": "abc"}, InvalidParameterTypeError, "w_star"),
    ({"temperature": 0.0}, InvalidParameterError, "temperature"),
    ({"mistake_prob": 1.5}, InvalidParameterError, "mistake_prob"),
    ({"link": "logit"}, InvalidParameterError, "Did you mean 'logistic'"),
    ({"embedding": object()}, InvalidParameterTypeError, "embedding"),
])
def test_bad_inputs(kwargs, err, match):
    args = {"w_star": np.ones(4), "embedding": EMB, **kwargs}
    with pytest.raises(err, match=match):
        BradleyTerryTeacher(**args)


def test_bad_feature_shapes():
    teacher = BradleyTerryTeacher(np.ones(4), EMB, rng=0)
    with pytest.raises(InvalidParameterError, match="phi1"):
        teacher.prefer_features(np.ones((3, 5)), np.ones((3, 4)))
    with pytest.raises(InvalidParameterError, match="'phi2'.*finite"):
        teacher.prefer_features(np.ones((3, 4)), np.array([[0.0, 1.0, np.nan, 0.0]] * 3))
    assert teacher.n_queries_ == 0  # nothing was answered


def test_w_star_is_a_copy():
    """The teacher kept the caller's array: changing it afterwards changed the answers (and
    bypassed the finiteness check)."""
    w = np.ones(EMB.dim)
    teacher = BradleyTerryTeacher(w, EMB, rng=0)
    w[:] = np.nan
    np.testing.assert_array_equal(teacher.w_star, np.ones(EMB.dim))
    with pytest.raises(ValueError, match="read-only"):
        teacher.w_star[0] = 5.0
    with pytest.raises(InvalidParameterTypeError, match=r"'w_star' .* array of floats"):
        BradleyTerryTeacher(["1"] * EMB.dim, EMB)


def test_feature_shapes_that_do_not_broadcast_name_both():
    teacher = BradleyTerryTeacher(np.ones(EMB.dim), EMB, rng=0)
    with pytest.raises(InvalidParameterError, match=r"'phi1' \(3, 4\) and 'phi2' \(2, 4\) .* broadcast"):
        teacher.prefer_features(np.zeros((3, EMB.dim)), np.zeros((2, EMB.dim)))
