"""Decoder checkpoints: read without pickle (a crafted file runs nothing), round trips, resume, version-1 files,
and training lengths that would write no model."""

import numpy as np
import pytest
import torch

from brainslam_ti.cli import main as cli
from brainslam_ti.decoders.cnn.checkpoint import CHECKPOINT_FORMAT, DecoderError, build_model, load_checkpoint, plain, save_checkpoint
from brainslam_ti.decoders.cnn.infer import decode
from brainslam_ti.decoders.cnn.train import fit, train_decoder
from test_decoder import FAST, ONE, TINY, tiny_run


@pytest.fixture(scope="module")
def two_epochs(tmp_path_factory):
    """A session file, its features and a tiny model trained on it for 2 epochs of 10 steps."""
    return tiny_run(tmp_path_factory.mktemp("ckpt"), epochs=2, seed=3)


class MarkerPayload:
    """Unpickling this creates the file `marker` (pickle calls open(marker, 'w')): what a crafted model.pt
    would do with os.system instead."""

    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return (open, (self.marker, "w"))


def _crafted_model(tmp_path, two_epochs):
    """A real checkpoint with a MarkerPayload added, saved with plain torch.save; and the marker path."""
    marker = tmp_path / "payload-ran"
    ckpt = load_checkpoint(two_epochs[1])
    ckpt["note"] = MarkerPayload(marker)
    torch.save(ckpt, tmp_path / "model.pt")
    return tmp_path / "model.pt", marker


def test_the_payload_is_live_under_pickle(tmp_path, two_epochs):
    """The control for the refusals below: loading the crafted file with pickle does create the marker."""
    model, marker = _crafted_model(tmp_path, two_epochs)
    torch.load(model, weights_only=False)
    assert marker.exists()


def test_a_checkpoint_that_needs_pickle_is_refused_and_runs_nothing(tmp_path, two_epochs, capsys):
    session, _, feats, _ = two_epochs
    model, marker = _crafted_model(tmp_path, two_epochs)
    with pytest.raises(DecoderError, match="only pickle can load.*Retrain the model with `brainslam-ti train`.*io.open"):
        load_checkpoint(model)
    with pytest.raises(DecoderError, match="only pickle can load"):
        decode(session, model, progress=False)
    with pytest.raises(DecoderError, match="only pickle can load"):  # resuming training into it
        fit(feats, model, TINY, FAST, epochs=3, progress=False, threads=ONE)
    assert cli(["decode", str(session), "--model", str(model), "--out", str(tmp_path / "d.csv"), "--quiet"]) == 3  # bad data
    assert "only pickle can load" in capsys.readouterr().err
    assert cli(["map", str(session), "--model", str(model), "--out", str(tmp_path / "map"), "--quiet"]) == 3
    assert "only pickle can load" in capsys.readouterr().err
    assert not marker.exists()
    assert not (tmp_path / "d.csv").exists() and not (tmp_path / "map").exists()


def test_save_then_load_gives_identical_weights_and_statistics(two_epochs):
    _, model, feats, ckpt = two_epochs
    assert torch.serialization.get_unsafe_globals_in_checkpoint(model) == []  # nothing but tensors and plain data
    loaded = load_checkpoint(model)
    assert loaded["format"] == CHECKPOINT_FORMAT and loaded["step"] == 20 and len(loaded["history"]) == 2
    for key in ("best_state", "state"):
        assert list(loaded[key]) == list(ckpt[key])
        for name, value in ckpt[key].items():
            torch.testing.assert_close(loaded[key][name], value, rtol=0, atol=0)
    for key, value in (("median", feats.median), ("mad", feats.mad)):
        assert isinstance(loaded[key], torch.Tensor) and loaded[key].dtype == torch.float32
        np.testing.assert_array_equal(loaded[key].numpy(), value)
    for key in ("fingerprint", "model_config", "train_config", "target_scale", "history", "numpy_rng", "best_val"):
        assert loaded[key] == ckpt[key], key
    torch.testing.assert_close(loaded["torch_rng"], ckpt["torch_rng"], rtol=0, atol=0)
    best = min(h["val_total"] for h in loaded["history"])
    assert loaded["best_val"] == best and loaded["history"][loaded["best_epoch"] - 1]["val_total"] == best
    x = torch.from_numpy(feats.windows(feats.test_idx[:4]))
    for name, value in build_model(ckpt).predict(x).items():
        torch.testing.assert_close(build_model(loaded).predict(x)[name], value, rtol=0, atol=0)


def test_two_epochs_resumed_to_three_equal_three_in_one_go(two_epochs, tmp_path):
    _, model, feats, _ = two_epochs
    whole = fit(feats, tmp_path / "whole.pt", TINY, FAST, epochs=3, seed=3, progress=False, threads=ONE)
    resumed_path = tmp_path / "resumed.pt"
    resumed_path.write_bytes(model.read_bytes())
    resumed = fit(feats, resumed_path, TINY, FAST, epochs=3, seed=3, progress=False, threads=ONE)
    assert resumed["step"] == whole["step"] == 30
    assert [h["val_total"] for h in resumed["history"]] == [h["val_total"] for h in whole["history"]]
    for name, value in whole["state"].items():
        torch.testing.assert_close(load_checkpoint(resumed_path)["state"][name], value, rtol=0, atol=0)


def test_a_version_1_checkpoint_is_converted_without_pickle(two_epochs, tmp_path):
    """Version 1 stored the statistics as numpy arrays; they are read through stand-ins, not numpy's code."""
    session, model, feats, _ = two_epochs
    old = load_checkpoint(model)
    old.update(version=1, median=feats.median.copy(), mad=feats.mad.copy())
    torch.save(old, tmp_path / "v1.pt")
    assert "numpy.ndarray" in torch.serialization.get_unsafe_globals_in_checkpoint(tmp_path / "v1.pt")
    converted = load_checkpoint(tmp_path / "v1.pt")
    assert converted["version"] == 2 and isinstance(converted["median"], torch.Tensor)
    np.testing.assert_array_equal(converted["median"].numpy(), feats.median)
    np.testing.assert_array_equal(converted["mad"].numpy(), feats.mad)
    np.testing.assert_array_equal(decode(session, tmp_path / "v1.pt", progress=False).x, decode(session, model, progress=False).x)
    old["median"] = np.array([1.0, "text"], dtype=object)  # an array pickle would fill with objects
    torch.save(old, tmp_path / "objects.pt")
    with pytest.raises(DecoderError, match="only pickle can load.*not a plain numeric type"):
        load_checkpoint(tmp_path / "objects.pt")


def test_save_stores_plain_data_and_refuses_anything_else(tmp_path):
    ckpt = {"format": CHECKPOINT_FORMAT, "version": 2, "median": np.ones((2, 3), np.float32), "n": np.int64(4), "f": np.float32(0.5)}
    save_checkpoint(tmp_path / "m.pt", ckpt)
    back = load_checkpoint(tmp_path / "m.pt")
    assert isinstance(back["median"], torch.Tensor) and back["n"] == 4 and type(back["n"]) is int and back["f"] == 0.5
    with pytest.raises(TypeError, match=r"checkpoint\['history'\]\[0\]: PosixPath cannot be stored"):
        plain({"history": [tmp_path]})
    with pytest.raises(TypeError, match="object array"):
        plain({"x": np.array([None])})


@pytest.mark.parametrize("flags, message", [(["--minutes", "0"], "more than 0 minutes, got 0"),
                                            (["--minutes", "-1"], "more than 0 minutes, got -1"),
                                            (["--epochs", "0"], "epochs must be at least 1, got 0")])
def test_train_refuses_a_length_that_writes_no_model(two_epochs, tmp_path, capsys, flags, message):
    session = two_epochs[0]
    out = tmp_path / "m.pt"
    assert cli(["train", str(session), "--out", str(out), "--quiet", *flags]) == 2
    printed = capsys.readouterr()
    assert message in printed.err and "model written" not in printed.out
    assert not out.exists()


def test_fit_and_train_decoder_refuse_lengths_that_allow_no_step(two_epochs, tmp_path):
    session, _, feats, _ = two_epochs
    for kwargs in ({"epochs": 0}, {"steps": 0}, {"epochs": 1, "minutes": 0.0}, {"epochs": 1, "minutes": float("nan")}):
        with pytest.raises(ValueError, match="no model would be written"):
            fit(feats, tmp_path / "m.pt", TINY, FAST, progress=False, threads=ONE, **kwargs)
    with pytest.raises(ValueError, match="steps must be at least 1"):
        train_decoder(session, tmp_path / "m.pt", steps=-3, progress=False)
    assert not (tmp_path / "m.pt").exists()
