"""The STL trust model f_θ: ψ -> trust in [-1, 1], learnt from level ratings and pairwise preferences.

Two steps, as in the paper (Pang, Huang & Liu, "Synthesized Trust Learning"):

- task a, :meth:`STLModel.fit_levels`: regression of f_θ(ψ) onto the rated levels (MSE);
- task b, :meth:`STLModel.fit_preferences`: cross-entropy of softmax(f_θ(ψp), f_θ(ψq)) against the
  operator's choice, plus λ·L2 of f_θ to the task-a model's outputs on the same ψ (learning without
  forgetting).

``method="paper"`` is that formulation (features as measured, β = 1, one network, λ = 1). The other
preset, ``"improved"`` (the default, chosen by the benchmark; see trust_monitor/README.md), changes what
the notes point to: features scaled from the feasible box to [-1, 1], a learnt preference temperature β
(P(p≻q) = σ(β(f_p − f_q)), which lifts the σ(2) cap of softmax over values in [-1, 1]), a stronger
anchor λ = 10, and an ensemble of five networks whose spread is the model's uncertainty. Joint training
on both feedback types (``preferences="joint"``) with those losses summed is worse, and bootstrapped
members did worse while tuning. Every option can be set alone: ``STLModel("paper", scaling="box")``.

**Joint likelihoods** (``likelihood``, with ``preferences="joint"``): one latent f, every answer by
its own likelihood, ratings and pairs trained together, no anchor:

- ``"gaussian"`` (preset ``"joint"``, `train --method joint`): a rating is f + N(0, s²), so task
  a is the same MSE fit as ``"improved"``; a pair is Thurstone, P(p≻q) = ε/2 + (1 − ε) Φ((f_p −
  f_q)/(√2 σ)) with σ learnt and ε = ``lapse``. The joint loss is the negative log-likelihood
  Σ (f − y)²/(2 s²) + Σ pair NLL with s² each member's task-a mean squared residual: a pair then weighs
  about 2 s² (0.06-0.11 for the benchmark's operators) of a rating's squared error, where the naive
  sum of the two means gave 40 pairs as much weight as 60 ratings (why it lost);
- ``"ordinal"`` (preset ``"ordinal"``): Chu & Ghahramani 2005, ordinal-probit ratings P(k) = Φ((t_k −
  f)/σ) − Φ((t_{k−1} − f)/σ) with four learnt thresholds t and the same σ in the Thurstone pairs; f is
  mapped onto the level scale piecewise linearly (t_k -> the level boundary k), so predict_level is
  the level whose learnt interval holds f. On 60 ratings it overfits (σ shrinks): 6 points below the
  MSE fit on ratings alone, so it is an option, not a default.

**The band** (:meth:`STLModel.predict_band`), both presets: ``band_members`` (10) extra networks, each
trained on a Poisson(1) bootstrap resample of the ratings and pairs, beside the members whose mean is
the prediction. They are a separate network with its own random generator, trained in the same loop,
so the prediction is bit-identical to a model without them. For ψ the half-width is

    h(ψ) = q · (s(ψ) + c0) + κ · d(ψ)

- s(ψ): RMS deviation of the band members from the predicted trust;
- d(ψ): distance, in box units ([-1, 1] per feature), to the nearest rated ψ task a saw;
- κ = ``band_distance`` (0.25 trust per box unit): far from anything rated the band widens even where
  the members agree (they share one architecture and extrapolate alike);
- q: split-conformal quantile of the out-of-bag scores (|rating − OOB prediction| − κ·d_loo) / (s_oob + c0)
  over the ratings, at ``band_coverage`` (0.8); d_loo is the distance to the nearest *other* rating.
  Too few out-of-bag ratings for that quantile (fewer than 4 at 0.8) give q = ∞, the whole range.

The band is calibrated against the ratings, which carry the operator's noise and the 0.5 step of the
levels, so it covers the noiseless trust more often than ``band_coverage``. κ, c0 and the coverage were
chosen on seeds that ``trust-monitor bench uncertainty`` does not use; its figures are in the README.

The ensemble is one batched network (member weights stacked on a leading axis), so E members train in
about the time of one. Importing this module sets torch to one intra-op thread, process-wide and once:
networks this small run fastest on one thread, and setting it per call flipped a global under other
threads.
"""
from __future__ import annotations

import hashlib
import io
import math
import os
import pickle
import tempfile
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Sequence

import numpy as np
import torch

from trust_monitor.features import REGISTRY, ROBOT_SET, FeatureSet, feature_box, to_box_unit
from trust_monitor.levels import BOUNDARIES, level_index, nearest_level

FORMAT = "stl-model/2"
OLD_FORMATS = ("stl-model/1",)  # no feature-set version: refused, see STLModel.load

torch.set_num_threads(1)  # once, process-wide: see the module docstring
SIGMA0 = 0.15  # the Thurstone / ordinal likelihood's starting noise, mid-range of careful to sloppy raters


@dataclass(frozen=True)
class ModelConfig:
    """Every training choice of an STLModel; the presets below name the two that are benchmarked."""

    hidden: tuple[int, ...] = (32, 32)
    scaling: str = "box"  # "none": raw ψ; "box": feasible box -> [-1, 1]; "standard": z-score on the ratings
    ensemble: int = 1  # members; their spread is uncertainty()
    bootstrap: bool = False  # each member sees Poisson(1)-weighted data
    temperature: str = "fixed"  # "fixed": β stays at `beta`; "learned": β starts at `beta` and is trained
    beta: float = 1.0  # P(p≻q) = σ(β (f_p − f_q)); β = 1 is the paper's softmax(f_p, f_q)
    preferences: str = "sequential"  # "sequential": task b with the λ anchor; "joint": ratings + pairs
    # "mse": levels regressed, pairs σ(β Δf); "gaussian": the same regression read as ratings ~ N(f, s²),
    # pairs Thurstone with a learnt σ; "ordinal": ordinal-probit ratings with learnt thresholds and
    # Thurstone pairs sharing one learnt σ (Chu & Ghahramani 2005). See the module docstring.
    likelihood: str = "mse"
    lapse: float = 0.0  # Thurstone pairs: P(p≻q) = lapse/2 + (1 − lapse) Φ(Δf / (√2 σ)); > 0: careless answers
    lam: float = 1.0  # weight of the L2 anchor to the task-a outputs (sequential task b)
    # Not in the paper; tuned once on seeds the benchmark does not use, shared by both presets.
    epochs_levels: int = 300
    epochs_preferences: int = 200
    lr: float = 0.01
    weight_decay: float = 3e-3
    # The band (predict_band); see the module docstring. Tuned on seeds the uncertainty bench does not use.
    band_members: int = 10  # bootstrap networks beside the prediction's; 0: no band
    band_coverage: float = 0.8  # conformal level, against the ratings
    band_distance: float = 0.25  # κ, trust per box unit of distance to the nearest rating
    band_floor: float = 0.02  # c0, added to the members' spread

    def __post_init__(self) -> None:
        for name, value, allowed in (("scaling", self.scaling, ("none", "box", "standard")),
                                     ("temperature", self.temperature, ("fixed", "learned")),
                                     ("preferences", self.preferences, ("sequential", "joint")),
                                     ("likelihood", self.likelihood, ("mse", "ordinal", "gaussian"))):
            if value not in allowed:
                raise ValueError(f"{name} must be one of {allowed}, got {value!r}")
        if self.ensemble < 1 or not self.hidden or self.lam < 0 or self.beta <= 0 or not 0 <= self.lapse < 1:
            raise ValueError("ensemble must be >= 1, hidden non-empty, lam >= 0, beta > 0, lapse in [0, 1)")
        if (self.band_members < 0 or not 0 < self.band_coverage < 1 or self.band_distance < 0
                or self.band_floor <= 0):
            raise ValueError("band_members must be >= 0, band_coverage in (0, 1), band_distance >= 0, "
                             "band_floor > 0")


PRESETS: dict[str, ModelConfig] = {
    "paper": ModelConfig(scaling="none", ensemble=1, temperature="fixed", preferences="sequential"),
    # β starts where rating noise σ ≈ 0.15 puts a Thurstone operator: Φ(Δ/(√2 σ)) ≈ σ(5 Δ)
    "improved": ModelConfig(scaling="box", ensemble=5, temperature="learned", beta=5.0, lam=10.0),
    # "improved" on ratings alone; pairs join the ratings in one likelihood (Gaussian ratings, Thurstone
    # pairs) instead of the anchored task b: the preference benchmark's best arm (trust_monitor/README.md)
    "joint": ModelConfig(scaling="box", ensemble=5, likelihood="gaussian", preferences="joint"),
    # Chu & Ghahramani: ordinal-probit ratings with learnt thresholds; benchmarked, overfits 60 ratings
    "ordinal": ModelConfig(scaling="box", ensemble=5, likelihood="ordinal", preferences="joint"),
}
DEFAULT_METHOD = "improved"
# What the teaching loop (`study`, `train`, `live --retrain`) fits an operator's answers with. On ratings
# alone it is the same fit as "improved"; with pairs it is the preference benchmark's best arm
# (`trust-monitor bench study --part pairs`). DEFAULT_METHOD stays "improved": the paper benchmark's
# tables and the bundled model were measured and trained with it.
TEACHING_METHOD = "joint"


@dataclass(frozen=True)
class Scaling:
    """ψ -> (ψ - center) / scale, fixed when task a is fitted and stored with the model."""

    center: np.ndarray  # (F,)
    scale: np.ndarray  # (F,)

    @classmethod
    def fit(cls, kind: str, psi: np.ndarray, features: Sequence[str]) -> "Scaling":
        if kind == "none":
            return cls(np.zeros(psi.shape[1]), np.ones(psi.shape[1]))
        if kind == "box":
            low, high = feature_box(features)
            return cls((low + high) / 2, (high - low) / 2)
        std = psi.std(axis=0)
        return cls(psi.mean(axis=0), np.where(std > 1e-9, std, 1.0))

    def scaled(self, psi: np.ndarray) -> np.ndarray:
        """psi (N, F) -> (N, F) float32, the networks' input."""
        return ((psi - self.center) / self.scale).astype(np.float32)

    def apply(self, psi: np.ndarray) -> torch.Tensor:
        return torch.as_tensor(self.scaled(psi))


class EnsembleMLP(torch.nn.Module):
    """E independent MLPs F -> hidden... -> 1 (tanh), evaluated together: (N, F) -> (E, N) in [-1, 1].

    ``likelihood`` (ModelConfig's): "gaussian" and "ordinal" members also learn a noise σ
    (:meth:`sigma`); "ordinal" ones make the output a latent f and learn four increasing rating
    thresholds (:meth:`thresholds`), and :meth:`trust` maps f onto the level scale so that each learnt
    threshold lands on its level boundary."""

    def __init__(self, n_in: int, hidden: Sequence[int], members: int, beta: float,
                 generator: torch.Generator, likelihood: str = "mse"):
        super().__init__()
        self.likelihood = likelihood
        sizes = [n_in, *hidden, 1]
        self.weights = torch.nn.ParameterList()
        self.biases = torch.nn.ParameterList()
        for a, b in zip(sizes[:-1], sizes[1:]):
            bound = 1.0 / np.sqrt(a)  # the nn.Linear default
            self.weights.append(torch.nn.Parameter((torch.rand(members, a, b, generator=generator) * 2 - 1) * bound))
            self.biases.append(torch.nn.Parameter((torch.rand(members, 1, b, generator=generator) * 2 - 1) * bound))
        # log β of softmax(β f_p, β f_q); trained only when the temperature is learnt
        self.log_beta = torch.nn.Parameter(torch.full((members, 1), float(np.log(beta))))
        if self.ordinal:  # the first threshold, then softplus gaps (increasing); they start at the boundaries
            gaps = np.diff(BOUNDARIES)
            start = np.concatenate([BOUNDARIES[:1], np.log(np.expm1(gaps))])
            self.cut_params = torch.nn.Parameter(torch.tensor(start, dtype=torch.float32).repeat(members, 1))
        if self.thurstone:
            self.log_sigma = torch.nn.Parameter(torch.full((members, 1), float(np.log(SIGMA0))))

    @property
    def ordinal(self) -> bool:
        return self.likelihood == "ordinal"

    @property
    def thurstone(self) -> bool:
        """Pairs by a Thurstone likelihood with a learnt σ (not σ(β Δf))."""
        return self.likelihood != "mse"

    def likelihood_parameters(self) -> list[torch.nn.Parameter]:
        """The thresholds and σ of the likelihood (trained without weight decay); [] for "mse"."""
        return [p for p in (getattr(self, "cut_params", None), getattr(self, "log_sigma", None)) if p is not None]

    def thresholds(self) -> torch.Tensor:
        """(E, 4) each member's increasing rating thresholds on the latent scale."""
        first, gaps = self.cut_params[:, :1], torch.nn.functional.softplus(self.cut_params[:, 1:])
        return torch.cat([first, first + gaps.cumsum(dim=1)], dim=1)

    def sigma(self) -> torch.Tensor:
        """(E, 1) each member's noise σ of the latent, shared by ratings and pairs."""
        return self.log_sigma.exp()

    def trust(self, f: torch.Tensor) -> torch.Tensor:
        """(E, N) outputs -> (E, N) trust on the level scale: f itself, or for an ordinal net the
        piecewise-linear map through (threshold k -> BOUNDARIES[k]), the ends of [-1, 1] at ±1 (or a
        quarter beyond the outer thresholds), so that nearest_level gives the level whose learnt
        interval holds f."""
        if not self.ordinal:
            return f
        cuts = self.thresholds()
        knots = torch.cat([torch.minimum(cuts[:, :1] - 0.25, torch.tensor(-1.0)), cuts,
                           torch.maximum(cuts[:, -1:] + 0.25, torch.tensor(1.0))], dim=1)  # (E, 6)
        values = torch.tensor([-1.0, *BOUNDARIES, 1.0], dtype=f.dtype)
        k = torch.searchsorted(knots.contiguous(), f.contiguous()).clamp(1, knots.shape[1] - 1)
        x0, x1 = knots.gather(1, k - 1), knots.gather(1, k)
        share = ((f - x0) / (x1 - x0)).clamp(0.0, 1.0)
        return values[k - 1] + share * (values[k] - values[k - 1])

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h = x.expand(self.log_beta.shape[0], *x.shape)
        for w, b in zip(self.weights, self.biases):
            h = torch.baddbmm(b, h, w)
            h = torch.tanh(h)  # hidden layers and the [-1, 1] output alike
        return h.squeeze(-1)

    def evaluate(self, x: np.ndarray) -> np.ndarray:
        """x (N, F) float32 -> (E, N) trust on the level scale (``trust(forward(x))``) without autograd:
        in numpy on views of the parameters. Scoring calls it once a hop on a few dozen rows, where
        torch's per-operation overhead was most of the model's time (3x); an ordinal net's map through
        its thresholds stays in torch."""
        if self.ordinal:
            with torch.no_grad():
                return self.trust(self(torch.as_tensor(x))).numpy()
        h = np.broadcast_to(x, (self.log_beta.shape[0], *x.shape))
        for w, b in zip(self.weights, self.biases):
            h = np.tanh(h @ w.detach().numpy() + b.detach().numpy())
        return h[..., 0]


@dataclass
class _Ratings:
    psi: np.ndarray  # (N, F)
    levels: np.ndarray  # (N,)


@dataclass
class _Band:
    """What predict_band needs beyond the network: the rated ψ in box units and the calibration."""

    rated_box: np.ndarray  # (N, F) the ratings task a saw, in box units
    in_bag: np.ndarray  # (B, N) each band member's Poisson weight of each rating (0: out of bag)
    q: float  # the conformal multiplier (inf: too few out-of-bag ratings to calibrate)


def custom_feature_set(names: Sequence[str]) -> FeatureSet:
    """The FeatureSet a model gets from ``features=names`` alone: ``custom:a,b,c`` version 1.

    Pass ``feature_set=FeatureSet(name, version, names)`` instead to version a definition of your own.
    """
    return FeatureSet("custom:" + ",".join(names), 1, tuple(names))


class STLModel:
    """Trust model over ψ rows of a named, versioned feature set. See the module docstring.

    >>> m = STLModel(seed=0)                       # method="improved"; method="paper" for the paper
    >>> m.fit_levels(psi, levels)                  # (N, F), (N,) levels in {-1, -.5, 0, .5, 1}
    >>> m.fit_preferences(psi_p, psi_q, prefer_p)  # (M, F), (M, F), (M,) bool: p preferred
    >>> m.predict(psi), m.predict_level(psi), m.predict_band(psi)

    ``feature_set`` (default ``ROBOT_SET``, per-robot windows) names the columns of ψ and the version
    of their definitions; ``features=names`` alone makes :func:`custom_feature_set` of them. Scoring
    calls :meth:`check_feature_set` with the set its windows were computed with. Every call that takes
    ψ may pass ``feature_names=`` and is refused if they differ from the model's.
    """

    def __init__(self, method: str = DEFAULT_METHOD, *, seed: int = 0, feature_set: FeatureSet | None = None,
                 features: Sequence[str] | None = None, **options):
        if method not in PRESETS:
            raise ValueError(f"method must be one of {sorted(PRESETS)}, got {method!r}")
        if feature_set is None:
            feature_set = ROBOT_SET if features is None else custom_feature_set(features)
        elif features is not None and tuple(features) != feature_set.features:
            raise ValueError(f"features {tuple(features)} differ from feature set {feature_set.id}'s "
                             f"{feature_set.features}")
        unknown = [n for n in feature_set.features if n not in REGISTRY]
        if unknown:
            raise ValueError(f"unknown feature(s) {unknown}: register them with register_feature first")
        self.method = method
        self.config = replace(PRESETS[method], **options)
        self.seed = seed
        self.feature_set = feature_set
        self.scaling: Scaling | None = None
        self._net: EnsembleMLP | None = None  # the prediction's members
        self._band_net: EnsembleMLP | None = None  # the band's bootstrap members (None: band_members=0)
        self._ratings: _Ratings | None = None
        self._band: _Band | None = None
        self._generator = torch.Generator().manual_seed(seed)
        # the band members' own stream, so that the prediction's members train exactly as without them
        self._band_generator = torch.Generator().manual_seed(
            int(np.random.SeedSequence([seed, 1]).generate_state(1)[0]))

    @property
    def features(self) -> tuple[str, ...]:
        return self.feature_set.features

    def check_feature_set(self, feature_set: FeatureSet) -> None:
        """Refuse ψ computed with another feature set (a changed definition makes the labels wrong)."""
        if feature_set != self.feature_set:
            extra = "" if feature_set.id != self.feature_set.id else (
                f" (features {feature_set.features} vs {self.features})")
            raise ValueError(f"model trained on features {self.feature_set.id}; these windows are "
                             f"{feature_set.id}{extra}")

    # ------------------------------------------------------------------ training

    def fit_levels(self, psi, levels, *, feature_names: Sequence[str] | None = None) -> "STLModel":
        """Task a: fit f_θ(ψ) to rated levels from a fresh network. psi (N, F), levels (N,)."""
        psi = self._check_psi(psi, feature_names)
        levels = np.asarray(levels, dtype=float).reshape(-1)
        if len(levels) != len(psi) or len(psi) == 0:
            raise ValueError(f"need as many levels as psi rows (>0), got {len(levels)} and {len(psi)}")
        level_index(levels)  # refuses values that are not levels
        cfg = self.config
        self.scaling = Scaling.fit(cfg.scaling, psi, self.features)
        self._net = self._new_net(cfg.ensemble, self._generator)
        self._band_net = self._new_net(cfg.band_members, self._band_generator) if cfg.band_members else None
        self._ratings = _Ratings(psi, levels)
        x, y = self.scaling.apply(psi), torch.as_tensor(levels, dtype=torch.float32)
        w = self._sample_weights(len(psi))
        w_band = self._band_weights(len(psi))
        self._band = _Band(to_box_unit(psi, self.features), w_band.numpy(), math.inf)
        if cfg.likelihood == "ordinal":
            rated = torch.as_tensor(level_index(levels))
            level_loss = lambda net, w: _mean(_rating_nll(net, net(x), rated), w)  # noqa: E731
        else:
            level_loss = lambda net, w: _level_loss(net(x), y, w)  # noqa: E731
        self._train(cfg.epochs_levels, level_loss, (w, w_band), train_beta=False)
        self._calibrate_band()
        return self

    def fit_preferences(self, psi_p, psi_q, prefer_p, *,
                        feature_names: Sequence[str] | None = None) -> "STLModel":
        """Task b: learn pairwise preferences, continuing from the current model.

        psi_p, psi_q (M, F); prefer_p (M,) bool, True where the operator preferred p over q.
        """
        if self._net is None:
            raise RuntimeError("fit_levels first: task b continues from the task-a model")
        psi_p = self._check_psi(psi_p, feature_names)
        psi_q = self._check_psi(psi_q, feature_names)
        prefer = np.asarray(prefer_p).reshape(-1)
        if not (len(psi_p) == len(psi_q) == len(prefer)) or len(prefer) == 0:
            raise ValueError(f"psi_p, psi_q and prefer_p need the same length (>0), got "
                             f"{len(psi_p)}, {len(psi_q)}, {len(prefer)}")
        xp, xq = self.scaling.apply(psi_p), self.scaling.apply(psi_q)
        target = torch.as_tensor(prefer.astype(bool), dtype=torch.float32)
        weights = (self._sample_weights(len(prefer)), self._band_weights(len(prefer)))
        cfg = self.config
        ordinal, thurstone = cfg.likelihood == "ordinal", cfg.likelihood != "mse"
        learn_beta = cfg.temperature == "learned" and not thurstone  # a Thurstone likelihood's scale is σ

        def pair_loss(net, wp, fp, fq):
            if thurstone:
                return _mean(_thurstone_nll(net, fp, fq, target, cfg.lapse), wp)
            return _preference_loss(net, xp, xq, target, wp, fp, fq)

        if cfg.preferences == "joint":
            x, y = self.scaling.apply(self._ratings.psi), torch.as_tensor(self._ratings.levels, dtype=torch.float32)
            rated = torch.as_tensor(level_index(self._ratings.levels))
            # the band members keep task a's weights of the ratings: out of bag stays out of bag
            rating_weights = {id(self._net): self._sample_weights(len(y)),
                              id(self._band_net): torch.as_tensor(self._band.in_bag)}
            with torch.no_grad():  # "gaussian": each member's rating noise s² (E,), its task-a mean squared residual
                noise = {id(net): ((rating_weights[id(net)] * (net(x) - y) ** 2).sum(dim=1)
                                   / rating_weights[id(net)].sum(dim=1).clamp(min=1)) for net in self._nets()}

            def loss(net, wp):
                wr, fp, fq = rating_weights[id(net)], net(xp), net(xq)
                if not thurstone:
                    return _level_loss(net(x), y, wr) + pair_loss(net, wp, fp, fq)
                pairs = (wp * _thurstone_nll(net, fp, fq, target, cfg.lapse)).sum(dim=1)
                if ordinal:  # one likelihood over every answer: each rating and each pair counts once
                    nll = (wr * _rating_nll(net, net(x), rated)).sum(dim=1) + pairs
                    return (nll / (wr.sum(dim=1) + wp.sum(dim=1)).clamp(min=1)).sum()
                # "gaussian": ratings ~ N(f, s²), so the log-likelihood is Σ (f − y)²/(2 s²) + Σ pair NLL;
                # times 2 s² / N, so that its ratings' part is task a's loss and weight decay means the same
                total = (wr * (net(x) - y) ** 2).sum(dim=1) + 2 * noise[id(net)] * pairs
                return (total / wr.sum(dim=1).clamp(min=1)).sum()
        else:
            with torch.no_grad():
                anchors = {id(net): (net(xp), net(xq)) for net in self._nets()}
            lam = self.config.lam

            def loss(net, wp):
                fp, fq = net(xp), net(xq)
                anchor_p, anchor_q = anchors[id(net)]
                keep = ((fp - anchor_p) ** 2 + (fq - anchor_q) ** 2).mean(dim=1).sum()
                return pair_loss(net, wp, fp, fq) + lam * keep
        self._train(self.config.epochs_preferences, loss, weights, train_beta=learn_beta)
        self._calibrate_band()
        return self

    def _new_net(self, members: int, generator: torch.Generator) -> EnsembleMLP:
        cfg = self.config
        return EnsembleMLP(len(self.features), cfg.hidden, members, cfg.beta, generator,
                           likelihood=cfg.likelihood)

    def _nets(self) -> list[EnsembleMLP]:
        return [self._net] if self._band_net is None else [self._net, self._band_net]

    def _sample_weights(self, n: int) -> torch.Tensor:
        """(E, n) the prediction's members' sample weights: Poisson(1) bootstrap, or all ones."""
        shape = (self.config.ensemble, n)
        if not self.config.bootstrap or self.config.ensemble == 1:
            return torch.ones(shape)
        return torch.poisson(torch.ones(shape), generator=self._generator)

    def _band_weights(self, n: int) -> torch.Tensor:
        """(B, n) the band members' Poisson(1) bootstrap weights, from the band's own generator."""
        return torch.poisson(torch.ones(self.config.band_members, n), generator=self._band_generator)

    def _train(self, epochs: int, loss_fn, weights: tuple[torch.Tensor, torch.Tensor], *,
               train_beta: bool) -> None:
        """Full-batch Adam on loss_fn(net, weights) summed over the prediction's and the band's nets.

        The nets share no parameter and Adam updates each tensor on its own, so the prediction's
        members come out exactly as they would without the band."""
        nets = self._nets()
        for net in nets:
            net.log_beta.requires_grad_(train_beta)
        free = [p for net in nets for p in net.likelihood_parameters()]
        params = [p for net in nets for p in net.parameters() if p.requires_grad and all(p is not f for f in free)]
        groups = [{"params": params}] + ([{"params": free, "weight_decay": 0.0}] if free else [])
        opt = torch.optim.Adam(groups, lr=self.config.lr, weight_decay=self.config.weight_decay)
        for _ in range(epochs):
            opt.zero_grad(set_to_none=True)
            sum(loss_fn(net, w) for net, w in zip(nets, weights)).backward()
            opt.step()

    def _calibrate_band(self) -> None:
        """q: the conformal quantile of the ratings' out-of-bag scores (see the module docstring)."""
        cfg, band = self.config, self._band
        if self._band_net is None:
            return
        trust, extra = self._forward(self._ratings.psi)  # (N,), (B, N)
        out = band.in_bag == 0  # (B, N)
        n_out = out.sum(axis=0)
        gap = np.sqrt(((band.rated_box[:, None] - band.rated_box[None]) ** 2).sum(-1))
        np.fill_diagonal(gap, np.inf)
        d_loo = gap.min(axis=1)  # inf for a single rating
        ok = (n_out > 0) & np.isfinite(d_loo)
        n = int(ok.sum())
        rank = math.ceil(cfg.band_coverage * (n + 1))  # the split-conformal order statistic
        if rank > n:
            band.q = math.inf
            return
        oob = (extra * out).sum(axis=0)[ok] / n_out[ok]
        spread = np.sqrt((((extra[:, ok] - trust[ok]) ** 2) * out[:, ok]).sum(axis=0) / n_out[ok])
        residual = np.abs(self._ratings.levels[ok] - oob)
        score = (residual - cfg.band_distance * d_loo[ok]) / (spread + cfg.band_floor)
        band.q = max(float(np.sort(score)[rank - 1]), 0.0)

    # ------------------------------------------------------------------ prediction

    def _forward(self, psi: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
        """psi (N, F), checked -> (the prediction (N,), the band members' trust (B, N) or None)."""
        x = self.scaling.scaled(psi)
        trust = self._net.evaluate(x).astype(float).mean(axis=0)
        extra = None if self._band_net is None else self._band_net.evaluate(x).astype(float)
        return trust, extra

    def _require_fitted(self, *, band: bool = False) -> None:
        if self._net is None:
            raise RuntimeError("the model is not fitted: call fit_levels first")
        if band and self._band_net is None:
            raise RuntimeError("this model has no band members (band_members=0): retrain it with some")

    def predict(self, psi, *, feature_names: Sequence[str] | None = None) -> np.ndarray:
        """psi (N, F) -> (N,) trust in [-1, 1] (the ensemble mean)."""
        return self.predict_members(psi, feature_names=feature_names).mean(axis=0)

    def predict_members(self, psi, *, feature_names: Sequence[str] | None = None) -> np.ndarray:
        """psi (N, F) -> (E, N) each member's trust; their mean is :meth:`predict`."""
        self._require_fitted()
        return self._net.evaluate(self.scaling.scaled(self._check_psi(psi, feature_names))).astype(float)

    def predict_level(self, psi, *, feature_names: Sequence[str] | None = None) -> np.ndarray:
        """psi (N, F) -> (N,) the nearest trust level of the prediction."""
        return nearest_level(self.predict(psi, feature_names=feature_names))

    def predict_band(self, psi, *, feature_names: Sequence[str] | None = None
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """psi (N, F) -> (trust, lower, upper), each (N,), -1 <= lower <= trust <= upper <= 1.

        trust is :meth:`predict`; the band is trust ± h(ψ) clipped to [-1, 1] (module docstring).
        One pass over all rows: call it once per hop with every robot's ψ.
        """
        self._require_fitted(band=True)
        trust, half = self._band_parts(self._check_psi(psi, feature_names))
        return trust, np.maximum(trust - half, -1.0), np.minimum(trust + half, 1.0)

    def band_half_width(self, psi, *, feature_names: Sequence[str] | None = None) -> np.ndarray:
        """psi (N, F) -> (N,) h(ψ) before clipping: the band is trust ± h within [-1, 1]. Ranks
        uncertainty also where the clipped band is already the whole range; inf when uncalibrated."""
        self._require_fitted(band=True)
        return self._band_parts(self._check_psi(psi, feature_names))[1]

    def _band_parts(self, psi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """psi (N, F), checked -> (trust (N,), h (N,)), one pass of both networks."""
        trust, extra = self._forward(psi)
        cfg = self.config
        spread = np.sqrt(((extra - trust) ** 2).mean(axis=0))
        return trust, self._band.q * (spread + cfg.band_floor) + cfg.band_distance * self._rated_distance(psi)

    def rated_distance(self, psi, *, feature_names: Sequence[str] | None = None) -> np.ndarray:
        """psi (N, F) -> (N,) distance in box units to the nearest ψ rated in task a (the band's d)."""
        self._require_fitted()
        return self._rated_distance(self._check_psi(psi, feature_names))

    def _rated_distance(self, psi: np.ndarray) -> np.ndarray:
        rated = self._band.rated_box
        z = to_box_unit(psi, self.features)
        # |z|² + |r|² − 2 z·r: (N, N_rated) without an (N, N_rated, F) temporary
        sq = (z**2).sum(1)[:, None] + (rated**2).sum(1)[None] - 2 * z @ rated.T
        return np.sqrt(np.maximum(sq.min(axis=1), 0.0))

    def uncertainty(self, psi, *, feature_names: Sequence[str] | None = None) -> np.ndarray:
        """psi (N, F) -> (N,) spread (std) of the prediction's members; 0 for a single network.

        Not calibrated (see :meth:`predict_band`); active learning ranks candidates by it."""
        return self.predict_members(psi, feature_names=feature_names).std(axis=0)

    def predict_with_uncertainty(self, psi, *, feature_names: Sequence[str] | None = None
                                 ) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`predict` and :meth:`uncertainty` from one pass of the members: ((N,), (N,))."""
        members = self.predict_members(psi, feature_names=feature_names)
        return members.mean(axis=0), members.std(axis=0)

    def prefer_probability(self, psi_p, psi_q, *, feature_names: Sequence[str] | None = None) -> np.ndarray:
        """(M, F), (M, F) -> (M,) the model's P(p preferred over q), member mean: σ(β (f_p − f_q)), or
        for a Thurstone likelihood ("gaussian", "ordinal") lapse/2 + (1 − lapse) Φ((f_p − f_q)/(√2 σ)) on
        the latent f."""
        self._require_fitted()
        xp = self.scaling.apply(self._check_psi(psi_p, feature_names))
        xq = self.scaling.apply(self._check_psi(psi_q, feature_names))
        net = self._net
        with torch.no_grad():
            if net.thurstone:
                target = torch.ones(len(xp))
                return np.exp(-_thurstone_nll(net, net(xp), net(xq), target, self.config.lapse).numpy()
                              .astype(float)).mean(axis=0)
            logit = net.log_beta.exp() * (net(xp) - net(xq))
            return torch.sigmoid(logit).numpy().astype(float).mean(axis=0)

    @property
    def beta(self) -> float:
        """The preference temperature (mean over members); 1 for the paper's softmax."""
        return float(self._net.log_beta.detach().exp().mean()) if self._net is not None else 1.0

    @property
    def labelled_psi(self) -> np.ndarray:
        """(N, F) the rated ψ task a was trained on (empty before fit_levels): what questions avoid."""
        return np.zeros((0, len(self.features))) if self._ratings is None else self._ratings.psi

    @property
    def labelled_levels(self) -> np.ndarray:
        """(N,) the levels of :attr:`labelled_psi`."""
        return np.zeros(0) if self._ratings is None else self._ratings.levels

    @property
    def version(self) -> str:
        """A short digest of the feature set, method and weights: names the model in trust records
        and in the provenance of feedback."""
        if self._net is None:
            return "unfitted"
        digest = hashlib.sha1(f"{self.feature_set.id}|{self.method}".encode())
        for net in self._nets():
            for p in net.parameters():
                digest.update(p.detach().numpy().tobytes())
        return digest.hexdigest()[:12]

    # ------------------------------------------------------------------ persistence

    def save(self, path: str | Path) -> None:
        """Write the model (weights, config, feature set, scaling, the ratings task a saw, the band's
        calibration), atomically: a temporary file in the same folder, fsync, then a rename over
        ``path``, so a crash or a full disk leaves the old file (or none), never half a model."""
        if self._net is None:
            raise RuntimeError("the model is not fitted: nothing to save")
        fs = self.feature_set
        state = {
            "format": FORMAT, "method": self.method, "seed": self.seed,
            "feature_set": {"name": fs.name, "version": fs.version, "features": list(fs.features)},
            "config": {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(self.config).items()},
            "scaling": {"center": torch.as_tensor(self.scaling.center), "scale": torch.as_tensor(self.scaling.scale)},
            "ratings": {"psi": torch.as_tensor(self._ratings.psi), "levels": torch.as_tensor(self._ratings.levels)},
            "band": {"in_bag": torch.as_tensor(self._band.in_bag), "q": self._band.q},
            "generators": {"main": self._generator.get_state(), "band": self._band_generator.get_state()},
            "weights": self._net.state_dict(),
            "band_weights": None if self._band_net is None else self._band_net.state_dict(),
        }
        buf = io.BytesIO()
        torch.save(state, buf)
        _write_atomically(Path(path), buf.getvalue())

    @classmethod
    def load(cls, path: str | Path) -> "STLModel":
        """Read a model written by :meth:`save`; a one-line ValueError for anything else.

        stl-model/1 files (before feature sets were versioned) are refused: which definitions their
        features had is unknown, so scoring could not check them. Retrain from the feedback store.
        """
        try:
            state = torch.load(io.BytesIO(Path(path).read_bytes()), weights_only=True)
        except (OSError, RuntimeError, EOFError, pickle.UnpicklingError) as err:
            raise ValueError(f"cannot read an STL model from {path}: {err}") from None
        fmt = state.get("format") if isinstance(state, dict) else None
        if fmt in OLD_FORMATS:
            raise ValueError(f"{path} is an {fmt} model without a feature-set version; retrain it "
                             f"(this version reads {FORMAT})")
        if fmt != FORMAT:
            raise ValueError(f"{path} is not an STL model file ({FORMAT})")
        try:
            return cls._from_state(state, path)
        except (KeyError, TypeError, AttributeError, RuntimeError) as err:  # a damaged or hand-made file
            detail = " ".join(str(err).split())  # load_state_dict's message spans lines
            raise ValueError(f"{path} is a damaged {FORMAT} file ({type(err).__name__}: {detail})") from None

    @classmethod
    def _from_state(cls, state: dict, path) -> "STLModel":
        fs = state["feature_set"]
        unknown = [n for n in fs["features"] if n not in REGISTRY]
        if unknown:
            raise ValueError(f"{path} uses feature(s) {unknown} that are not registered: "
                             f"register_feature them before loading")
        config = dict(state["config"], hidden=tuple(state["config"]["hidden"]))
        m = cls(state["method"], seed=state["seed"],
                feature_set=FeatureSet(fs["name"], fs["version"], tuple(fs["features"])), **config)
        m.scaling = Scaling(state["scaling"]["center"].numpy(), state["scaling"]["scale"].numpy())
        m._ratings = _Ratings(state["ratings"]["psi"].numpy(), state["ratings"]["levels"].numpy())
        m._band = _Band(to_box_unit(m._ratings.psi, m.features), state["band"]["in_bag"].numpy(),
                        float(state["band"]["q"]))
        m._generator.set_state(state["generators"]["main"])
        m._band_generator.set_state(state["generators"]["band"])
        cfg = m.config
        m._net = m._new_net(cfg.ensemble, torch.Generator())
        m._net.load_state_dict(state["weights"])
        if cfg.band_members:
            m._band_net = m._new_net(cfg.band_members, torch.Generator())
            m._band_net.load_state_dict(state["band_weights"])
        return m

    # ------------------------------------------------------------------ input checks

    def _check_psi(self, psi, feature_names: Sequence[str] | None) -> np.ndarray:
        if feature_names is not None and tuple(feature_names) != self.features:
            raise ValueError(f"features {tuple(feature_names)} do not match the model's {self.features}")
        psi = np.asarray(psi, dtype=float)
        if psi.ndim != 2 or psi.shape[1] != len(self.features):
            raise ValueError(f"psi must have shape (N, {len(self.features)}) for features "
                             f"{self.features}, got {psi.shape}")
        bad = ~np.isfinite(psi).all(axis=1)
        if bad.any():
            raise ValueError(f"psi has NaN or infinite values in rows {np.flatnonzero(bad)[:5].tolist()}")
        return psi


def _mean(nll: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
    """(E, N) per-answer losses, (E, N) weights -> the members' weighted means, summed."""
    return ((w * nll).sum(dim=1) / w.sum(dim=1).clamp(min=1)).sum()


def _level_loss(f: torch.Tensor, y: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
    """Task a, summed over members: f (E, N), y (N,), w (E, N) sample weights."""
    return _mean((f - y) ** 2, w)


_FAR = 50.0  # stands in for ±∞ as the outer edges of the ordinal intervals (finite gradients)


def _rating_nll(net: EnsembleMLP, f: torch.Tensor, rated: torch.Tensor) -> torch.Tensor:
    """Ordinal probit: −log(Φ((t_k − f)/σ) − Φ((t_{k−1} − f)/σ)) of each rating's level index k.

    f (E, N) latent, rated (N,) level indices 0..4 -> (E, N)."""
    cuts = net.thresholds()
    far = torch.full_like(cuts[:, :1], _FAR)
    upper = torch.cat([cuts, far], dim=1)[:, rated]
    lower = torch.cat([-far, cuts], dim=1)[:, rated]
    a, b = (upper - f) / net.sigma(), (lower - f) / net.sigma()
    # Φ(a) − Φ(b) = Φ(−b) − Φ(−a): take the side where both sit low, so neither CDF rounds to 1
    flip = b > 0
    a, b = torch.where(flip, -b, a), torch.where(flip, -a, b)
    log_a, log_b = torch.special.log_ndtr(a), torch.special.log_ndtr(b)
    return -(log_a + torch.log1p(-torch.exp((log_b - log_a).clamp(max=-1e-7))))


def _thurstone_nll(net: EnsembleMLP, fp: torch.Tensor, fq: torch.Tensor, target: torch.Tensor,
                   lapse: float) -> torch.Tensor:
    """−log P(the answer), P(p≻q) = lapse/2 + (1 − lapse) Φ((f_p − f_q)/(√2 σ)).

    fp, fq (E, M) latent, target (M,) 1 = p preferred -> (E, M)."""
    z = (2 * target - 1) * (fp - fq) / (math.sqrt(2.0) * net.sigma())
    careless = torch.tensor(math.log(lapse / 2) if lapse > 0 else -math.inf)
    return -torch.logaddexp(careless, math.log1p(-lapse) + torch.special.log_ndtr(z))


def _preference_loss(net: EnsembleMLP, xp, xq, target, w, fp=None, fq=None) -> torch.Tensor:
    """Task b cross-entropy of softmax(β f_p, β f_q) against target (M,) 1 = p preferred; summed over members."""
    fp = net(xp) if fp is None else fp
    fq = net(xq) if fq is None else fq
    logit = net.log_beta.exp() * (fp - fq)  # (E, M): 2-class softmax = sigmoid of the difference
    ce = torch.nn.functional.binary_cross_entropy_with_logits(logit, target.expand_as(logit), reduction="none")
    return _mean(ce, w)


def _write_atomically(path: Path, data: bytes) -> None:
    """Write data to path via a temporary file in the same folder, fsync and os.replace."""
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    try:  # the rename itself is durable once the folder is synced (not possible everywhere)
        dir_fd = os.open(path.parent, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(dir_fd)
    except OSError:
        pass
    finally:
        os.close(dir_fd)
