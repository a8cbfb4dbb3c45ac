"""What every method shares (app/methods/prepared.py): the range scan is read once; the methods take it from there."""

import numpy as np
import pytest

from app.acquisition.simulate import SimOptions, simulate_session
from app.methods.photon import transport_mesh
from app.methods.prepared import fill_and_flag, gap_test, normal_confidence_map, prepare
from app.methods.radiosity import radiosity_mesh
from estimation.core.normals import NormalConfig
from estimation.core.rig import RigConfig
from estimation.core.states import ESTIMATED, NOTE_LOW_NORMAL_CONFIDENCE, WINDOW_FILLED, diffuse_state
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


def test_unsure_points_are_flagged_and_take_rho_d_from_their_face(prep):
    n = len(prep.obs.pixels)
    low = prep.obs.normal_confidence < NormalConfig().low_confidence
    assert low.any() and (~low).any()
    rho_d = np.where(low[:, None], 0.9, 0.3) * np.ones(3)   # the unsure points' own estimates are off
    est = np.full(n, ESTIMATED, np.uint32)
    maps, flags = fill_and_flag(prep, rho_d, np.zeros((n, 3)), np.full(n, 0.1), est, est, np.zeros(n, np.uint32),
                                5, 0.1)
    px = prep.obs.pixels
    noted = (flags.reshape(-1)[px] & NOTE_LOW_NORMAL_CONFIDENCE) > 0
    assert np.array_equal(noted, low)
    filled = low & (diffuse_state(flags.reshape(-1)[px]) == WINDOW_FILLED)
    assert filled.any()
    np.testing.assert_allclose(maps["rho_d"].reshape(-1, 3)[px][filled], 0.3)
    np.testing.assert_allclose(maps["rho_s"].reshape(-1, 3)[px][low], 0.0)   # the lobe stays the point's own


def test_normal_confidence_map_is_zero_off_the_surface(prep):
    conf = normal_confidence_map(prep)
    assert conf.shape == prep.surface.shape and np.all(conf[~prep.surface] == 0)
    assert 0 <= conf.min() and conf.max() <= 1 and (conf > 0.9).any()
