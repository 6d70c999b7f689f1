"""CNN decoder: shapes, all-electrode gradient, training on a generated session, checkpoints, mismatches, table,
the time-shifted-label control."""

import dataclasses
import json

import numpy as np
import pytest
import spans
import torch

from brainslam_ti.cli import main as cli
from brainslam_ti.decoders.decodes import Decodes
from brainslam_ti.decoders.control import control_decodes, label_shift_windows, shift_training_labels, train_shifted_control
from brainslam_ti.decoders.shift import MIN_SHIFT_S
from brainslam_ti.decoders.cnn.infer import as_decodes, decode, predict
from brainslam_ti.pipelines.decode import decode_and_score, track_filtered
from brainslam_ti.decoders.table import band_power_summary, decoder_table, errors, format_table, knn_decodes, ridge_decoder
from brainslam_ti.decoders.cnn.model import Decoder, ModelConfig, TargetScale
from brainslam_ti.decoders.cnn.checkpoint import DecoderError, build_model, load_checkpoint
from brainslam_ti.decoders.cnn.train import TrainConfig, TrainingData, augment, cosine_lr, evaluate_loss, fit, split_validation, train_decoder
from brainslam_ti.features.compute import FeatureConfig, Features, Labels, build_features, compute_features
from brainslam_ti.recording.maze import Maze
from brainslam_ti.recording.maze_fit import MazeFitError
from brainslam_ti.recording.session import Session, Tracking

SCALE = TargetScale(pos_mean=(0.65, 0.85), pos_scale=0.4, speed_mean=0.1, speed_scale=0.1)
TINY = ModelConfig(name="tiny", conv_filters=4, conv_layers=10, mix_filters=8, mix_layers=3, head_units=16)
SMALL_MINDMAP = FeatureConfig.mindmap(average_samples=25, hop_samples=25, window_frames=8)
FAST = TrainConfig(steps_per_epoch=10, val_max_windows=64)
ONE = 1  # torch threads in these tests: fastest for small models, and immune to OpenMP spinning on a loaded machine


@pytest.mark.parametrize("preset", ["cpu", "paper"])
def test_output_shapes_and_physical_predictions(preset):
    torch.manual_seed(0)
    model = Decoder(ModelConfig.preset(preset), (64, 18, 16), SCALE)
    x = torch.randn(3, 64, 18, 16)
    pos, speed, vec = model(x)
    assert pos.shape == (3, 2) and speed.shape == (3,) and vec.shape == (3, 2)
    out = model.predict(x)
    assert set(out) == {"x", "y", "speed", "direction", "x_sd", "y_sd"}
    logvar = model.outputs(x)["logvar"].detach()
    np.testing.assert_allclose(out["y_sd"], np.exp(0.5 * logvar[:, 1].numpy()) * 0.4, rtol=1e-5)
    assert all(v.shape == (3,) for v in out.values())
    assert torch.all(out["speed"] >= 0)
    assert torch.all((out["direction"] >= 0) & (out["direction"] < 2 * np.pi))
    np.testing.assert_allclose(out["x"], pos[:, 0].detach() * 0.4 + 0.65, rtol=1e-5)


@pytest.mark.parametrize("preset", ["cpu", "paper"])
def test_gradient_reaches_every_electrode_from_every_head(preset):
    torch.manual_seed(1)
    model = Decoder(ModelConfig.preset(preset), (64, 18, 16), SCALE)
    for head in range(3):
        x = torch.randn(1, 64, 18, 16, requires_grad=True)
        model(x)[head].sum().backward()
        per_electrode = x.grad.abs().sum(dim=(0, 1, 2))
        assert torch.all(per_electrode > 0), f"head {head}: electrodes {torch.flatnonzero(per_electrode == 0).tolist()} never reach it"


@pytest.mark.parametrize("electrodes", [1, 3, 5, 16])
def test_every_electrode_reaches_the_output_for_any_electrode_count(electrodes):
    torch.manual_seed(2)
    model = Decoder(TINY, (8, 14, electrodes), SCALE)
    x = torch.randn(2, 8, 14, electrodes, requires_grad=True)
    model(x)[0].sum().backward()
    assert torch.all(x.grad.abs().sum(dim=(0, 1, 2)) > 0)


# ---- sessions built in the test ---------------------------------------------------------------------
FS = 500.0


def _session(seed=0, fs=FS, channels=3, names=None, seconds=60.0):
    """A rat running up and down the stem; channel 0 carries a 60 Hz tone whose amplitude follows y."""
    rng = np.random.default_rng(seed)
    n = int(seconds * fs)
    t = np.arange(n) / fs
    y = 0.85 + 0.75 * np.sin(2 * np.pi * t / 10.0)
    lfp = rng.standard_normal((n, channels))
    lfp[:, 0] += (1.0 + 3.0 * y) * np.sin(2 * np.pi * 60.0 * t)
    ft = np.arange(0.0, seconds, 0.04)
    xy = np.column_stack([np.full_like(ft, 0.65), 0.85 + 0.75 * np.sin(2 * np.pi * ft / 10.0)])
    return Session(lfp=lfp.astype(np.float32), fs=fs, channel_names=names or [], tracking=Tracking(ft, xy), maze=Maze.default())


def tiny_run(tmp, epochs: int, seed: int = 0):
    """A session file in tmp, its features and a tiny model trained on it for `epochs` short epochs:
    (session path, checkpoint path, features, checkpoint)."""
    path = tmp / "a.h5"
    _session().save(path)
    feats = compute_features(path, SMALL_MINDMAP, progress=False)
    ckpt = fit(feats, tmp / "m.pt", TINY, FAST, epochs=epochs, seed=seed, progress=False, threads=ONE)
    return path, tmp / "m.pt", feats, ckpt


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """A session file and a tiny model trained on it for 3 short epochs."""
    return tiny_run(tmp_path_factory.mktemp("dec"), epochs=3)


def test_resumed_training_equals_an_uninterrupted_run(trained, tmp_path):
    _, _, feats, _ = trained
    whole = fit(feats, tmp_path / "whole.pt", TINY, FAST, epochs=2, seed=5, progress=False, threads=ONE)
    fit(feats, tmp_path / "parts.pt", TINY, FAST, epochs=1, seed=5, progress=False, threads=ONE)
    parts = fit(feats, tmp_path / "parts.pt", TINY, FAST, epochs=2, seed=5, progress=False, threads=ONE)
    assert parts["step"] == whole["step"] == 20
    for k, v in whole["state"].items():
        torch.testing.assert_close(parts["state"][k], v, rtol=0, atol=0)
    assert [h["val_total"] for h in parts["history"]] == [h["val_total"] for h in whole["history"]]
    other = fit(feats, tmp_path / "other.pt", TINY, FAST, epochs=2, seed=6, progress=False, threads=ONE)
    assert not torch.equal(other["state"]["position.2.weight"], whole["state"]["position.2.weight"])


def test_time_budget_stops_training_early(trained, tmp_path):
    _, _, feats, _ = trained
    ckpt = fit(feats, tmp_path / "m.pt", TINY, FAST, epochs=50, minutes=1e-5, progress=False, threads=ONE)
    assert 1 <= ckpt["step"] < FAST.steps_per_epoch and len(ckpt["history"]) == 1


def test_cosine_schedule_anneals_to_the_floor_by_the_last_step(trained, tmp_path):
    _, _, feats, _ = trained
    cfg = dataclasses.replace(FAST, lr_schedule="cosine", min_lr=1e-5)
    assert cosine_lr(cfg, 0.0) == cfg.lr and cosine_lr(cfg, 1.0) == cfg.min_lr
    assert cosine_lr(cfg, 0.5) == pytest.approx((cfg.lr + cfg.min_lr) / 2)
    ckpt = fit(feats, tmp_path / "m.pt", TINY, cfg, epochs=4, progress=False, threads=ONE)
    lrs = [h["lr"] for h in ckpt["history"]]
    assert all(a > b for a, b in zip(lrs, lrs[1:]))
    assert lrs[-1] == pytest.approx(cosine_lr(cfg, 39 / 40))  # the rate the last of the 40 steps used
    with pytest.raises(ValueError, match="lr_schedule"):
        TrainConfig(lr_schedule="step")


def test_augmentation_adds_independent_noise_of_the_configured_size():
    x = torch.zeros(64, 32, 6, 4)
    noise = augment(x, TrainConfig(input_noise_sd=0.5), torch.Generator().manual_seed(0))
    assert noise.std().item() == pytest.approx(0.5, rel=0.05)
    assert noise[:, 1:].sub(noise[:, :-1]).std().item() == pytest.approx(0.5 * np.sqrt(2), rel=0.05)  # independent frames
    assert torch.equal(augment(x, TrainConfig(input_noise_sd=0.0), torch.Generator()), x)


@pytest.mark.parametrize("max_bytes", [1 << 30, 0], ids=["in memory", "per batch"])
def test_training_data_equals_the_features_windows_and_labels(trained, max_bytes):
    _, _, feats, ckpt = trained
    model = build_model(ckpt)
    data = TrainingData(feats, model, max_bytes=max_bytes)
    assert (data.table is None) == (max_bytes == 0)
    idx = np.array([5, 0, 17, 17, len(feats) - 1])
    np.testing.assert_array_equal(data.windows(idx).numpy(), feats.windows(idx))
    target = data.targets_at(idx)
    lab = feats.labels
    pos = target["pos"].numpy() * float(model.pos_scale) + model.pos_mean.numpy()
    np.testing.assert_allclose(pos, np.column_stack([lab.x[idx], lab.y[idx]]), rtol=1e-5)
    np.testing.assert_array_equal(target["moving"].numpy(), feats.moving[idx])


def test_a_checkpoint_from_before_the_schedule_option_resumes(trained, tmp_path):
    _, model_path, feats, _ = trained
    old = load_checkpoint(model_path)
    del old["train_config"]["lr_schedule"]
    torch.save(old, tmp_path / "old.pt")
    resumed = fit(feats, tmp_path / "old.pt", TINY, FAST, epochs=4, progress=False, threads=ONE)
    assert resumed["step"] == 40 and resumed["train_config"]["lr_schedule"] == "plateau"


def test_resume_refuses_another_model_or_session(trained, tmp_path):
    path, model_path, feats, _ = trained
    with pytest.raises(DecoderError, match=r"'tiny' model differs from the 'cpu' asked for: name tiny \(asked cpu\), conv_filters 4 \(asked 16\)"):
        fit(feats, model_path, ModelConfig.cpu(), FAST, epochs=1, progress=False, threads=ONE)
    other = build_features(_session(seed=1), SMALL_MINDMAP, progress=False)
    other = dataclasses.replace(other, session_hash="f" * 32)
    with pytest.raises(DecoderError, match="different session"):
        fit(other, model_path, TINY, FAST, epochs=4, progress=False, threads=ONE)


def test_train_decoder_on_an_open_session_caches_features_and_resumes(trained, tmp_path):
    path, _, _, _ = trained
    out = tmp_path / "cpu.pt"
    two_steps = TrainConfig(steps_per_epoch=2, val_max_windows=16)
    with Session.load(path) as session:
        first = train_decoder(session, out, epochs=1, features=SMALL_MINDMAP, train_config=two_steps, progress=False, threads=ONE)
        again = train_decoder(session, out, epochs=2, features=SMALL_MINDMAP, train_config=two_steps, progress=False, threads=ONE)
        exact = train_decoder(session, tmp_path / "steps.pt", steps=3, features=SMALL_MINDMAP, train_config=two_steps, progress=False, threads=ONE)
    assert first["step"] == 2 and again["step"] == 4 and again["model_config"]["name"] == "cpu"
    assert exact["step"] == 3
    assert len(list(path.parent.glob(f"{path.name}.features-*.h5"))) == 1
    unlabelled = _session()
    unlabelled.tracking = None
    with pytest.raises(DecoderError, match="no labels"):
        train_decoder(unlabelled, tmp_path / "x.pt", epochs=1, features=SMALL_MINDMAP, train_config=two_steps, progress=False, threads=ONE)


@pytest.mark.parametrize(
    "kwargs, message",
    [({"fs": 400.0}, "sampled at 400 Hz"), ({"channels": 4}, "trained on 3 channels"), ({"names": ["a", "b", "c"]}, "channel names differ")],
)
def test_decode_refuses_mismatched_sessions(trained, tmp_path, kwargs, message):
    _, model_path, _, _ = trained
    with pytest.raises(DecoderError, match=message):
        decode(_session(seed=2, **kwargs), model_path, progress=False)


def test_decode_refuses_a_file_that_is_not_a_model(tmp_path):
    bogus = tmp_path / "bogus.pt"
    torch.save({"weights": 1}, bogus)
    with pytest.raises(DecoderError, match="not a brainslam-ti decoder checkpoint"):
        decode(_session(), bogus, progress=False)
    with pytest.raises(DecoderError, match="does not exist"):
        decode(_session(), tmp_path / "missing.pt", progress=False)


def test_decode_and_score_writes_decodes_table_and_plots(trained, tmp_path):
    path, model_path, feats, _ = trained
    out = tmp_path / "d.csv"
    _, table = decode_and_score(path, model_path, out, segment="all", progress=False)
    back = Decodes.from_csv(out)
    assert len(back) == len(feats)
    np.testing.assert_allclose(back.t, feats.t, atol=1e-6)
    np.testing.assert_allclose(back.ref_y, feats.labels.y, atol=1e-6)
    assert {"cnn", "ridge"} <= set(table) and "time_shifted" not in table  # the control runs only when asked for
    assert table["cnn"]["n_scored"] == feats.labels.valid[feats.test_idx].sum() > 0.9 * len(feats.test_idx)
    assert back.has_sd and np.all(back.x_sd > 0)  # the s.d. head's column
    assert set(table["cnn"]["sd_coverage"]) == {"x", "y"} and "sd_coverage" not in table["ridge"]
    assert (tmp_path / "d.table.json").exists()
    tracked = Decodes.from_csv(tmp_path / "d.track.csv")  # the test part through the causal track filter
    np.testing.assert_allclose(tracked.t, feats.t[feats.test_idx], atol=1e-6)
    assert not tracked.has_sd and table["track_filter"]["n_scored"] == table["cnn"]["n_scored"]
    assert table["track_filter"]["location_mae_cm"] == pytest.approx(errors(tracked)["location_mae_cm"], abs=1e-3)
    assert (tmp_path / "d.directions.png").stat().st_size > 1000 and (tmp_path / "d.positions.png").stat().st_size > 1000
    test_only = decode(path, model_path, segment="test", progress=False)
    np.testing.assert_allclose(test_only.x, back.x[feats.test_idx], atol=1e-6)


def test_decode_and_score_without_a_track_skips_its_row_and_removes_a_stale_file(trained, tmp_path, monkeypatch, caplog):
    import brainslam_ti.pipelines.decode as decode_pipeline

    def no_track(decodes, xy):
        raise MazeFitError("the training positions do not follow a track")

    path, model_path, _, _ = trained
    out = tmp_path / "d.csv"
    (tmp_path / "d.track.csv").write_text("an earlier run's")
    monkeypatch.setattr(decode_pipeline, "track_filter", no_track)
    _, table = decode_and_score(path, model_path, out, plots=False, progress=False)
    assert "cnn" in table and "track_filter" not in table
    assert not (tmp_path / "d.track.csv").exists()
    assert "no track filter: the training positions do not follow a track" in caplog.text


def test_a_table_over_a_file_decode_writes_is_refused_before_any_work(trained, tmp_path):
    path, model_path, _, _ = trained
    for name in ("d.track.csv", "d.csv", "d.control.pt"):
        with pytest.raises(ValueError, match=f"the table .*{name}.* decode writes beside"):
            decode_and_score(path, model_path, tmp_path / "d.csv", table_path=tmp_path / name, progress=False)
    assert list(tmp_path.iterdir()) == []
    assert cli(["decode", str(path), "--model", str(model_path), "--out", str(tmp_path / "d.csv"),
                "--table", str(tmp_path / "d.track.csv"), "--quiet"]) == 2


def test_decode_and_score_of_a_session_without_labels_scores_nothing_and_leaves_no_track_file(trained, tmp_path):
    _, model_path, _, _ = trained
    unlabelled = _session(seed=3)
    unlabelled.tracking = None
    (tmp_path / "d.track.csv").write_text("an earlier run's")
    decodes, table = decode_and_score(unlabelled, model_path, tmp_path / "d.csv", plots=False, progress=False)
    assert len(decodes) > 0 and "cnn" not in table and "track_filter" not in table
    assert not (tmp_path / "d.track.csv").exists()


# ---- metrics ----------------------------------------------------------------------------------------
def test_errors_on_hand_made_decodes():
    ref_dir = np.radians([5.0, 90.0, 180.0, 270.0, 0.0])
    d = Decodes(
        t=np.arange(5.0), x=np.full(5, 0.03), y=np.full(5, 0.04), speed=np.array([0.1, 0.2, 0.3, 0.4, 0.0]),
        direction=np.radians([355.0, 100.0, 170.0, 300.0, 90.0]),
        ref_x=np.zeros(5), ref_y=np.zeros(5), ref_speed=np.array([0.1, 0.1, 0.3, 0.3, 0.0]), ref_direction=ref_dir,
    )
    e = errors(d, min_speed=0.05)
    assert e["location_mae_cm"] == pytest.approx(5.0)
    assert e["speed_mae_cm_s"] == pytest.approx(100 * 0.2 / 5)
    assert e["direction_mae_deg"] == pytest.approx((10 + 10 + 10 + 30) / 4)  # the resting step is not scored
    assert e["direction_mae_deg_by_class"] == pytest.approx({"east": 10.0, "north": 10.0, "west": 10.0, "south": 30.0})
    assert e["n_scored"] == 5 and e["n_moving"] == 4


def _coded_features(n=3000, noise=0.01, seed=0):
    """Features whose band power encodes position linearly: a check that needs no wavelets."""
    rng = np.random.default_rng(seed)
    t = np.arange(n) * 0.125
    x = 0.65 + 0.6 * np.sin(t / 7.0)
    y = 0.85 + 0.8 * np.cos(t / 5.0)
    frames = rng.normal(0.0, noise, (n, 6, 4))
    frames[:, 0, 0] += x
    frames[:, 1, 2] += y
    frames[:, 2, 1] += x - y
    speed = np.abs(np.gradient(x + y, t))
    labels = Labels(x=x, y=y, speed=speed, direction=np.mod(np.arctan2(np.gradient(y, t), np.gradient(x, t)), 2 * np.pi), valid=np.ones(n, bool))
    cut = int(0.8 * n)
    return _features_from_frames(frames.astype(np.float16), t, labels, np.arange(cut), np.arange(cut, n))


def _features_from_frames(frames, t, labels, train_idx, test_idx):
    """One-frame windows over the given frames, normalised as they are."""
    f, c = frames.shape[1:]
    return Features(
        config=FeatureConfig(window_frames=1, average_samples=1, hop_samples=1), fs=8.0, channel_names=[f"c{i}" for i in range(c)],
        freqs=np.arange(1.0, f + 1.0), frames=frames, window_start=np.arange(len(t)), end_sample=np.arange(1, len(t) + 1), t=t,
        labels=labels, train_idx=train_idx, test_idx=test_idx, split_time=float(t[test_idx[0]]),
        median=np.zeros((f, c), np.float32), mad=np.ones((f, c), np.float32),
    )


def _rectangle_features(n=3000):
    """Features (no code in the frames) whose labels run laps of a 1.0 x 0.6 m rectangle at 0.3 m/s, stopping for
    2 s in every 10; the last 20 % is the test part."""
    t = np.arange(n) * 0.125
    moving = np.mod(t, 10.0) >= 2.0
    s = np.mod(0.3 * np.cumsum(moving) * 0.125, 3.2)
    corners = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 0.6], [0.0, 0.6], [0.0, 0.0]])
    arc = np.r_[0.0, np.cumsum(np.hypot(*np.diff(corners, axis=0).T))]
    x, y = np.interp(s, arc, corners[:, 0]), np.interp(s, arc, corners[:, 1])
    vx, vy = np.gradient(x, t), np.gradient(y, t)
    labels = Labels(x=x, y=y, speed=np.hypot(vx, vy), direction=np.mod(np.arctan2(vy, vx), 2 * np.pi), valid=np.ones(n, bool))
    cut = int(0.8 * n)
    return _features_from_frames(np.zeros((n, 2, 2), np.float16), t, labels, np.arange(cut), np.arange(cut, n))


def test_track_filtered_learns_the_track_from_the_training_labels_only():
    feats = _rectangle_features()
    test, lab = feats.test_idx, feats.labels
    rng = np.random.default_rng(0)
    decodes = Decodes(t=feats.t[test], x=lab.x[test] + rng.normal(0, 0.08, len(test)), y=lab.y[test] + rng.normal(0, 0.08, len(test)),
                      speed=lab.speed[test], direction=lab.direction[test], ref_x=lab.x[test], ref_y=lab.y[test],
                      x_sd=np.full(len(test), 0.08), y_sd=np.full(len(test), 0.08))
    out = track_filtered(decodes, feats)
    assert out.x_sd is None and out.y_sd is None  # the decoder's s.d. does not describe the filtered positions
    np.testing.assert_array_equal(out.speed, decodes.speed)
    np.testing.assert_array_equal(out.ref_x, decodes.ref_x)
    raw = np.hypot(decodes.x - lab.x[test], decodes.y - lab.y[test]).mean()
    assert np.hypot(out.x - lab.x[test], out.y - lab.y[test]).mean() < 0.5 * raw
    moved = dataclasses.replace(feats, labels=dataclasses.replace(lab, x=np.where(np.isin(np.arange(len(lab.x)), test), lab.x + 0.5, lab.x)))
    np.testing.assert_array_equal(track_filtered(decodes, moved).x, out.x)  # the test part's labels are not used
    at_rest = dataclasses.replace(feats, labels=dataclasses.replace(lab, speed=np.zeros_like(lab.speed)))
    with pytest.raises(MazeFitError):
        track_filtered(decodes, at_rest)


def test_ridge_recovers_a_linear_band_power_code():
    feats = _coded_features()
    assert errors(ridge_decoder(feats, feats.test_idx))["location_mae_cm"] < 2.0


def test_knn_equals_a_brute_force_reference_and_recovers_the_code():
    """With one k, each decode is the mean label (circular for the direction) of the k training windows whose band
    power is nearest by a full sort of every distance; with the default choice of k it decodes far better than the
    training windows' mean position."""
    feats = _coded_features(n=1200)
    got = knn_decodes(feats, feats.test_idx, ks=(4,))
    train = feats.train_idx
    x_train, x_test = band_power_summary(feats, train), band_power_summary(feats, feats.test_idx)
    lab = feats.labels
    for row in range(0, len(feats.test_idx), 37):
        near = train[np.argsort(np.linalg.norm(x_train - x_test[row], axis=1))[:4]]
        assert got.x[row] == pytest.approx(lab.x[near].mean()) and got.y[row] == pytest.approx(lab.y[near].mean())
        assert got.speed[row] == pytest.approx(lab.speed[near].mean())
        want = np.arctan2(np.sin(lab.direction[near]).mean(), np.cos(lab.direction[near]).mean()) % (2 * np.pi)
        assert got.direction[row] == pytest.approx(want)
    test = feats.test_idx
    chance_cm = 100 * np.mean(np.hypot(lab.x[test] - lab.x[train].mean(), lab.y[test] - lab.y[train].mean()))
    assert errors(knn_decodes(feats, test))["location_mae_cm"] < 0.2 * chance_cm  # the training mean: chance


def test_decoder_table_scores_every_row_on_the_given_windows():
    """Hand-made decodes of every third test window, 3 cm east of the labels; a control at the same steps."""
    feats = _coded_features()
    idx = feats.test_idx[::3]
    lab = feats.labels
    decodes = Decodes(t=feats.t[idx], x=lab.x[idx] + 0.03, y=lab.y[idx], speed=lab.speed[idx], direction=lab.direction[idx],
                      ref_x=lab.x[idx], ref_y=lab.y[idx], ref_speed=lab.speed[idx], ref_direction=lab.direction[idx])
    control = dataclasses.replace(decodes, x=lab.x[idx] + 0.10)
    table = decoder_table(decodes, feats, idx, control)
    assert table["cnn"]["location_mae_cm"] == pytest.approx(3.0) and table["cnn"]["speed_mae_cm_s"] == 0.0
    assert table["time_shifted"]["location_mae_cm"] == pytest.approx(10.0)
    assert table["ridge"] == errors(ridge_decoder(feats, idx))
    assert table["ridge"]["location_mae_cm"] < 2.0  # scored against the labels of its own windows
    assert table["n_windows"] == table["cnn"]["n_scored"] == table["ridge"]["n_scored"] == len(idx)
    assert "time-shifted labels" in format_table(table)
    assert "time-shifted labels" not in format_table(decoder_table(decodes, feats, idx))
    with pytest.raises(ValueError, match="window indices"):
        decoder_table(decodes, feats, feats.test_idx)
    with pytest.raises(ValueError, match="control"):
        decoder_table(decodes, feats, idx, control.slice(1, len(control)))


# ---- the split and the training length ---------------------------------------------------------------
def test_validation_windows_share_no_lfp_with_fit_windows(trained):
    _, _, feats, _ = trained
    fit_idx, val_idx = split_validation(feats, 0.1)
    assert spans.overlapping_pairs(spans.lfp_spans(feats, fit_idx), spans.lfp_spans(feats, val_idx)) == 0
    train = feats.train_idx[feats.labels.valid[feats.train_idx]]
    assert len(val_idx) == len(train) - int(0.9 * len(train)) and fit_idx[-1] < val_idx[0]
    gap = (feats.config.window_samples + 2 * spans.wavelet_reach(feats.freqs, feats.fs)) / feats.config.hop_samples
    assert len(fit_idx) + len(val_idx) >= len(train) - gap - 2  # the gap costs no more than the shared LFP


def test_fit_runs_an_exact_number_of_steps(trained, tmp_path):
    _, _, feats, _ = trained
    cfg = dataclasses.replace(FAST, lr_schedule="cosine", min_lr=1e-5)
    ckpt = fit(feats, tmp_path / "m.pt", TINY, cfg, steps=13, progress=False, threads=ONE)
    assert ckpt["step"] == 13 and [h["step"] for h in ckpt["history"]] == [10, 13]
    assert ckpt["history"][-1]["lr"] == pytest.approx(cosine_lr(cfg, 12 / 13))  # annealed over the 13 steps
    for both_or_neither in ({"epochs": 2, "steps": 13}, {}):
        with pytest.raises(ValueError, match="exactly one"):
            fit(feats, tmp_path / "x.pt", TINY, FAST, progress=False, threads=ONE, **both_or_neither)


# ---- the time-shifted-label control -------------------------------------------------------------------
@pytest.fixture(scope="module")
def long_session(tmp_path_factory):
    """A 180-s session file (about 140 s of training windows) and a tiny model trained on it for 20 steps."""
    tmp = tmp_path_factory.mktemp("control")
    path = tmp / "long.h5"
    _session(seed=4, seconds=180.0).save(path)
    feats = compute_features(path, SMALL_MINDMAP, progress=False)
    ckpt = fit(feats, tmp / "m.pt", TINY, FAST, epochs=2, progress=False, threads=ONE)
    return path, tmp / "m.pt", feats, ckpt


@pytest.mark.parametrize("shift_s", [None, 75.0], ids=["default", "75 s"])
def test_control_labels_are_a_circular_time_shift_of_the_training_labels(long_session, shift_s):
    _, _, feats, _ = long_session
    shift = label_shift_windows(feats, shift_s)
    shifted = shift_training_labels(feats, shift)
    train, test = feats.train_idx, feats.test_idx
    hop_s = SMALL_MINDMAP.hop_samples / FS
    period_s = len(train) * hop_s  # the circle: the training windows' times
    actual_s = shift * hop_s
    assert min(actual_s, period_s - actual_s) >= MIN_SHIFT_S
    if shift_s is not None:
        assert shift_s <= actual_s < shift_s + hop_s
    t0 = feats.t[train[0]]
    source_t = t0 + np.mod(feats.t[train] - t0 + actual_s, period_s)  # the time each training window takes its labels from
    source = np.rint((source_t - t0) / hop_s).astype(int)
    np.testing.assert_allclose(feats.t[train[source]], source_t, atol=1e-6)
    for name in ("x", "y", "speed", "direction", "valid"):
        old, new = getattr(feats.labels, name), getattr(shifted.labels, name)
        np.testing.assert_array_equal(new[train], old[train][source], err_msg=name)
        np.testing.assert_array_equal(new[test], old[test], err_msg=name)
        np.testing.assert_array_equal(np.sort(new[train]), np.sort(old[train]), err_msg=name)  # the same label values



def _worst_label_correlation(feats, shifted):
    """Largest |Pearson r| between the shifted and the original training labels where both are valid."""
    lab, new = feats.labels, shifted.labels
    train = feats.train_idx[lab.valid[feats.train_idx] & new.valid[feats.train_idx]]
    assert len(train) > 0.95 * len(feats.train_idx)
    pairs = [(lab.y, new.y), (lab.speed, new.speed), (np.cos(lab.direction), np.cos(new.direction)), (np.sin(lab.direction), np.sin(new.direction))]
    return max(abs(np.corrcoef(a[train], b[train])[0, 1]) for a, b in pairs)


def test_default_control_shift_is_the_least_correlated_one_allowed(long_session):
    """The session's labels repeat every 10 s: half the training part (a near-whole number of periods) would
    leave the labels almost unchanged; the default shift is the allowed one that changes them most."""
    _, _, feats, _ = long_session
    n, hop_s = len(feats.train_idx), SMALL_MINDMAP.hop_samples / FS
    allowed = np.arange(int(np.ceil(MIN_SHIFT_S / hop_s)), n - int(np.ceil(MIN_SHIFT_S / hop_s)) + 1, 5)
    worst = {int(s): _worst_label_correlation(feats, shift_training_labels(feats, int(s))) for s in allowed}
    chosen = _worst_label_correlation(feats, shift_training_labels(feats, label_shift_windows(feats)))
    assert chosen <= min(worst.values()) + 0.02  # the library counts the few invalid labels as the mean
    assert chosen < 0.5 < max(worst.values())


def test_control_refuses_a_training_part_under_two_minutes(trained):
    _, _, feats, _ = trained
    with pytest.raises(DecoderError, match="at least 120 s"):
        label_shift_windows(feats)


def test_control_trains_the_models_preset_and_settings_for_a_fixed_step_count(long_session, tmp_path):
    _, _, feats, ckpt = long_session
    control = train_shifted_control(feats, ckpt, tmp_path / "c.pt", progress=False, threads=ONE)
    assert control["step"] == ckpt["step"] == 20
    assert control["model_config"] == ckpt["model_config"] and control["train_config"] == ckpt["train_config"]
    assert load_checkpoint(tmp_path / "c.pt")["control"] == control["control"]
    again = train_shifted_control(feats, ckpt, tmp_path / "c.pt", steps=7, progress=False, threads=ONE)
    assert again["step"] == 7 and again["control"]["steps"] == 7  # rewritten from scratch, not resumed
    decodes = control_decodes(again, feats, feats.test_idx)
    assert len(decodes) == len(feats.test_idx) and np.all(np.isfinite(decodes.x))


def test_decode_controls_flag_adds_the_time_shifted_row(long_session, tmp_path, capsys):
    path, model_path, _, _ = long_session
    out = tmp_path / "d.csv"
    assert cli(["decode", str(path), "--model", str(model_path), "--out", str(out), "--controls", "--control-steps", "5",
                "--no-plots", "--quiet"]) == 0
    assert "time-shifted labels" in capsys.readouterr().out
    table = json.loads((tmp_path / "d.table.json").read_text())
    row = table["time_shifted"]
    assert all(np.isfinite(row[k]) for k in ("location_mae_cm", "direction_mae_deg", "speed_mae_cm_s"))
    assert row["n_scored"] == table["cnn"]["n_scored"] > 0
    assert table["control"]["steps"] == 5 and table["control"]["label_shift_s"] >= MIN_SHIFT_S
    assert load_checkpoint(tmp_path / "d.control.pt")["step"] == 5


# ---- a generated session ----------------------------------------------------------------------------
GENERATED_FEATURES = FeatureConfig.mindmap(window_frames=16, average_samples=125, hop_samples=125)


@pytest.fixture(scope="module")
def generated(tmp_path_factory):
    """600 steps of the cpu model (without time pooling) on a 5-min realistic session (1 kHz, 2 s windows, seed 3, environment 0), and
    the same 600 steps on time-shifted labels (the default, least correlated shift): (features, before, model
    checkpoint, control checkpoint), `before` being the untrained model's validation loss."""
    generate = pytest.importorskip("synth.generate")
    tmp = tmp_path_factory.mktemp("generated")
    session = generate.generate_session(generate.GeneratorConfig(minutes=5.0, seed=3, fs=1000.0), progress=False)
    feats = build_features(session, GENERATED_FEATURES, progress=False)
    cfg = TrainConfig(steps_per_epoch=150, val_max_windows=256)
    model_cfg = dataclasses.replace(ModelConfig.cpu(), time_pool=1)  # the 2-s windows' 16 frames, unpooled, as written
    _, val = split_validation(feats, cfg.val_fraction)
    val = val[np.linspace(0, len(val) - 1, min(len(val), cfg.val_max_windows)).round().astype(np.int64)]
    ckpt = fit(feats, tmp / "m.pt", model_cfg, cfg, epochs=4, seed=0, progress=False, threads=ONE)
    torch.manual_seed(0)
    untrained = Decoder(model_cfg, feats.window_shape, TargetScale(**ckpt["target_scale"]))
    before = _head_losses(evaluate_loss(untrained, TrainingData(feats, untrained), val, cfg))
    control = train_shifted_control(feats, ckpt, tmp / "control.pt", progress=False, threads=ONE)
    return feats, before, ckpt, control


def _head_losses(losses, prefix=""):
    """The position, direction and speed losses of a validation or history record (not the s.d. head's NLL)."""
    return sum(losses[f"{prefix}{k}"] for k in ("position", "direction", "speed"))


def _table(feats, idx, ckpt, control):
    return decoder_table(as_decodes(feats, idx, predict(build_model(ckpt), feats, idx)), feats, idx, control_decodes(control, feats, idx))


def test_tiny_training_on_a_generated_session_lowers_the_loss_and_beats_the_time_shifted_control(generated):
    """Scored on the session's last minute. The realistic session's drift, artefacts and theta-speed scatter
    leave 600 steps a weak decode: of the control's error, speed 0.76, direction 0.62, location 0.57 when written;
    direction 0.76 with issue 24's trainer (its s.d. head draws other initial weights) and on another host 0.86
    for location; so the bounds only ask for a clear win, not the measured size."""
    feats, before, ckpt, control = generated
    assert min(_head_losses(h, "val_") for h in ckpt["history"]) < 0.7 * before
    train_loss = [_head_losses(h, "train_") for h in ckpt["history"]]
    assert train_loss[-1] < 0.7 * train_loss[0]
    assert control["step"] == 600
    table = _table(feats, feats.test_idx, ckpt, control)
    for key, bound in (("location_mae_cm", 0.9), ("direction_mae_deg", 0.9), ("speed_mae_cm_s", 0.9)):
        assert table["cnn"][key] < bound * table["time_shifted"][key], key


def test_decoder_of_one_environment_decodes_a_remapped_one_no_better_than_the_control(generated):
    """The same cells (cells seed 3) in environment 1: place fields remap globally, so the model trained in
    environment 0 locates the rat there no better than the time-shifted control does (every window of the
    5-min environment-1 session is unseen by both)."""
    generate = pytest.importorskip("synth.generate")
    feats, _, ckpt, control = generated
    other = generate.generate_session(generate.GeneratorConfig(minutes=5.0, seed=4, cells_seed=3, environment=1,
                                                               fs=1000.0), progress=False)
    other_feats = build_features(other, GENERATED_FEATURES, progress=False)
    idx = np.flatnonzero(other_feats.labels.valid)
    table = _table(other_feats, idx, ckpt, control)
    assert table["cnn"]["location_mae_cm"] > 0.9 * table["time_shifted"]["location_mae_cm"]
