"""The closed-loop choice of each seed's controller (tcblran_studies.control_choice): its
candidates against NumPy, its refusals; the study with it on a tiny run is in test_control_study."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from experiments import control as command
from tcblran_jax.config import ConfigError
from tcblran_studies.control_choice import Choice, blends, check_disjoint, distinct


def _trees(rng, seeds=3):
    make = lambda: {"A": rng.normal(size=(seeds, 4, 4)).astype(np.float32),  # noqa: E731
                    "net": {"w": rng.normal(size=(seeds, 5)).astype(np.float32)}}
    return make(), make()


def test_blends_are_the_endpoints_exactly_and_the_weighted_sum_between():
    initial, trained = _trees(np.random.default_rng(0))
    out = blends(initial, trained, [2, 0], (0.0, 0.25, 1.0))
    for key in ("A", "net"):
        a0, a1, got = (np.asarray(t[key]["w"] if key == "net" else t[key]) for t in (initial, trained, out))
        assert got.shape == (6, *a0.shape[1:]) and got.dtype == np.float32
        for i, s in enumerate([2, 0]):  # member-major: member i, weight k at i * 3 + k
            np.testing.assert_array_equal(got[3 * i], a0[s])
            np.testing.assert_array_equal(got[3 * i + 2], a1[s])
            np.testing.assert_allclose(got[3 * i + 1], 0.75 * a0[s].astype(np.float64) + 0.25 * a1[s], rtol=1e-6)


def test_a_member_that_kept_its_initial_parameters_gets_one_closed_loop():
    initial, trained = _trees(np.random.default_rng(1))
    trained["A"][1] = initial["A"][1]
    trained["net"]["w"][1] = initial["net"]["w"][1]  # seed 1 did not move
    assert distinct(initial, trained, [0, 1, 2], 3) == [0, 1, 2, 3, 6, 7, 8]
    trained["net"]["w"][2] = initial["net"]["w"][2]  # seed 2 moved in one leaf only: still all of it
    assert distinct(initial, trained, [1, 2], 2) == [0, 2, 3]


@pytest.mark.parametrize("blend, ics, needle", [((), 10, "choose_blend=\\[\\]"), ((0.0, 0.0), 10, "distinct"),
                                                ((0.0, 1.5), 10, "in \\[0, 1\\]"), ((1.0,), 0, "choose_ics=0")])
def test_bad_choices_are_refused_in_one_line(blend, ics, needle):
    with pytest.raises(ConfigError, match=needle):
        command.setting(command.ControlSettings(choose=True, choose_blend=list(blend), choose_ics=ics), 1.0)


def test_the_choice_refuses_states_it_lacks_or_that_the_study_scores():
    check_disjoint(Choice(ics=10), 30, 20, scores_validation=True)  # states 20-29 choose, 0-19 are scored
    check_disjoint(Choice(ics=10), 30, None, scores_validation=False)  # a test study scores other states
    with pytest.raises(ConfigError, match="exceeds the run's 30 validation"):
        check_disjoint(Choice(ics=31), 30, None, scores_validation=False)
    with pytest.raises(ConfigError, match="control.num_ics <= 20"):
        check_disjoint(Choice(ics=10), 30, 21, scores_validation=True)
    with pytest.raises(ConfigError, match="control.num_ics <= 25"):
        check_disjoint(Choice(ics=5), 30, None, scores_validation=True)


def test_a_blown_up_candidate_is_recorded_as_none_and_never_chosen(monkeypatch):
    from tcblran_studies import control_choice

    @dataclasses.dataclass(frozen=True)
    class Model:  # the fields `choose` reads and replaces of a LearnedModel
        params: dict
        diverged: tuple = ()

    initial, trained = _trees(np.random.default_rng(2), seeds=2)
    monkeypatch.setattr(control_choice.control_lib, "learned_predictor", lambda model, basis: model)
    monkeypatch.setattr(control_choice, "validation_errors", lambda *a: np.array([0.5, np.inf, 0.7, 0.9, 0.2, 0.2]))
    plant = type("P", (), {"state_basis": None})()
    chosen, record = control_choice.choose(Choice((0.0, 0.5, 1.0)), None, None, Model(trained), initial, [0, 1],
                                           (plant, np.zeros((4, 2)), None))
    assert record["validation_relative_to_none"] == [[0.5, None, 0.7], [0.9, 0.2, 0.2]]
    assert record["chosen_blend"] == [0.0, 0.5]  # the lowest; of equal errors the earlier weight
    np.testing.assert_array_equal(chosen.params["A"][0], initial["A"][0])
    np.testing.assert_allclose(chosen.params["A"][1], 0.5 * initial["A"][1] + 0.5 * trained["A"][1], rtol=1e-6)
