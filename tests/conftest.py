import pytest


@pytest.fixture(scope="session")
def world():
    from vbm.sim.world import SimWorld

    w = SimWorld()
    yield w
    w.close()
