"""The breadth tests of test_every_family.py on the six walker families (a second file, so that the
two files run on two workers; the walkers share one shape signature for the agents' traces)."""

import pytest

import envs
from test_every_family import (
    WALKERS,
    test_every_algorithm_traces_on_the_family,
    test_family_resets_steps_and_auto_resets,
)

FAMILIES = list(WALKERS)

__all__ = ["test_every_algorithm_traces_on_the_family", "test_family_resets_steps_and_auto_resets"]


@pytest.fixture(scope="module", params=FAMILIES)
def family(request):
    return envs.make(request.param)
