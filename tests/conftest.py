"""Shared fixtures. Headless rendering uses EGL unless the environment says otherwise (set before mujoco loads)."""

import os

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", os.environ["MUJOCO_GL"])

import pytest  # noqa: E402

from mjbalance.core.models import load_model  # noqa: E402


@pytest.fixture(scope="session")
def model_cache():
    cache = {}

    def get(name: str, foot: str = "contact"):
        if (name, foot) not in cache:
            cache[name, foot] = load_model(name, foot=foot)
        return cache[name, foot]

    return get


@pytest.fixture(scope="module", autouse=True)
def _free_caches_after_each_file():
    """Each test file leaves the simulator's batches and the NLP solvers it built behind it: a worker process that
    runs many files would otherwise hold them all (gigabytes) and then fail to start a subprocess (Ray)."""
    yield
    import gc

    from mjbalance.analysis.bounds import nlp
    from mjbalance.core import sim

    sim._BATCHES.clear()
    nlp._SOLVERS.clear()
    gc.collect()
