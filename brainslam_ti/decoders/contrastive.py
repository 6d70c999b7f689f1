"""A small time-contrastive encoder: an embedding of a session's own LFP features fitted without labels.

Moments close in time are pulled together and moments far apart pushed away (InfoNCE): for a batch of
anchors a, the positive of each is a moment at most `positive_s` away, the other anchors' positives are its
negatives; similarity is the cosine of the embeddings over `temperature`. What varies slowly in the LFP
(the place-cell population as the rat moves, the running state) is what the embedding keeps; fast noise is
what it drops. Our own few-line encoder (an MLP in torch), not CEBRA.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import nn


@dataclass(frozen=True)
class ContrastiveConfig:
    """dim: embedding size; hidden: hidden units; positive_s: a positive lies within this (s) of its anchor
    (default 1 s: under 30 cm at the rat's running speed); temperature: InfoNCE temperature; steps, batch,
    lr: Adam optimisation (default 1500 steps of 512 anchors, ~15 s on 2 cores); seed: initialisation and
    sampling."""

    dim: int = 32
    hidden: int = 128
    positive_s: float = 1.0
    temperature: float = 0.1
    steps: int = 1500
    batch: int = 512
    lr: float = 1e-3
    seed: int = 0


def fit_time_contrastive(x: np.ndarray, step_s: float, cfg: ContrastiveConfig = ContrastiveConfig()) -> np.ndarray:
    """(N, cfg.dim) float32 embedding of the (N, D) time series x (evenly spaced by step_s s), fitted on x."""
    x = np.asarray(x, dtype=np.float32)
    n = len(x)
    reach = max(int(round(cfg.positive_s / step_s)), 1)
    if n <= 2 * reach:
        raise ValueError(f"time-contrastive fit needs more than {2 * reach} steps, got {n}")
    gen = torch.Generator().manual_seed(cfg.seed)
    torch.manual_seed(cfg.seed)
    net = nn.Sequential(nn.Linear(x.shape[1], cfg.hidden), nn.ELU(), nn.Linear(cfg.hidden, cfg.hidden), nn.ELU(),
                        nn.Linear(cfg.hidden, cfg.dim))
    opt = torch.optim.Adam(net.parameters(), lr=cfg.lr)
    data = torch.from_numpy(x)
    labels = torch.arange(cfg.batch)
    for _ in range(cfg.steps):
        anchor = torch.randint(reach, n - reach, (cfg.batch,), generator=gen)
        shift = torch.randint(1, reach + 1, (cfg.batch,), generator=gen) * (2 * torch.randint(0, 2, (cfg.batch,), generator=gen) - 1)
        za = nn.functional.normalize(net(data[anchor]), dim=1)
        zp = nn.functional.normalize(net(data[anchor + shift]), dim=1)
        loss = nn.functional.cross_entropy(za @ zp.T / cfg.temperature, labels)
        opt.zero_grad()
        loss.backward()
        opt.step()
    with torch.no_grad():
        return net(data).numpy()
