import pytest


@pytest.fixture(scope="session")
def world():
    from vbm.sim.world.bullet import SimWorld

    w = SimWorld()
    yield w
    w.close()
