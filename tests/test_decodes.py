import numpy as np
import pytest

from brainslam_ti.decoders.decodes import Decodes, prefix_medians


def test_csv_round_trip(tmp_path):
    t = np.arange(1, 101) * 0.032
    d = Decodes(t, np.sin(t), np.cos(t), np.abs(np.sin(t)), np.mod(t, 2 * np.pi), ref_x=np.sin(t), ref_y=np.cos(t))
    back = Decodes.from_csv(d.to_csv(tmp_path / "d.csv"))
    for k in ("t", "x", "y", "speed", "direction", "ref_x", "ref_y"):
        np.testing.assert_allclose(getattr(back, k), getattr(d, k), atol=1e-6)
    assert back.ref_speed is None and back.has_reference


def test_bad_streams_rejected(tmp_path):
    t = np.arange(5.0)
    with pytest.raises(ValueError, match="Decodes.x has shape"):
        Decodes(t, np.zeros(4), np.zeros(5), np.zeros(5), np.zeros(5))
    with pytest.raises(ValueError, match="NaN"):
        Decodes(t, np.full(5, np.nan), np.zeros(5), np.zeros(5), np.zeros(5))
    with pytest.raises(ValueError, match="increasing"):
        Decodes(t[::-1], np.zeros(5), np.zeros(5), np.zeros(5), np.zeros(5))
    (tmp_path / "bad.csv").write_text("t,x,y\n1,2,3\n")
    with pytest.raises(ValueError, match="lacks column"):
        Decodes.from_csv(tmp_path / "bad.csv")


def test_atomic_files_get_normal_permissions(tmp_path):
    import os
    import stat

    from brainslam_ti.runtime.atomic import atomic_path, default_mode

    with atomic_path(tmp_path / "f.txt") as tmp:
        tmp.write_text("x")
    assert stat.S_IMODE(os.stat(tmp_path / "f.txt").st_mode) == default_mode()
    with open(tmp_path / "plain.txt", "w") as f:
        f.write("y")
    assert default_mode() == stat.S_IMODE(os.stat(tmp_path / "plain.txt").st_mode)


def test_prefix_medians_and_the_causal_relative_sd_equal_a_brute_force_reference():
    rng = np.random.default_rng(0)
    values = np.r_[rng.lognormal(0, 1, 301), [2.0] * 20]  # ties too
    np.testing.assert_allclose(prefix_medians(values), [np.median(values[: i + 1]) for i in range(len(values))], rtol=0, atol=1e-12)
    sd = rng.uniform(0.01, 0.3, (50, 2))
    d = Decodes(t=np.arange(50.0), x=np.zeros(50), y=np.zeros(50), speed=np.zeros(50), direction=np.zeros(50),
                x_sd=sd[:, 0], y_sd=sd[:, 1])
    want = np.array([sd[i] / np.median(sd[: i + 1]) for i in range(50)])
    np.testing.assert_allclose(d.relative_sd(causal=True), want, rtol=1e-12)
    np.testing.assert_allclose(d.relative_sd(), sd / np.median(sd), rtol=1e-12)

