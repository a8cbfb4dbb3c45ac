"""`refscan bench --estimate`: error against run time for every method, at several photon counts."""

from app.bench import bench_estimate, format_estimate
from estimation.rig import RigConfig


def test_estimate_bench_reports_each_method_photon_counts_and_table_three():
    result = bench_estimate(RigConfig(), scene="duck", size=40, n_lamps=6, repeat=1, spp=4, photons=(5_000, 20_000))
    assert set(result["methods"]) == {"local", "radiosity", "photon"}
    assert list(result["photon_counts"]) == ["5000", "20000"]
    assert all(r["photon_s"] > 0 and r["image_mean"] > 0 for r in result["photon_counts"].values())
    assert set(result["table3_photon_rendered"]) == {"local", "radiosity", "photon"}
    text = format_estimate(result)
    assert "photon at 20,000 photons/lamp" in text and "Table 3 as the paper" in text
