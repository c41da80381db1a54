"""The breadth tests of test_every_family.py on the other half of the families (a second file, so
the two halves run on two workers)."""

import pytest

import envs
from test_every_family import test_every_algorithm_traces_on_the_family, test_family_resets_steps_and_auto_resets

FAMILIES = envs.names()[1::2]

__all__ = ["test_every_algorithm_traces_on_the_family", "test_family_resets_steps_and_auto_resets"]


@pytest.fixture(scope="module", params=FAMILIES)
def family(request):
    return envs.make(request.param)
