# SPDX-License-Identifier: Apache-2.0
import os
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

os.environ.setdefault("MPLBACKEND", "Agg")


@pytest.fixture
def rng(request: pytest.FixtureRequest) -> np.random.Generator:
    """A seeded generator; the seed is printed in the report of a failing test."""
    seed = int(os.environ.get("KSE_TEST_SEED", "12345"))
    print(f"[seed {seed}]")
    return np.random.default_rng(seed)


# make test runs the Python tests twice: in ctest (threads as the machine sets them) and at one
# BLAS/OpenMP thread (Makefile, PYTEST_ONCE). These modules run only the first time. Each is a
# few minutes of end-to-end runs whose assertions compare runs made at one setting with each
# other (resumed against uninterrupted, the README's commands against their outputs), never
# against numbers stored from another machine, and whose front-end products are exact
# (kse.frontend.exact); test_determinism.py checks the thread-independence itself at both.
ONCE_PER_MAKE_TEST = ("test_experiment.py", "test_readme.py")


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    for item in items:
        if item.path.name in ONCE_PER_MAKE_TEST:
            item.add_marker(pytest.mark.once_per_make_test)


@pytest.fixture(scope="session")
def cluster() -> Iterator[Any]:
    """A local Ray cluster of 2 CPUs whose workers import this kse (its folders put on their
    PYTHONPATH as absolute paths), shared by every module that asks for it; one this process
    already runs is used as it is."""
    import ray

    import kse

    here = [str(Path(kse.__file__).parents[1]), str(Path(kse._core.__file__).parents[1])]
    old = os.environ.get("PYTHONPATH")
    os.environ["PYTHONPATH"] = os.pathsep.join(dict.fromkeys([*here, *(old or "").split(":")]))
    owned = not ray.is_initialized()
    if owned:
        ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    yield ray
    if owned:
        ray.shutdown()
    if old is None:
        del os.environ["PYTHONPATH"]
    else:
        os.environ["PYTHONPATH"] = old
