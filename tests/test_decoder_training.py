"""CNN decoder training options (issue 24): the s.d. head and its likelihood, the realistic-effect
augmentations, channels-last and bf16 paths, determinism for a fixed seed. Nothing here times a run or asserts
an effect size from a short training run."""

import dataclasses
import json
import math

import numpy as np
import pytest
import torch
from test_decoder import FAST, ONE, SCALE, TINY, tiny_run

from brainslam_ti.decoders.cnn.model import Decoder, ModelConfig
from brainslam_ti.decoders.cnn.train import (ARTEFACT_MAX_FRAMES, DROPOUT_MAX_FRAMES, LOGVAR_RANGE, SD_COVERAGE,
                                             TrainConfig, augment, calibrate_sd, coverage_factor, fit, gaussian_nll, losses,
                                             recalibrate)


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    return tiny_run(tmp_path_factory.mktemp("train"), epochs=3)


def test_gaussian_nll_equals_the_numpy_formula():
    rng = np.random.default_rng(0)
    err, logvar = rng.normal(size=(7, 2)), rng.normal(size=(7, 2))
    want = np.mean(np.sum(0.5 * np.log(2 * np.pi * np.exp(logvar)) + err ** 2 / (2 * np.exp(logvar)), axis=1))
    got = gaussian_nll(torch.tensor(err), torch.tensor(logvar))
    assert float(got) == pytest.approx(want, rel=1e-12)
    # minimised over a constant log variance at the mean squared error
    grid = torch.linspace(-3, 3, 601)
    best = grid[int(torch.argmin(torch.stack([gaussian_nll(torch.tensor(err), torch.full((7, 2), float(v))) for v in grid])))]
    assert float(best) == pytest.approx(math.log(np.mean(err ** 2)), abs=0.01)
    assert LOGVAR_RANGE[0] < -10 and LOGVAR_RANGE[1] > 5


def test_the_sd_head_leaves_the_decodes_unchanged(run, tmp_path):
    """Its gradient stops at the trunk and it is left out of the validation total: the other weights and the
    best epoch equal those of a model without it."""
    _, _, feats, _ = run
    with_sd = fit(feats, tmp_path / "a.pt", TINY, FAST, epochs=2, seed=3, progress=False, threads=ONE)
    without = fit(feats, tmp_path / "b.pt", dataclasses.replace(TINY, sd_head=False), FAST, epochs=2, seed=3,
                  progress=False, threads=ONE)
    assert set(with_sd["state"]) - set(without["state"]) == {"sd_scale"} | {k for k in with_sd["state"] if k.startswith("position_logvar.")}
    for k, v in without["state"].items():
        torch.testing.assert_close(with_sd["state"][k], v, rtol=0, atol=0)
    assert with_sd["best_epoch"] == without["best_epoch"]
    assert [h["val_total"] for h in with_sd["history"]] == [h["val_total"] for h in without["history"]]


def test_sd_calibration_covers_the_configured_fraction_of_validation_errors(run):
    _, _, feats, ckpt = run
    from brainslam_ti.decoders.cnn.checkpoint import build_model
    from brainslam_ti.decoders.cnn.infer import predict
    from brainslam_ti.decoders.cnn.train import split_validation

    _, val = split_validation(feats, FAST.val_fraction)
    val = val[np.linspace(0, len(val) - 1, min(len(val), FAST.val_max_windows)).round().astype(np.int64)]
    k = ckpt["best_state"]["sd_scale"].numpy()
    assert np.all(k > 0)
    pred = predict(build_model(ckpt), feats, val)
    # y only: the test rat runs along x = const, so its x errors are float32 rounding, full of ties
    z = np.abs(pred["y"] - feats.labels.y[val]) / pred["y_sd"]  # errors in calibrated s.d.
    scales = np.linspace(0.2, 5.0, 4801)  # brute force: no other factor fits both coverages better
    assert _coverage_misfit(z, 1.0 + 1e-6) <= min(_coverage_misfit(z, c) for c in scales) + 1e-12
    np.testing.assert_allclose(calibrate_sd(ckpt, feats, val), k, rtol=1e-6)


def test_recalibrate_restores_the_calibration_of_a_finished_run_and_refuses_a_model_without_the_sd_head(run, tmp_path):
    import copy

    _, _, feats, ckpt = run
    fitted = ckpt["best_state"]["sd_scale"].clone()
    stale = copy.deepcopy(ckpt)
    stale["best_state"]["sd_scale"].fill_(5.0)  # as if calibrated by another rule
    torch.testing.assert_close(recalibrate(stale, feats)["best_state"]["sd_scale"], fitted, rtol=1e-6, atol=0)
    without = fit(feats, tmp_path / "b.pt", dataclasses.replace(TINY, sd_head=False), FAST, epochs=1, seed=3,
                  progress=False, threads=ONE)
    with pytest.raises(ValueError, match="no s.d. head"):
        recalibrate(without, feats)


def _coverage_misfit(z: np.ndarray, k: float) -> float:
    """The larger miss of the fractions of z within k and 2 k against a Gaussian's 1- and 2-s.d. coverage, each
    over its tolerance (0.07 and 0.04)."""
    return max(abs(np.mean(z <= k) - 0.682689) / 0.07, abs(np.mean(z <= 2 * k) - 0.954500) / 0.04)


def test_coverage_factor_of_gaussian_errors_is_their_sd():
    z = np.abs(np.random.default_rng(0).normal(0.0, 1.7, 40_000))
    assert coverage_factor(z) == pytest.approx(1.7, rel=0.02)
    assert SD_COVERAGE == pytest.approx((0.682689, 0.954500), abs=1e-6)


def test_coverage_factor_balances_the_two_coverages_of_heavy_tailed_errors():
    z = np.abs(np.random.default_rng(1).standard_t(3, 5_000))
    k = coverage_factor(z)
    grid = np.linspace(0.5, 3.0, 25_001)
    assert _coverage_misfit(z, k) <= min(_coverage_misfit(z, c) for c in grid) + 1e-12
    one_sd, two_sd = np.quantile(z, 0.682689), np.quantile(z, 0.9545) / 2  # each coverage alone
    assert one_sd < k < two_sd
    miss_1, miss_2 = (np.mean(z <= k) - 0.682689) / 0.07, (np.mean(z <= 2 * k) - 0.954500) / 0.04
    assert miss_1 > 0 > miss_2 and miss_1 == pytest.approx(-miss_2, abs=0.01)  # the same share of each band
    with pytest.raises(ValueError, match="no errors"):
        coverage_factor(np.array([]))


def test_an_old_model_without_the_sd_head_still_loads_and_decodes(run):
    from brainslam_ti.decoders.cnn.checkpoint import build_model

    _, _, feats, _ = run
    torch.manual_seed(0)
    old = Decoder(dataclasses.replace(TINY, sd_head=False), feats.window_shape, SCALE)
    cfg = old.cfg.to_dict()
    del cfg["sd_head"]
    ckpt = {"model_config": cfg, "window_shape": list(feats.window_shape), "target_scale": dataclasses.asdict(SCALE),
            "best_state": old.state_dict()}
    assert set(build_model(ckpt).predict(torch.zeros(2, *feats.window_shape))) == {"x", "y", "speed", "direction"}
    assert ModelConfig.from_dict(cfg).sd_head is False


# ---- augmentations ----------------------------------------------------------------------------------
SHAPE = (64, 32, 6, 5)  # B, T, F, C


def _mad():
    return torch.linspace(0.3, 0.9, SHAPE[2] * SHAPE[3]).reshape(SHAPE[2], SHAPE[3])


def _augmented(**kw):
    x = torch.randn(SHAPE, generator=torch.Generator().manual_seed(1))
    cfg = TrainConfig(input_noise_sd=0.0, **kw)
    return x, augment(x, cfg, torch.Generator().manual_seed(2), _mad())


def test_gain_jitter_adds_twice_a_log_gain_per_window_and_channel_in_nats():
    x, y = _augmented(gain_jitter_sd=0.2)
    nats = (y - x) * _mad()  # the change in log power
    assert torch.allclose(nats, nats[:, :1, :1, :].expand_as(nats), atol=1e-5)  # constant over frames and bands
    log_gain = nats[:, 0, 0, :] / 2
    assert float(log_gain.std()) == pytest.approx(0.2, rel=0.15)
    assert abs(float(log_gain.mean())) < 0.05


def test_dropout_lowers_a_short_span_of_single_channels_and_nothing_else():
    x, y = _augmented(dropout_p=0.3)
    d = (y - x) * _mad()
    changed = (d.abs() > 1e-6)
    assert torch.all(d <= 1e-6)  # power only lost
    assert torch.all(d >= math.log(1e-3) - 1e-4)
    per_frame = changed.any(dim=2)  # (B, T, C)
    assert torch.equal(per_frame[:, :, None, :].expand_as(changed), changed)  # all bands of a hit frame
    frames_hit = per_frame.sum(dim=1)
    assert int(frames_hit.max()) <= DROPOUT_MAX_FRAMES
    hit = frames_hit > 0
    assert 0.2 < float(hit.float().mean()) < 0.4
    for b, c in zip(*torch.nonzero(hit, as_tuple=True)):  # one contiguous span
        rows = torch.nonzero(per_frame[b, :, c]).flatten()
        assert int(rows[-1] - rows[0]) + 1 == len(rows)
    ratio = d / d[:, :, :1, :].clamp(max=-1e-9)  # the same power factor in every band of a frame
    assert torch.allclose(torch.where(changed, ratio, 1.0), torch.ones_like(ratio), atol=1e-4)


def test_artefact_adds_broadband_power_to_all_channels_over_one_span():
    x, y = _augmented(artefact_p=0.5)
    d = (y - x) * _mad()
    assert torch.all(d >= -1e-5)  # power only added
    per_frame = (d.abs() > 1e-6).any(dim=(2, 3))  # (B, T)
    hit = per_frame.any(dim=1)
    assert 0.3 < float(hit.float().mean()) < 0.7
    for b in torch.nonzero(hit).flatten():
        rows = torch.nonzero(per_frame[b]).flatten()
        assert int(rows[-1] - rows[0]) + 1 == len(rows) <= ARTEFACT_MAX_FRAMES
        span = d[b, rows]
        assert torch.all(span > 0)  # every band and channel of the span
    # power added, not log power: log(P + A) with the same A where it dominates is ~ flat across bands
    assert torch.equal(y[~hit], x[~hit])


def test_augmentations_off_leave_the_noise_draws_of_the_old_recipe():
    x = torch.randn(SHAPE)
    old = augment(x, TrainConfig(input_noise_sd=2.0), torch.Generator().manual_seed(4))
    new = augment(x, TrainConfig(input_noise_sd=2.0, gain_jitter_sd=0.2), torch.Generator().manual_seed(4), _mad())
    noise = old - x
    nats = (new - x - noise) * _mad()
    assert torch.allclose(nats, nats[:, :1, :1, :].expand_as(nats), atol=1e-4)
    with pytest.raises(ValueError, match="MAD"):
        augment(x, TrainConfig(dropout_p=0.1), torch.Generator())


# ---- speed paths ------------------------------------------------------------------------------------
def _batch(cfg=ModelConfig.cpu()):
    torch.manual_seed(0)
    model = Decoder(cfg, (64, 18, 16), SCALE)
    x = torch.randn(4, 64, 18, 16, generator=torch.Generator().manual_seed(5))
    target = {"pos": torch.zeros(4, 2), "speed": torch.zeros(4), "direction": torch.ones(4), "moving": torch.ones(4, dtype=torch.bool)}
    return model, x, target


def test_channels_last_gives_the_same_outputs_and_gradients():
    model, x, target = _batch()
    ref = model.outputs(x)
    sum(losses(model, x, target).values()).backward()
    grads = {k: p.grad.clone() for k, p in model.named_parameters()}
    model.zero_grad()
    model.use_channels_last()
    out = model.outputs(x)
    for k in ref:
        torch.testing.assert_close(out[k], ref[k], rtol=1e-5, atol=1e-5)
    sum(losses(model, x, target).values()).backward()
    for k, p in model.named_parameters():
        torch.testing.assert_close(p.grad, grads[k], rtol=1e-4, atol=1e-5)


def test_bf16_autocast_agrees_with_float32_within_bf16_rounding():
    model, x, target = _batch()
    fp32 = losses(model, x, target)
    bf16 = losses(model, x, target, bf16=True)
    for k in ("position", "direction", "speed"):
        assert bf16[k].item() == pytest.approx(fp32[k].item(), rel=0.03), k
        assert bf16[k].dtype == torch.float32


@pytest.mark.parametrize("kw", [{}, {"bf16": True}, {"channels_last": True, "gain_jitter_sd": 0.2, "dropout_p": 0.1, "artefact_p": 0.1}])
def test_a_fixed_seed_gives_identical_weights_twice(run, tmp_path, kw):
    _, _, feats, _ = run
    cfg = dataclasses.replace(FAST, **kw)
    a = fit(feats, tmp_path / "a.pt", TINY, cfg, epochs=1, seed=9, progress=False, threads=ONE)
    b = fit(feats, tmp_path / "b.pt", TINY, cfg, epochs=1, seed=9, progress=False, threads=ONE)
    for k, v in a["state"].items():
        torch.testing.assert_close(b["state"][k], v, rtol=0, atol=0)


def test_channels_last_with_bf16_is_refused():
    with pytest.raises(ValueError, match="non-deterministically"):
        TrainConfig(channels_last=True, bf16=True)


def test_sd_coverage_counts_errors_within_one_and_two_sd_and_the_csv_keeps_the_sd(tmp_path):
    from brainslam_ti.decoders.decodes import Decodes
    from brainslam_ti.decoders.table import errors, format_table

    n = 8
    err = np.array([0.05, -0.15, 0.25, 0.0, 0.3, -0.05, 0.12, 0.5])  # m, with s.d. 0.1: |z| 0.5 1.5 2.5 0 3 0.5 1.2 5
    d = Decodes(t=np.arange(n, dtype=float), x=1 + err, y=np.ones(n), speed=np.zeros(n), direction=np.zeros(n),
                ref_x=np.ones(n), ref_y=np.ones(n), ref_speed=np.zeros(n), ref_direction=np.zeros(n),
                x_sd=np.full(n, 0.1), y_sd=np.full(n, 0.2))
    cov = errors(d)["sd_coverage"]
    assert cov["x"]["within_1sd"] == 3 / 8 and cov["x"]["within_2sd"] == 5 / 8
    assert cov["y"]["within_1sd"] == 1.0 and cov["y"]["median_sd_cm"] == pytest.approx(20.0)
    assert "within 1 / 2 predicted s.d." in format_table({"cnn": {**errors(d)}, "paper": {"location_mae_cm": [1], "direction_mae_deg": [1], "speed_mae_cm_s": [1]}})
    back = Decodes.from_csv(d.to_csv(tmp_path / "d.csv"))
    np.testing.assert_allclose(back.x_sd, d.x_sd)
    np.testing.assert_allclose(back.y_sd, d.y_sd)
    assert "x_sd" not in open(Decodes(t=d.t, x=d.x, y=d.y, speed=d.speed, direction=d.direction).to_csv(tmp_path / "e.csv")).readline()
    with pytest.raises(ValueError, match="positive"):
        Decodes(t=d.t, x=d.x, y=d.y, speed=d.speed, direction=d.direction, x_sd=np.zeros(n), y_sd=d.y_sd)


def test_time_pool_averages_consecutive_frames_ending_at_the_last():
    torch.manual_seed(0)
    pooled = Decoder(dataclasses.replace(ModelConfig.cpu(), time_pool=4), (66, 18, 3), SCALE)
    torch.manual_seed(0)
    plain = Decoder(dataclasses.replace(ModelConfig.cpu(), time_pool=1), (16, 18, 3), SCALE)
    x = torch.randn(2, 66, 18, 3)
    means = x[:, 2:].reshape(2, 16, 4, 18, 3).mean(dim=2)  # the first 2 frames left out
    torch.testing.assert_close(pooled.outputs(x)["pos"], plain.outputs(means)["pos"], rtol=1e-5, atol=1e-6)
    short = Decoder(dataclasses.replace(ModelConfig.cpu(), time_pool=4), (3, 18, 3), SCALE)
    assert short.outputs(x[:, :3])["pos"].shape == (2, 2)  # a window shorter than time_pool: one mean frame
    with pytest.raises(ValueError, match="time_pool"):
        ModelConfig(time_pool=0)


def test_he_init_draws_fan_in_normal_weights_and_keeps_the_output_layers_default():
    torch.manual_seed(0)
    model = Decoder(ModelConfig.cpu(), (16, 18, 16), SCALE)
    assert model.cfg.he_init
    for layer in [*model.shared, *model.mix, model.position[0], model.speed[0], model.direction[0]]:
        if isinstance(layer, (torch.nn.Conv2d, torch.nn.Linear)):
            w = layer.weight.detach().numpy()
            fan_in = w[0].size
            assert w.std() == pytest.approx(math.sqrt(2 / fan_in), rel=0.15)  # He et al. 2015: var = 2 / fan_in
            assert np.all(layer.bias.detach().numpy() == 0)
    out = model.position[2]  # torch's default: uniform within 1 / sqrt(fan_in)
    assert np.abs(out.weight.detach().numpy()).max() <= 1 / math.sqrt(out.in_features)


def test_he_init_makes_the_untrained_output_depend_on_the_input():
    """torch's default init shrinks the signal layer by layer, so the untrained position barely moves between
    inputs (the plateau some runs never left); with He init it moves by a fair part of the targets' scale."""
    x = 2.0 * torch.randn(64, 16, 18, 16)

    def spread(he: bool) -> float:
        torch.manual_seed(0)
        model = Decoder(dataclasses.replace(ModelConfig.cpu(), he_init=he), (16, 18, 16), SCALE)
        with torch.no_grad():
            return float(model.outputs(x)["pos"].std(dim=0).mean())

    assert spread(False) < 1e-4 and spread(True) > 0.05


def _bench_training():
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tools"))
    import bench_training

    return bench_training


def test_bench_training_time_to_reach_interpolates_between_evaluations():
    reach = _bench_training().time_to_reach
    curve = [{"elapsed_s": 10.0, "mae_cm": 50.0}, {"elapsed_s": 20.0, "mae_cm": 30.0}, {"elapsed_s": 30.0, "mae_cm": 35.0}]
    assert reach(curve, 40.0) == pytest.approx(15.0)
    assert reach(curve, 60.0) == 10.0 and reach(curve, 30.0) == 20.0 and reach(curve, 29.0) is None


@pytest.mark.parametrize("argv, fragment", [
    (["--session", "{tmp}/none.h5"], "no such file"),
    (["--session", "{tmp}/none.h5", "--recipes", "today:10,nope:5"], "--recipes"),
    (["--session", "{tmp}/none.h5", "--recipes", "today:0"], "--recipes"),
    (["--session", "{tmp}/empty.h5", "--eval-every", "0"], "--eval-every"),
])
def test_bench_training_refuses_bad_arguments_by_name(tmp_path, capsys, argv, fragment):
    (tmp_path / "empty.h5").touch()
    with pytest.raises(SystemExit) as exc:
        _bench_training().main([a.replace("{tmp}", str(tmp_path)) for a in argv])
    assert exc.value.code == 2 and fragment in capsys.readouterr().err


def test_weight_average_follows_the_exponential_recursion_of_the_trained_weights(run):
    """With ema_decay d the scored weights are e_1 = w_1, e_k = d e_(k-1) + (1 - d) w_k over the weights w_k after
    each optimiser step (a NumPy recursion), and the best state is the average's, not the raw weights."""
    from brainslam_ti.decoders.cnn.train import Trainer

    _, _, feats, _ = run
    d = 0.9
    trainer = Trainer(feats, TINY, dataclasses.replace(FAST, ema_decay=d), total_steps=FAST.steps_per_epoch, seed=2)
    name = "position.2.weight"
    seen = []
    trainer.epoch(on_step=lambda step, mean: seen.append(trainer.model.state_dict()[name].numpy().copy()))
    expected = seen[0]
    for w in seen[1:]:
        expected = d * expected + (1 - d) * w
    np.testing.assert_allclose(trainer.scored.state_dict()[name].numpy(), expected, rtol=1e-5, atol=1e-7)
    np.testing.assert_allclose(trainer.ckpt["best_state"][name].numpy(), expected, rtol=1e-5, atol=1e-7)
    assert not np.allclose(expected, seen[-1])
    with pytest.raises(ValueError, match="ema_decay"):
        TrainConfig(ema_decay=1.0)


def test_a_resumed_run_with_a_weight_average_equals_an_uninterrupted_one(run, tmp_path):
    _, _, feats, _ = run
    cfg = dataclasses.replace(FAST, ema_decay=0.95)
    whole = fit(feats, tmp_path / "whole.pt", TINY, cfg, epochs=2, seed=4, progress=False, threads=ONE)
    fit(feats, tmp_path / "parts.pt", TINY, cfg, epochs=1, seed=4, progress=False, threads=ONE)
    parts = fit(feats, tmp_path / "parts.pt", TINY, cfg, epochs=2, seed=4, progress=False, threads=ONE)
    for key in ("ema_state", "best_state"):
        for k, v in whole[key].items():
            torch.testing.assert_close(parts[key][k], v, rtol=0, atol=0)
    assert [h["val_total"] for h in parts["history"]] == [h["val_total"] for h in whole["history"]]


def test_bench_training_decodes_the_test_part_every_kth_epoch_and_after_the_last(run, tmp_path, monkeypatch):
    """tiny:50 with 10-step epochs is 5 epochs; --eval-every 2 scores after epochs 2 and 4 and the last (5)."""
    bench = _bench_training()
    path, _, feats, _ = run
    monkeypatch.setattr(bench, "compute_features", lambda *a, **k: feats)
    monkeypatch.setitem(bench.RECIPES, "tiny", lambda: (TINY, FAST))
    out = tmp_path / "curves.json"
    assert bench.main(["--session", str(path), "--recipes", "tiny:50", "--eval-every", "2", "--json", str(out)]) == 0
    curve = json.loads(out.read_text())["recipes"]["tiny"]["curve"]
    assert [p["step"] for p in curve] == [20, 40, 50]
