"""Suite-wide settings.

Controllers and servers started by the tests do not record sessions into ./data (the
recorder has its own tests, which turn it on explicitly): CRAM_RECORD is inherited by the
subprocesses a test starts itself (`spawn_cram`...), and `cram_teleop.testing.CramServer`,
which passes no CRAM_* variable on, turns recording off with `--no-record` unless asked.
"""

import os

import pytest

os.environ.setdefault("CRAM_RECORD", "false")


def pytest_collection_finish(session) -> None:
    """Keep what the collection built (the imported libraries, every test item, hypothesis'
    strategies: some 300 000 objects) out of the garbage collector's full collections.

    A full collection visits every tracked object and holds all Python threads meanwhile: in
    this process it took 0.3 to 0.7 s under the suite's load, long enough for a test's Zenoh
    callbacks to fall half a second behind a live controller (the client then reports
    CONTROLLER_LOST). Frozen, they are no longer visited (`cram_teleop.app.harness.
    freeze_startup_heap` does the same in the product's processes).
    """
    from cram_teleop.app.harness import freeze_startup_heap

    freeze_startup_heap()


@pytest.fixture(scope="module", autouse=True)
def _freeze_heap_per_module():
    """The same at the start of every module, before its fixtures: what earlier modules left
    alive (imports done lazily, caches) is frozen too, so a collection inside a module visits
    only that module's own objects. (Freezing affects the cycle collector only; an object
    whose references drop is still freed at once.)"""
    from cram_teleop.app.harness import freeze_startup_heap

    freeze_startup_heap()
