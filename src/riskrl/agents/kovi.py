"""KOVI: kernel optimistic least-squares value iteration (Yang et al., NeurIPS 2020).

The risk-neutral baseline of RA-UCB: the same kernel ridge regression, the same bonus and
clipping, but the target of each past pair is built from its single *observed* transition::

    y_tau = r_h^tau + V_{h+1}(x_{h+1}^tau)          (0 after termination)
    Q_h   = clip(mu + beta sigma, lo_h, hi_h),   V_h = max_a Q_h   (RA-UCB's lo_h, hi_h)

It needs no weak simulator. It is RA-UCB with m = 1 whose one sample is the observed next
state (any normalised risk measure of one atom is that atom); the engine, the cache and the
incremental updates are RA-UCB's (:mod:`riskrl.agents._kernel_ovi`).

Yang et al. take the reward as known and regress V_{h+1}(x') alone, adding r_h outside the
regression (Q_h = min{r_h + f_h + beta b_h, H - h + 1}^+); here, as in RA-UCB's Eq. (7) and
SPEC §5, the agent does not know the reward function, so r + V_{h+1}(x') is regressed
jointly (the ridge then also shrinks the reward toward the prior mean 0), and Q is clipped
below as well.

References
----------
Yang, Jin, Wang, Wang, Jordan. Provably Efficient Reinforcement Learning with Kernel and
Neural Function Approximations. NeurIPS 2020, arXiv:2011.04622, Algorithm 1 (KOVI),
Eqs. (4.3)-(4.6), with the joint target above.
"""

from __future__ import annotations

from typing import Any

from riskrl.agents._kernel_ovi import KernelOVI
from riskrl.agents._kernel_params import KERNEL_CONSTRAINTS

__all__ = ["KOVI"]


class KOVI(KernelOVI):
    """Kernel optimistic least-squares value iteration (risk-neutral).

    Parameters
    ----------
    env : gymnasium.Env
        Box or Discrete observations, Discrete actions, ``horizon`` and ``reward_bounds``
        on ``env.unwrapped`` (no weak simulator needed).
    beta : float >= 0, default=1.0
        Bonus width; scale it with the return range, as RA-UCB's (``learn`` warns when the
        bonus keeps every Q at its clip bound).
    lam : float > 0 or None, default=None
        Ridge; None means 1 + 1/T.
    kernel : {"rbf", "matern", "onehot"}, default="rbf"
    length_scale : float > 0 or sequence of floats, default=1.0
    nu : {0.5, 1.5, 2.5}, default=2.5
    action_kernel : "delta" or ndarray of shape (A, A), default="delta"
    max_cache_gb : float >= 0, default=8.0
    n_jobs : int >= 1, -1 or None, default=None
        Threads for the streamed kernel products and the every-episode tiles (None: 1;
        -1: every core), one BLAS thread each. Results agree across ``n_jobs`` to about
        1e-15 relative (same actions in the tests) and bit for bit for a given ``n_jobs``.
    seed : int >= 0 or None, default=0

    Attributes
    ----------
    history_ : History
    lam_ : float
    clip_ : ndarray of shape (2, H + 1)

    References
    ----------
    Yang et al., NeurIPS 2020, arXiv:2011.04622, Algorithm 1.
    """

    _parameter_constraints = dict(KERNEL_CONSTRAINTS)
    _observed_samples = True
    _owner = "KOVI"

    def __init__(
        self,
        env: Any,
        beta: float = 1.0,
        lam: float | None = None,
        kernel: str = "rbf",
        length_scale: float | Any = 1.0,
        nu: float = 2.5,
        action_kernel: str | Any = "delta",
        max_cache_gb: float = 8.0,
        n_jobs: int | None = None,
        seed: int | None = 0,
    ):
        self.env = env
        self.beta = beta
        self.lam = lam
        self.kernel = kernel
        self.length_scale = length_scale
        self.nu = nu
        self.action_kernel = action_kernel
        self.max_cache_gb = max_cache_gb
        self.n_jobs = n_jobs
        self.seed = seed

    def _objective(self) -> Any:
        from riskrl.risk import Expectation

        return Expectation()
