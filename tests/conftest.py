import pytest


@pytest.fixture(scope="session")
def world():
    from sim.world import SimWorld

    w = SimWorld()
    yield w
    w.close()
