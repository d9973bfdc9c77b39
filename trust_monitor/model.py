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
on both feedback types (``preferences="joint"``) is an option the benchmark shows to be worse, and
bootstrapped members did worse while tuning. Every option can be set alone:
``STLModel("paper", scaling="box")``.

The ensemble is one batched network (member weights stacked on a leading axis), so E members train in
about the time of one.
"""
from __future__ import annotations

import contextlib
import hashlib
import io
import pickle
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Sequence

import numpy as np
import torch

from trust_monitor.features import DEFAULT_FEATURES, feature_box
from trust_monitor.levels import level_index, nearest_level

FORMAT = "stl-model/1"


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
    lam: float = 1.0  # weight of the L2 anchor to the task-a outputs (sequential task b)
    # Not in the paper; tuned once on seeds the benchmark does not use, shared by both presets.
    epochs_levels: int = 300
    epochs_preferences: int = 200
    lr: float = 0.01
    weight_decay: float = 3e-3

    def __post_init__(self) -> None:
        for name, value, allowed in (("scaling", self.scaling, ("none", "box", "standard")),
                                     ("temperature", self.temperature, ("fixed", "learned")),
                                     ("preferences", self.preferences, ("sequential", "joint"))):
            if value not in allowed:
                raise ValueError(f"{name} must be one of {allowed}, got {value!r}")
        if self.ensemble < 1 or not self.hidden or self.lam < 0 or self.beta <= 0:
            raise ValueError("ensemble must be >= 1, hidden non-empty, lam >= 0, beta > 0")


PRESETS: dict[str, ModelConfig] = {
    "paper": ModelConfig(scaling="none", ensemble=1, temperature="fixed", preferences="sequential"),
    # β starts where rating noise σ ≈ 0.15 puts a Thurstone operator: Φ(Δ/(√2 σ)) ≈ σ(5 Δ)
    "improved": ModelConfig(scaling="box", ensemble=5, temperature="learned", beta=5.0, lam=10.0),
}
DEFAULT_METHOD = "improved"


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

    def apply(self, psi: np.ndarray) -> torch.Tensor:
        return torch.as_tensor((psi - self.center) / self.scale, dtype=torch.float32)


class EnsembleMLP(torch.nn.Module):
    """E independent MLPs F -> hidden... -> 1 (tanh), evaluated together: (N, F) -> (E, N) in [-1, 1]."""

    def __init__(self, n_in: int, hidden: Sequence[int], members: int, beta: float,
                 generator: torch.Generator):
        super().__init__()
        sizes = [n_in, *hidden, 1]
        self.weights = torch.nn.ParameterList()
        self.biases = torch.nn.ParameterList()
        for a, b in zip(sizes[:-1], sizes[1:]):
            bound = 1.0 / np.sqrt(a)  # the nn.Linear default
            self.weights.append(torch.nn.Parameter((torch.rand(members, a, b, generator=generator) * 2 - 1) * bound))
            self.biases.append(torch.nn.Parameter((torch.rand(members, 1, b, generator=generator) * 2 - 1) * bound))
        # log β of softmax(β f_p, β f_q); trained only when the temperature is learnt
        self.log_beta = torch.nn.Parameter(torch.full((members, 1), float(np.log(beta))))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h = x.expand(self.log_beta.shape[0], *x.shape)
        for w, b in zip(self.weights, self.biases):
            h = torch.baddbmm(b, h, w)
            h = torch.tanh(h)  # hidden layers and the [-1, 1] output alike
        return h.squeeze(-1)


@dataclass
class _Ratings:
    psi: np.ndarray  # (N, F)
    levels: np.ndarray  # (N,)


class STLModel:
    """Trust model over ψ rows with named features. See the module docstring for the method.

    >>> m = STLModel(seed=0)                       # method="improved"; method="paper" for the paper
    >>> m.fit_levels(psi, levels)                  # (N, F), (N,) levels in {-1, -.5, 0, .5, 1}
    >>> m.fit_preferences(psi_p, psi_q, prefer_p)  # (M, F), (M, F), (M,) bool: p preferred
    >>> m.predict(psi), m.predict_level(psi), m.uncertainty(psi)

    ``features`` names the columns of ψ (registered in trust_monitor.features); every call that takes
    ψ may pass ``feature_names=`` and is refused if they differ from the model's.
    """

    def __init__(self, method: str = DEFAULT_METHOD, *, seed: int = 0,
                 features: Sequence[str] = DEFAULT_FEATURES, **options):
        if method not in PRESETS:
            raise ValueError(f"method must be one of {sorted(PRESETS)}, got {method!r}")
        feature_box(features)  # unknown names fail here, not at the first fit
        self.method = method
        self.config = replace(PRESETS[method], **options)
        self.seed = seed
        self.features = tuple(features)
        self.scaling: Scaling | None = None
        self._net: EnsembleMLP | None = None
        self._ratings: _Ratings | None = None
        self._generator = torch.Generator().manual_seed(seed)

    # ------------------------------------------------------------------ training

    def fit_levels(self, psi, levels, *, feature_names: Sequence[str] | None = None) -> "STLModel":
        """Task a: fit f_θ(ψ) to rated levels from a fresh network. psi (N, F), levels (N,)."""
        psi = self._check_psi(psi, feature_names)
        levels = np.asarray(levels, dtype=float).reshape(-1)
        if len(levels) != len(psi) or len(psi) == 0:
            raise ValueError(f"need as many levels as psi rows (>0), got {len(levels)} and {len(psi)}")
        level_index(levels)  # refuses values that are not levels
        self.scaling = Scaling.fit(self.config.scaling, psi, self.features)
        self._net = EnsembleMLP(psi.shape[1], self.config.hidden, self.config.ensemble, self.config.beta,
                                self._generator)
        self._ratings = _Ratings(psi, levels)
        x, y = self.scaling.apply(psi), torch.as_tensor(levels, dtype=torch.float32)
        w = self._sample_weights(len(psi))
        self._train(self.config.epochs_levels, lambda: _level_loss(self._net(x), y, w), train_beta=False)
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
        wp = self._sample_weights(len(prefer))
        learn_beta = self.config.temperature == "learned"
        if self.config.preferences == "joint":
            x, y = self.scaling.apply(self._ratings.psi), torch.as_tensor(self._ratings.levels, dtype=torch.float32)
            wl = self._sample_weights(len(y))

            def loss():
                return (_level_loss(self._net(x), y, wl)
                        + _preference_loss(self._net, xp, xq, target, wp))
        else:
            with torch.no_grad():
                anchor_p, anchor_q = self._net(xp), self._net(xq)
            lam = self.config.lam

            def loss():
                fp, fq = self._net(xp), self._net(xq)
                keep = ((fp - anchor_p) ** 2 + (fq - anchor_q) ** 2).mean(dim=1).sum()
                return _preference_loss(self._net, xp, xq, target, wp, fp, fq) + lam * keep
        self._train(self.config.epochs_preferences, loss, train_beta=learn_beta)
        return self

    def _sample_weights(self, n: int) -> torch.Tensor:
        """(E, n) per-member sample weights: Poisson(1) bootstrap, or all ones."""
        shape = (self.config.ensemble, n)
        if not self.config.bootstrap or self.config.ensemble == 1:
            return torch.ones(shape)
        return torch.poisson(torch.ones(shape), generator=self._generator)

    def _train(self, epochs: int, loss_fn, *, train_beta: bool) -> None:
        net = self._net
        net.log_beta.requires_grad_(train_beta)
        params = [p for p in net.parameters() if p.requires_grad]
        opt = torch.optim.Adam(params, lr=self.config.lr, weight_decay=self.config.weight_decay)
        with _single_thread():
            for _ in range(epochs):
                opt.zero_grad(set_to_none=True)
                loss_fn().backward()
                opt.step()

    # ------------------------------------------------------------------ prediction

    def _members(self, psi, feature_names) -> np.ndarray:
        """(E, N) each member's trust."""
        if self._net is None:
            raise RuntimeError("the model is not fitted: call fit_levels first")
        psi = self._check_psi(psi, feature_names)
        with torch.no_grad(), _single_thread():
            return self._net(self.scaling.apply(psi)).numpy().astype(float)

    def predict(self, psi, *, feature_names: Sequence[str] | None = None) -> np.ndarray:
        """psi (N, F) -> (N,) trust in [-1, 1] (the ensemble mean)."""
        return self._members(psi, feature_names).mean(axis=0)

    def predict_level(self, psi, *, feature_names: Sequence[str] | None = None) -> np.ndarray:
        """psi (N, F) -> (N,) the nearest trust level of the prediction."""
        return nearest_level(self.predict(psi, feature_names=feature_names))

    def uncertainty(self, psi, *, feature_names: Sequence[str] | None = None) -> np.ndarray:
        """psi (N, F) -> (N,) spread (std) of the ensemble members; 0 for a single network."""
        return self._members(psi, feature_names).std(axis=0)

    def predict_with_uncertainty(self, psi, *, feature_names: Sequence[str] | None = None
                                 ) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`predict` and :meth:`uncertainty` from one pass of the members: ((N,), (N,))."""
        members = self._members(psi, feature_names)
        return members.mean(axis=0), members.std(axis=0)

    def prefer_probability(self, psi_p, psi_q, *, feature_names: Sequence[str] | None = None) -> np.ndarray:
        """(M, F), (M, F) -> (M,) the model's P(p preferred over q) = σ(β (f_p − f_q)), member mean."""
        fp, fq = self._members(psi_p, feature_names), self._members(psi_q, feature_names)
        beta = np.exp(self._net.log_beta.detach().numpy().astype(float))  # (E, 1)
        return (1.0 / (1.0 + np.exp(-beta * (fp - fq)))).mean(axis=0)

    @property
    def beta(self) -> float:
        """The preference temperature (mean over members); 1 for the paper's softmax."""
        return float(self._net.log_beta.detach().exp().mean()) if self._net is not None else 1.0

    @property
    def version(self) -> str:
        """A short digest of the weights: names the model that asked a question (feedback provenance)."""
        if self._net is None:
            return "unfitted"
        digest = hashlib.sha1(self.method.encode())
        for p in self._net.parameters():
            digest.update(p.detach().numpy().tobytes())
        return digest.hexdigest()[:12]

    # ------------------------------------------------------------------ persistence

    def save(self, path: str | Path) -> None:
        """Write the model (weights, config, feature names, scaling, the ratings task a saw)."""
        if self._net is None:
            raise RuntimeError("the model is not fitted: nothing to save")
        state = {
            "format": FORMAT, "method": self.method, "seed": self.seed, "features": list(self.features),
            "config": {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(self.config).items()},
            "scaling": {"center": torch.as_tensor(self.scaling.center), "scale": torch.as_tensor(self.scaling.scale)},
            "ratings": {"psi": torch.as_tensor(self._ratings.psi), "levels": torch.as_tensor(self._ratings.levels)},
            "weights": self._net.state_dict(),
        }
        buf = io.BytesIO()
        torch.save(state, buf)
        Path(path).write_bytes(buf.getvalue())

    @classmethod
    def load(cls, path: str | Path) -> "STLModel":
        """Read a model written by :meth:`save`; a clear ValueError for anything else."""
        try:
            state = torch.load(io.BytesIO(Path(path).read_bytes()), weights_only=True)
        except (OSError, RuntimeError, EOFError, pickle.UnpicklingError) as err:
            raise ValueError(f"cannot read an STL model from {path}: {err}") from None
        if not isinstance(state, dict) or state.get("format") != FORMAT:
            raise ValueError(f"{path} is not an STL model file ({FORMAT})")
        config = dict(state["config"], hidden=tuple(state["config"]["hidden"]))
        m = cls(state["method"], seed=state["seed"], features=state["features"], **config)
        m.scaling = Scaling(state["scaling"]["center"].numpy(), state["scaling"]["scale"].numpy())
        m._ratings = _Ratings(state["ratings"]["psi"].numpy(), state["ratings"]["levels"].numpy())
        m._net = EnsembleMLP(len(m.features), m.config.hidden, m.config.ensemble, m.config.beta,
                             m._generator)
        m._net.load_state_dict(state["weights"])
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


def _level_loss(f: torch.Tensor, y: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
    """Task a, summed over members: f (E, N), y (N,), w (E, N) sample weights."""
    return ((w * (f - y) ** 2).sum(dim=1) / w.sum(dim=1).clamp(min=1)).sum()


def _preference_loss(net: EnsembleMLP, xp, xq, target, w, fp=None, fq=None) -> torch.Tensor:
    """Task b cross-entropy of softmax(β f_p, β f_q) against target (M,) 1 = p preferred; summed over members."""
    fp = net(xp) if fp is None else fp
    fq = net(xq) if fq is None else fq
    logit = net.log_beta.exp() * (fp - fq)  # (E, M): 2-class softmax = sigmoid of the difference
    ce = torch.nn.functional.binary_cross_entropy_with_logits(logit, target.expand_as(logit), reduction="none")
    return ((w * ce).sum(dim=1) / w.sum(dim=1).clamp(min=1)).sum()


@contextlib.contextmanager
def _single_thread():
    """Tiny networks run fastest on one thread; restore the caller's setting afterwards."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(before)
