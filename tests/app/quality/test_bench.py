"""`refscan bench --estimate`: error against run time for every method, at several photon counts."""

import pytest

from app.cli.main import parse_photon_settings
from app.quality.bench import bench_estimate, format_estimate
from estimation.core.rig import RigConfig


def test_estimate_bench_reports_each_method_photon_counts_and_table_three():
    result = bench_estimate(RigConfig(), scene="duck", size=40, n_lamps=6, repeat=1, spp=4,
                            photons=(5_000, (20_000, 8)))
    assert set(result["methods"]) == {"local", "radiosity", "photon"}
    assert list(result["photon_counts"]) == ["5000", "20000:8"]
    assert all(r["photon_s"] > 0 and r["image_mean"] > 0 for r in result["photon_counts"].values())
    assert set(result["table3_photon_rendered"]) == {"local", "radiosity", "photon"}
    text = format_estimate(result)
    assert "photon at 20,000 photons/lamp, 8 lamp-angle bins" in text and "Table 3 as the paper" in text


def test_photon_settings_take_optional_lamp_angle_bins():
    assert parse_photon_settings("400000, 1600000:32") == ((400_000, None), (1_600_000, 32))
    for bad in ("4e5", ":32", "1000:0", "1000:x"):
        with pytest.raises(ValueError, match="--photons"):
            parse_photon_settings(bad)
