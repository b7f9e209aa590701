"""PyTorch side of the deep preference-based learner: the trajectory reward model.

PyTorch is imported lazily (:func:`require_torch`), so importing riskrl never needs it. The
reward model maps a trajectory embedding ``phi(xi)`` (scaled) to a scalar ``r(xi)``, a linear
map (the RA-PbRL authors' MuJoCo choice) or an MLP, and is fitted by the Bradley-Terry
logistic loss on preferences ``o = 1{xi^1 preferred}``::

    P(xi^1 > xi^2) = sigmoid(r(xi^1) - r(xi^2)),
    loss = mean_k BCE(sigmoid(r(x1_k) - r(x2_k)), o_k) + l2 * ||params||^2 / 2.

The roll-back distance between two models is the norm of RA-PbRL's confidence set
``||w - w'||_V^2 = lam ||w - w'||^2 + sum_k <w - w', x1_k - x2_k>^2`` (``V = lam I + sum_k
d_k d_k^T``), written in function space so that it also applies to an MLP.

References
----------
Bradley & Terry. Rank analysis of incomplete block designs. Biometrika 39, 1952.
Christiano et al. Deep RL from human preferences. NeurIPS 2017, arXiv:1706.03741.
Zhao et al. RA-PbRL. NeurIPS 2024, arXiv:2410.23569 (confidence set of the reward weights;
the authors' MuJoCo reply: parameters rolled back when they leave the confidence radius).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from riskrl.errors import MissingDependencyError

__all__ = [
    "require_torch",
    "build_reward_model",
    "reward_state",
    "load_reward_state",
    "predict",
    "fit_preferences",
    "local_norm_sq",
]


def require_torch() -> Any:
    """Import and return ``torch``, or explain how to install it (the ``riskrl[torch]`` extra)."""
    try:
        import torch
    except ImportError as exc:
        raise MissingDependencyError(
            "DeepPbRL needs PyTorch, which is not installed: "
            f"{exc}. Install the CPU build pinned by riskrl with pip install \"riskrl[torch]\"."
        ) from exc
    return torch


def build_reward_model(n_features: int, hidden: Sequence[int],
                       rng: np.random.Generator) -> Any:
    """A linear map (``hidden=()``) or a tanh MLP, initialised from ``rng`` (no global RNG).

    Weights start ``U(-1/sqrt(fan_in), 1/sqrt(fan_in))`` (PyTorch's default scale), biases at
    zero; a linear model has no bias (it cancels in the Bradley-Terry likelihood).
    """
    torch = require_torch()
    nn = torch.nn
    layers: list[Any] = []
    sizes = [int(n_features), *(int(h) for h in hidden)]
    for i in range(len(sizes) - 1):
        layers += [nn.Linear(sizes[i], sizes[i + 1]), nn.Tanh()]
    layers.append(nn.Linear(sizes[-1], 1, bias=bool(hidden)))
    model = nn.Sequential(*layers).to(torch.float64)
    with torch.no_grad():
        for name, p in model.named_parameters():
            if name.endswith("bias"):
                p.zero_()
            else:
                bound = 1.0 / np.sqrt(p.shape[1])
                p.copy_(torch.from_numpy(rng.uniform(-bound, bound, tuple(p.shape))))
    return model


def reward_state(model: Any) -> dict[str, np.ndarray]:
    """The model's ``state_dict`` as float64 NumPy arrays (for ``.npz``, no pickle)."""
    return {k: v.detach().cpu().numpy().astype(np.float64).copy()
            for k, v in model.state_dict().items()}


def load_reward_state(model: Any, state: dict[str, np.ndarray]) -> None:
    """Load NumPy arrays written by :func:`reward_state` back into ``model``."""
    torch = require_torch()
    model.load_state_dict({k: torch.as_tensor(np.asarray(v, dtype=np.float64))
                           for k, v in state.items()})


def predict(model: Any, x: np.ndarray) -> np.ndarray:
    """``r(x)`` for scaled embeddings ``x`` of shape (n, d): an (n,) float64 array."""
    torch = require_torch()
    with torch.no_grad():
        out = model(torch.as_tensor(np.asarray(x, dtype=np.float64)))
    return out.reshape(-1).numpy().astype(np.float64)


class _single_thread:
    """Run tiny tensor ops on one intra-op thread (restored on exit): on a shared machine
    thread hand-offs cost more than the arithmetic."""

    def __enter__(self) -> None:
        torch = require_torch()
        self._threads = torch.get_num_threads()
        torch.set_num_threads(1)

    def __exit__(self, *exc: object) -> None:
        require_torch().set_num_threads(self._threads)


def fit_preferences(model: Any, x1: np.ndarray, x2: np.ndarray, labels: np.ndarray,
                    epochs: int, lr: float, l2: float) -> float:
    """Full-batch Adam on the Bradley-Terry loss, warm-started from ``model``'s parameters.

    The Adam update is written out (Kingma & Ba 2015, betas 0.9, 0.999) rather than taken
    from ``torch.optim``, whose first use imports TorchDynamo (seconds). Returns the final
    data loss (mean binary cross-entropy, without the l2 term).
    """
    torch = require_torch()
    t1 = torch.as_tensor(np.asarray(x1, dtype=np.float64))
    t2 = torch.as_tensor(np.asarray(x2, dtype=np.float64))
    sign = torch.as_tensor(2.0 * np.asarray(labels, dtype=np.float64) - 1.0)
    params = list(model.parameters())
    m = [torch.zeros_like(p) for p in params]
    v = [torch.zeros_like(p) for p in params]
    b1, b2, eps = 0.9, 0.999, 1e-8
    softplus = torch.nn.functional.softplus
    with _single_thread():
        for t in range(1, int(epochs) + 1):
            # BCE(sigmoid(z), o) = softplus(-(2o - 1) z)
            loss = softplus(-sign * (model(t1) - model(t2)).reshape(-1)).mean()
            loss = loss + 0.5 * l2 * sum((p**2).sum() for p in params)
            grads = torch.autograd.grad(loss, params)
            with torch.no_grad():
                for p, g, mi, vi in zip(params, grads, m, v):
                    mi.mul_(b1).add_(g, alpha=1 - b1)
                    vi.mul_(b2).addcmul_(g, g, value=1 - b2)
                    step = lr * (mi / (1 - b1**t)) / ((vi / (1 - b2**t)).sqrt() + eps)
                    p.sub_(step)
    return preference_loss(model, x1, x2, labels)


def preference_loss(model: Any, x1: np.ndarray, x2: np.ndarray, labels: np.ndarray) -> float:
    """The Bradley-Terry data loss of ``model`` (mean binary cross-entropy
    ``softplus(-(2 o - 1) (r(x1) - r(x2)))``, without the l2 term)."""
    torch = require_torch()
    t1 = torch.as_tensor(np.asarray(x1, dtype=np.float64))
    t2 = torch.as_tensor(np.asarray(x2, dtype=np.float64))
    sign = torch.as_tensor(2.0 * np.asarray(labels, dtype=np.float64) - 1.0)
    with _single_thread(), torch.no_grad():
        z = (model(t1) - model(t2)).reshape(-1)
        return float(torch.nn.functional.softplus(-sign * z).mean())


def local_norm_sq(model: Any, state_old: dict[str, np.ndarray], x1: np.ndarray, x2: np.ndarray,
                  lam: float) -> float:
    """``lam ||theta - theta_old||^2 + sum_k s'(d_old(k)) (d_theta(k) - d_old(k))^2``, with
    ``d(k) = r(x1_k) - r(x2_k)`` and ``s'`` the logistic link's slope s (1 - s).

    For a linear model it is ``||w - w_old||_H^2`` with ``H = lam I + sum_k s'(<w_old, z_k>)
    z_k z_k^T``, the Fisher information of the Bradley-Terry likelihood at the old estimate:
    the local norm of logistic-bandit confidence sets (Faury et al., ICML 2020). The plain
    design-matrix norm (every weight 1) ignores the link's curvature: with nearly separable
    preferences the logistic fit keeps growing along well-classified pairs, every refit left
    that set and ``rollback=True`` froze the model at its first fit.
    """
    new_state = reward_state(model)
    diff = sum(float(((new_state[k] - state_old[k]) ** 2).sum()) for k in new_state)
    if len(x1) == 0:
        return lam * diff
    d_new = predict(model, x1) - predict(model, x2)
    current = reward_state(model)
    load_reward_state(model, state_old)
    d_old = predict(model, x1) - predict(model, x2)
    load_reward_state(model, current)
    s = 0.5 * (1.0 + np.tanh(0.5 * d_old))  # logistic, without overflow
    return lam * diff + float((s * (1.0 - s) * (d_new - d_old) ** 2).sum())
