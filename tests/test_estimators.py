"""The one decoder interface: fit / predict / save / load for every registered decoder, each against the
library's own path to the same decodes, and a round trip through a file."""

import numpy as np
import pytest

from brainslam_ti.decoders.decodes import Decodes
from brainslam_ti.decoders.estimators import REGISTRY, CnnDecoder, OracleDecoder, RidgeDecoder, SpikeDecoder, make_decoder
from brainslam_ti.decoders.oracle import OracleConfig, oracle_stream
from brainslam_ti.decoders.perturb import parse_noise
from brainslam_ti.decoders.spikes.bayes import BayesConfig, decoder_table
from brainslam_ti.decoders.table import ridge_decoder
from brainslam_ti.features.compute import compute_features
from synth.generate import GeneratorConfig, generate_session

FIELDS = ("t", "x", "y", "speed", "direction", "ref_x", "ref_y", "ref_speed", "ref_direction")


@pytest.fixture(scope="module")
def session():
    """Four minutes on the figure-8, hippocampal tetrodes (place cells) for the spike decoder."""
    return generate_session(GeneratorConfig(minutes=4.0, seed=7, fs=1000.0, tetrodes={"hpc": 6, "pfc": 1, "pc": 1}),
                            progress=False)


def assert_same(a: Decodes, b: Decodes):
    for name in FIELDS:
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)


def test_the_registry_names_every_decoder_and_refuses_others():
    assert set(REGISTRY) == {"cnn", "bayes", "ridge", "oracle"}
    assert isinstance(make_decoder("oracle"), OracleDecoder)
    with pytest.raises(ValueError, match="bayes, cnn, oracle, ridge"):
        make_decoder("kalman")


def test_oracle_predicts_the_oracle_stream_and_survives_a_round_trip(session, tmp_path):
    cfg = OracleConfig(noise=parse_noise("cnn-like"), seed=3)
    oracle = OracleDecoder(cfg).fit(session)
    test = oracle.predict(session, "test")
    assert_same(test, oracle_stream(session, cfg, start_s=0.8 * session.duration_s))
    assert oracle.predict(session, "all").t[0] < test.t[0]
    assert_same(OracleDecoder.load(oracle.save(tmp_path / "oracle.json")).predict(session), test)


def test_ridge_predicts_the_decoder_tables_baseline_and_survives_a_round_trip(session, tmp_path):
    features = compute_features(session, cache=False, progress=False)
    with pytest.raises(ValueError, match="not fitted"):
        RidgeDecoder().predict(session)
    ridge = RidgeDecoder().fit(session)
    decodes = ridge.predict(session, "test")
    assert_same(decodes, ridge_decoder(features, features.test_idx))
    assert_same(RidgeDecoder.load(ridge.save(tmp_path / "ridge.npz")).predict(session), decodes)


def test_spike_decoder_predicts_the_tables_decodes_and_survives_a_round_trip(session, tmp_path):
    cfg = BayesConfig()
    spikes = SpikeDecoder(cfg).fit(session)
    decodes = spikes.predict(session, "all")
    assert_same(decodes, decoder_table(session, cfg, "all", controls=False)[0])
    loaded = SpikeDecoder.load(spikes.save(tmp_path / "spikes.npz"))
    assert loaded.config == cfg
    assert_same(loaded.predict(session, "all"), decodes)
    # a mostly correct decoder: the median error is a fraction of the 7.7 m track
    err = np.hypot(decodes.x - decodes.ref_x, decodes.y - decodes.ref_y)
    assert np.nanmedian(err) < 0.3


def test_cnn_decoder_loads_a_checkpoint_and_saves_a_copy(tmp_path):
    with pytest.raises(FileNotFoundError, match="does not exist"):
        CnnDecoder.load(tmp_path / "missing.pt")
    (tmp_path / "m.pt").write_bytes(b"checkpoint bytes")
    cnn = CnnDecoder.load(tmp_path / "m.pt")
    assert cnn.save(tmp_path / "copy.pt").read_bytes() == b"checkpoint bytes"
    assert cnn.save(tmp_path / "m.pt") == tmp_path / "m.pt"
