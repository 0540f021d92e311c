"""Neural b_sm(x): a small MLP trained on the group null-bias loss (docs/method.md 8, loss.py), with
PyTorch and Lightning.

``b(x) = b_scalar + MLP((x - mean) / std)``: the last layer starts at zero, so training starts
from the scalar b_sm of the training split. Each training batch is split into groups by
quantile bins of ``n_proj`` random projections of the standardised features (new directions
every step), so every region of feature space is constrained over an epoch; the loss is

    L = (1 / n_groups) sum_g (sum_{i in g} r_i)^2 / sum_{i in g} var_i,   r_i = t_i - b(x_i) s_i

with ``var_i = t_i^2`` (the residual is dominated by shape noise; a fixed estimate keeps L a
quadratic form in b). Groups must hold many galaxies (~1e3): the sum inside the square is what
imposes the unweighted null condition; single-galaxy groups would give ordinary least squares.
Early stopping monitors the same loss on a held-out split, with fixed groups: ``n_val_bins``
quantile bins of each feature in turn (the binned null test of the acceptance criteria); the
best epoch's weights are kept. A boost model whose training split is smaller than one region
that resolves b to ``gbt.AUTO_DELTA_B`` (the trees' smallest leaf, from the noise of the target)
is not trained: it is the scalar b_sm, with the reason in the fit's warning. Training is deterministic for a given ``random_state`` (seeded
generators, ``deterministic=True``); it runs on the GPU when one is present
(``accelerator="auto"``) and leaves no files behind.
"""

from __future__ import annotations

import contextlib
import copy
import logging
import tempfile
import warnings

import numpy as np
import torch

from .base import BoostModel
from .gbt import AUTO_DELTA_B, auto_min_samples_leaf
from .loss import group_null_loss_torch, null_scalar

__all__ = ["NNBoost"]


class BoostNet(torch.nn.Module):
    """b(x) = baseline + MLP(standardised x); standardisation and baseline are buffers, so
    they are saved with the weights."""

    def __init__(self, n_in, hidden):
        super().__init__()
        layers, width = [], n_in
        for h in hidden:
            layers += [torch.nn.Linear(width, h), torch.nn.SiLU()]
            width = h
        last = torch.nn.Linear(width, 1)
        torch.nn.init.zeros_(last.weight)
        torch.nn.init.zeros_(last.bias)
        self.mlp = torch.nn.Sequential(*layers, last)
        self.register_buffer("mean", torch.zeros(n_in))
        self.register_buffer("std", torch.ones(n_in))
        self.register_buffer("baseline", torch.zeros(()))

    def standardise(self, x):
        return (x - self.mean) / self.std

    def forward(self, x):
        return self.baseline + self.mlp(self.standardise(x)).squeeze(-1)


def _quantile_groups(proj, n_bins, shift=None):
    """Group labels of the cells of equal-count quantile bins of each column of ``proj``.

    ``shift`` (one value in [0, 1) per column) moves the bin edges by that fraction of a bin,
    giving ``n_bins + 1`` bins per column (two partial ones at the ends), so that edges drawn
    anew every step fall everywhere and no scale finer than a bin goes unconstrained. Without
    it: ``n_bins`` bins per column. Labels are ``sum_k bin_k * (bins per column)**k``.
    """
    n = proj.shape[0]
    per_column = n_bins if shift is None else n_bins + 1
    groups = torch.zeros(n, dtype=torch.long, device=proj.device)
    ranks = torch.arange(n, device=proj.device, dtype=torch.float64)
    for k in range(proj.shape[1]):
        u = 0.0 if shift is None else float(shift[k])
        b = torch.empty(n, dtype=torch.long, device=proj.device)
        b[torch.argsort(proj[:, k])] = torch.floor(ranks * n_bins / n + u).long()
        groups = groups * per_column + b
    return groups


def random_groups(z, n_proj, n_bins, generator):
    """Group labels from shifted quantile bins (``_quantile_groups``) of ``n_proj`` random
    directions in the standardised feature space ``z`` (n, d): each direction is a random
    feature axis with probability 1/2 (so the one-feature dependences are constrained
    directly), otherwise isotropic. There are ``(n_bins + 1)**n_proj`` labels."""
    d = z.shape[1]
    dirs = torch.randn(d, n_proj, generator=generator)
    axis = torch.randint(d, (n_proj,), generator=generator)
    use_axis = torch.rand(n_proj, generator=generator) < 0.5
    dirs[:, use_axis] = torch.nn.functional.one_hot(axis[use_axis], d).T.to(dirs)
    shift = torch.rand(n_proj, generator=generator)
    return _quantile_groups(z @ dirs.to(z), n_bins, shift)


class _Batches(torch.utils.data.IterableDataset):
    """Whole shuffled batches (x, t, s); a new seeded permutation every epoch."""

    def __init__(self, x, t, s, batch_size, seed):
        self.x, self.t, self.s, self.batch_size = x, t, s, batch_size
        self.generator = torch.Generator().manual_seed(seed)

    def __iter__(self):
        perm = torch.randperm(len(self.x), generator=self.generator)
        n_batches = max(len(perm) // self.batch_size, 1)   # equal-size batches, no stragglers
        for idx in torch.chunk(perm, n_batches):
            yield self.x[idx], self.t[idx], self.s[idx]


def _module(net, cfg, val_groups):
    import lightning.pytorch as pl

    class Module(pl.LightningModule):
        def __init__(self):
            super().__init__()
            self.net = net
            self.generator = torch.Generator().manual_seed(cfg.random_state)
            self.val_groups, self.n_val_groups = val_groups

        def training_step(self, batch, _):
            x, t, s = batch
            r = t - self.net(x) * s
            groups = random_groups(self.net.standardise(x), cfg.n_proj, cfg.n_bins,
                                    self.generator)
            n_groups = (cfg.n_bins + 1) ** cfg.n_proj
            return group_null_loss_torch(r, groups, t * t, n_groups) / n_groups

        def validation_step(self, batch, _):
            x, t, s = batch
            r = t - self.net(x) * s
            k = self.val_groups.shape[1]
            loss = group_null_loss_torch(r.repeat(k), self.val_groups.T.reshape(-1),
                                         (t * t).repeat(k), self.n_val_groups)
            self.log("val_loss", loss / self.n_val_groups, on_epoch=True, batch_size=len(x))

        def configure_optimizers(self):
            opt = torch.optim.AdamW(self.net.parameters(), lr=cfg.learning_rate,
                                    weight_decay=cfg.weight_decay)
            # the group loss is stochastic (new groups every step): lower the step size when
            # the held-out loss stalls, so the fine structure of b(x) can settle
            plateau = torch.optim.lr_scheduler.ReduceLROnPlateau(
                opt, factor=0.3, patience=max(cfg.patience // 4, 1))
            return {"optimizer": opt,
                    "lr_scheduler": {"scheduler": plateau, "monitor": "val_loss"}}
    return Module()


def _keep_best(patience, loss0, state0):
    import lightning.pytorch as pl

    class KeepBest(pl.Callback):
        """Early stopping that keeps the best epoch's weights in memory."""

        def __init__(self, loss0, state0):
            # the initial state (the scalar b_sm) is the one to beat: the model never ends
            # worse than the scalar on the held-out split
            self.best, self.state, self.wait, self.best_epoch = loss0, state0, 0, -1

        def on_validation_epoch_end(self, trainer, module):
            loss = float(trainer.callback_metrics["val_loss"])
            if loss < self.best:
                self.best, self.wait, self.best_epoch = loss, 0, trainer.current_epoch
                self.state = copy.deepcopy(module.net.state_dict())
            else:
                self.wait += 1
                if self.wait >= patience:
                    trainer.should_stop = True
    return KeepBest(loss0, state0)


@contextlib.contextmanager
def _quiet_deterministic(n_threads):
    """Silence Lightning's banners and hints, use ``n_threads`` CPU threads; restore torch's
    determinism and thread settings after."""
    was = torch.are_deterministic_algorithms_enabled()
    threads = torch.get_num_threads()
    torch.set_num_threads(n_threads)
    loggers = [logging.getLogger(n) for n in ("lightning.pytorch", "lightning.fabric")]
    levels = [lg.level for lg in loggers]
    try:
        for lg in loggers:
            lg.setLevel(logging.ERROR)
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", module="lightning")
            warnings.filterwarnings("ignore", message=".*does not have many workers.*")
            yield
    finally:
        for lg, lv in zip(loggers, levels):
            lg.setLevel(lv)
        torch.use_deterministic_algorithms(was)
        torch.set_num_threads(threads)


class NNBoost(BoostModel):
    """b_sm(x) as a small MLP on the group null-bias loss (module docstring; ``BoostModel``
    for fit/predict and the modes).

    Parameters
    ----------
    mode : "data" or "simulation".
    features : feature names (``features.FEATURES``); None = the mode's default.
    hidden : hidden layer widths (SiLU activations: a smooth b).
    learning_rate, weight_decay : AdamW.
    batch_size : rows per step (groups hold about batch_size / (n_bins + 1)**n_proj rows).
    n_proj, n_bins : random projections per step and quantile bins per projection.
    max_epochs, patience : epoch cap and early-stopping patience (epochs without improvement).
    validation_fraction : held-out fraction (seeded split).
    validation_by : None (split rows) or a catalogue column (e.g. ``"field_id"``) whose groups
        go to the validation split whole (``BoostModel.fit``).
    n_val_bins : quantile bins per feature of the held-out monitor (the binned null test).
    random_state : int seed of every random draw.
    accelerator : Lightning accelerator ("auto": GPU if present, else CPU).
    n_threads : torch CPU threads while training. The default 1 is fastest for this small
        network: on a shared 2-core machine 2 threads made a step 5x slower (benchmarks/).

    Learned attributes: ``net_`` (torch module, float32), ``baseline_``, ``best_epoch_`` (-1:
    no epoch beat the initial scalar, which is kept), ``features_``, ``metrics_``,
    ``data_hash_``, ``feature_schema_``, ``domain_``.
    """

    kind = "nn"

    def __init__(self, mode="data", features=None, *, hidden=(32, 32), learning_rate=5e-3,
                 weight_decay=1e-4, batch_size=32768, n_proj=2, n_bins=6, max_epochs=300,
                 patience=40, validation_fraction=0.2, validation_by=None, n_val_bins=20, random_state=0,
                 accelerator="auto", n_threads=1):
        self.mode = mode
        self.features = features
        self.hidden = hidden
        self.learning_rate = learning_rate
        self.weight_decay = weight_decay
        self.batch_size = batch_size
        self.n_proj = n_proj
        self.n_bins = n_bins
        self.max_epochs = max_epochs
        self.patience = patience
        self.validation_fraction = validation_fraction
        self.validation_by = validation_by
        self.n_val_bins = n_val_bins
        self.random_state = random_state
        self.accelerator = accelerator
        self.n_threads = n_threads

    def _fit_features(self, F, y, w, split):
        import lightning.pytorch as pl

        tr, va = split
        t, s = y * w, w
        n_region = auto_min_samples_leaf(t[tr], s[tr])
        if self.schema_features_ and n_region > len(tr):     # boost models only
            return self._scalar_only(F, t, s, tr, n_region)
        with _quiet_deterministic(self.n_threads):
            pl.seed_everything(self.random_state, verbose=False)
            net = BoostNet(F.shape[1], tuple(self.hidden))
            std = F[tr].std(axis=0)
            net.mean.copy_(torch.as_tensor(F[tr].mean(axis=0)))
            net.std.copy_(torch.as_tensor(np.where(std > 0, std, 1.0)))
            net.baseline.fill_(null_scalar(t[tr], s[tr]))
            as_t = lambda a: torch.as_tensor(a, dtype=torch.float32)  # noqa: E731
            x_tr, x_va = as_t(F[tr]), as_t(F[va])
            z_va = net.standardise(x_va)
            val_groups = torch.stack([_quantile_groups(z_va[:, [j]], self.n_val_bins)
                                      + j * self.n_val_bins for j in range(F.shape[1])], dim=1)
            n_val_groups = F.shape[1] * self.n_val_bins
            module = _module(net, self, (val_groups, n_val_groups))
            with torch.no_grad():
                t_va, s_va = as_t(t[va]), as_t(s[va])
                r0 = t_va - net(x_va) * s_va
                k = val_groups.shape[1]
                loss0 = float(group_null_loss_torch(r0.repeat(k), val_groups.T.reshape(-1),
                                                    (t_va * t_va).repeat(k), n_val_groups)
                              / n_val_groups)
            best = _keep_best(self.patience, loss0, copy.deepcopy(net.state_dict()))
            train = torch.utils.data.DataLoader(
                _Batches(x_tr, as_t(t[tr]), as_t(s[tr]), self.batch_size, self.random_state),
                batch_size=None)
            val = torch.utils.data.DataLoader([(x_va, t_va, s_va)], batch_size=None)
            with tempfile.TemporaryDirectory() as tmp:
                trainer = pl.Trainer(
                    max_epochs=self.max_epochs, accelerator=self.accelerator, devices=1,
                    deterministic=True, logger=False, enable_checkpointing=False,
                    enable_progress_bar=False, enable_model_summary=False,
                    num_sanity_val_steps=0, callbacks=[best], default_root_dir=tmp)
                trainer.fit(module, train, val)
        net.load_state_dict(best.state)
        if best.best_epoch < 0:       # no epoch beat the start: the scalar b_sm of all rows
            net.baseline.fill_(null_scalar(t, s))
        self.net_ = net.cpu().eval()
        self.baseline_ = float(net.baseline)
        self.best_epoch_ = best.best_epoch
        self.n_epochs_ = trainer.current_epoch
        return {"budget": int(self.max_epochs), "stopped_at": best.best_epoch + 1,
                "run": int(trainer.current_epoch), "unit": "epochs"}

    def _scalar_only(self, F, t, s, tr, n_region):
        """The scalar b_sm of all rows, without training, for a training split smaller than one
        region that resolves b to ``gbt.AUTO_DELTA_B`` (the trees' smallest leaf): in
        cross-validation by fields the network did no better than the scalar there, and better
        from the size where this rule lets it train (models/README.md, "Defaults"). A generic
        regressor (unnamed features) always trains."""
        net = BoostNet(F.shape[1], tuple(self.hidden))
        std = F[tr].std(axis=0)
        net.mean.copy_(torch.as_tensor(F[tr].mean(axis=0)))
        net.std.copy_(torch.as_tensor(np.where(std > 0, std, 1.0)))
        net.baseline.fill_(null_scalar(t, s))
        self.net_ = net.eval()
        self.baseline_ = float(net.baseline)
        self.best_epoch_ = -1
        self.n_epochs_ = 0
        return {"budget": int(self.max_epochs), "stopped_at": 0, "run": 0, "unit": "epochs",
                "reason": f"a region resolving b to {AUTO_DELTA_B:g} needs {n_region} rows and "
                          f"the training split has {len(tr)}: the catalogue is too small to "
                          "learn b(x) from"}

    def _predict_features(self, F):
        with torch.no_grad():
            return self.net_(torch.as_tensor(F, dtype=torch.float32)).double().numpy()
