"""Ambiguity rejection (issue 5): an observation with two landmarks inside the gate that are not
clearly separated in d² is ignored rather than given to the nearer one."""
from __future__ import annotations

import numpy as np

from stsoslam_offline.config import FilterConfig
from stsoslam_offline.filters.association import IGNORE, NEW, greedy_assign, greedy_assign_candidates

from .assoc_cases import random_candidate_tables

INF = np.inf


def test_two_candidates_close_in_d2_are_ignored_only_with_a_margin():
    d2 = np.array([[[1.0, 1.5, 30.0],     # obs 0: runner-up 0.5 behind, both in the gate
                    [INF, 3.0, 0.5],      # obs 1: runner-up 2.5 behind
                    [1.2, INF, 4.5]]])    # obs 2: runner-up outside the gate: never ambiguous
    np.testing.assert_array_equal(greedy_assign(d2, 4.0, 25.0), [[0, 2, IGNORE]])
    # obs 0 is dropped; obs 2 then takes landmark 0 (mutual exclusion no longer blocks it)
    np.testing.assert_array_equal(greedy_assign(d2, 4.0, 25.0, ambiguity_margin=2.0),
                                  [[IGNORE, 2, 0]])
    # a margin above 2.5 also drops obs 1; obs 2 keeps landmark 0
    np.testing.assert_array_equal(greedy_assign(d2, 4.0, 25.0, ambiguity_margin=3.5),
                                  [[IGNORE, IGNORE, 0]])


def test_ambiguity_never_turns_an_observation_into_a_new_landmark():
    d2 = np.array([[[2.0, 2.1]]])
    a = greedy_assign(d2, 4.0, 25.0, ambiguity_margin=1.0)
    assert a[0, 0] == IGNORE and a[0, 0] != NEW


def test_candidate_lists_agree_with_the_dense_table_under_a_margin():
    rng = np.random.default_rng(5)
    for _ in range(150):
        P, M, L = 3, int(rng.integers(1, 6)), int(rng.integers(2, 8))
        slots, d2c, dense = random_candidate_tables(rng, P, M, L, L, [0.5, 1.0, 1.4, 2.0, 3.9, 10.0, 30.0])
        for margin in (0.0, 1.0, 2.5):
            ref = greedy_assign(dense, 4.0, 25.0, ambiguity_margin=margin)
            got = greedy_assign_candidates(slots, d2c, 4.0, 25.0, min(M, L), ambiguity_margin=margin)
            np.testing.assert_array_equal(got, ref)


def test_config_default_and_validation():
    assert FilterConfig().association_ambiguity_d2 >= 0.0
    import pytest
    from stsoslam_offline.errors import ConfigError
    with pytest.raises(ConfigError):
        FilterConfig(association_ambiguity_d2=-1.0)
