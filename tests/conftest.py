import os

import pytest

os.environ.setdefault("POCL_DEVICES", "pthread basic")


def pytest_configure(config):
    config.addinivalue_line("markers", "slow: larger scenes (deselect with -m 'not slow')")
    config.addinivalue_line("markers", "oclgrind: kernels run under the Oclgrind simulator")


@pytest.fixture(scope="session")
def device():
    import bvhcl
    return bvhcl.get_device()
