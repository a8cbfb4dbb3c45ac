"""What every method shares (app/methods/prepared.py): the range scan is read once; the methods take it from there."""

import numpy as np
import pytest

from app.acquisition.simulate import SimOptions, simulate_session
from app.methods.photon import transport_mesh
from app.methods.prepared import gap_test, prepare
from app.methods.radiosity import radiosity_mesh
from estimation.core.rig import RigConfig
from estimation.core.surface import valid_range
from estimation.photon.inverse import PhotonConfig
from estimation.radiosity.solve import RadiosityConfig


@pytest.fixture(scope="module")
def prep(tmp_path_factory):
    s = simulate_session(tmp_path_factory.mktemp("prepared") / "vfold", "vfold", [29], RigConfig(n_rows=32, n_cols=32),
                         SimOptions(spp=4, bounces=1, noise="none", seed=5))
    return prepare(s)


def test_prepared_carries_the_sessions_range_scan(prep):
    assert np.array_equal(prep.range_image, prep.session.read_range(), equal_nan=True)
    assert np.array_equal(prep.surface, valid_range(prep.range_image, prep.session.rig))


def test_method_meshes_and_the_gap_test_do_not_read_the_range_again(prep, monkeypatch):
    def no_reading():
        raise AssertionError("the range scan was read from the session again")

    monkeypatch.setattr(prep.session, "read_range", no_reading)
    assert gap_test(prep).range_image is prep.range_image
    assert radiosity_mesh(prep, RadiosityConfig(depth_jump=0.1)) is not prep.mesh
    assert transport_mesh(prep, PhotonConfig()) is not prep.mesh
