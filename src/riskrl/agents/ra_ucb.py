"""RA-UCB: risk-aware upper-confidence kernel value iteration (Lam et al., ICLR 2023).

For t = 1..T, backwards over the steps h = H-1..0 (0-based), RA-UCB draws m next states of
every past pair (x_h^tau, a_h^tau) from the weak simulator and regresses the plug-in risk of
their values::

    y_tau   = rho_hat({ r_i + V_{h+1}(x'_i) }_{i <= m})                         (Eq. 7)
    mu(z)   = k(z)^T (K + lam I)^-1 y
    sigma(z)= lam^-1/2 (k(z, z) - k(z)^T (K + lam I)^-1 k(z))^1/2                (Eq. 8)
    Q_h     = clip(mu + beta sigma, lo_h, hi_h),  V_h = max_a Q_h              (Eq. 9)

and then acts greedily. ``rho`` is any coherent risk measure of :mod:`riskrl.risk` (CVaR, EVaR,
Wang, mean-semideviation, ...): ``rho_hat`` is the measure applied to the m equally weighted
samples. Terminated next states contribute V = 0. ``[lo_h, hi_h]`` bounds the return of the H - h
remaining steps (0-based h): ``(H-h) [r_min, r_max]`` (SPEC §5) for an env that declares
``can_terminate = False``, widened to ``[min(r_min, (H-h) r_min), max(r_max, (H-h) r_max)]``
for one that may end early (the same when r_min <= 0 <= r_max).

The two sampling schemes, and why both are sound
------------------------------------------------
``resample="every_episode"`` is the paper's pseudocode (Algorithm 1, line 5): the m samples of
every pair are drawn afresh at every episode, so at episode t they are independent of
V_{h+1}^t given the past, and the plug-in risk of each pair's draws concentrates around the
true risk of that fixed function. ``resample="once"`` (default) draws them when the pair is
observed and keeps them. Then they are *not* independent of V_{h+1}^t: a pair's draws shape its
targets, hence the later policies, hence the later data V_{h+1}^t is fitted on. This is KOVI's
situation, which regresses on the single observed next state of each pair forever, and
Yang et al.'s argument for it carries over: a coherent risk measure is 1-Lipschitz in the sup
norm (monotone and translation invariant), so a sup-norm cover of the class of value functions
V = max_a clip(mu + beta sigma) covers the targets, and the concentration of each pair's m
kept draws holds uniformly over the cover by a union bound; the log of the covering number
enters beta. So ``"once"`` is sound in the sense in which KOVI is, with a beta for the larger
class, not by the paper's pointwise argument. (The paper's regret bound is for
``"every_episode"``; this is the outline of how its proof carries over, not a proof.)

Reusing the draws is what makes exact incremental updates possible: the kernel between the kept next states and the regression centers never changes, so it is
cached, and the posterior variance at every kept next state is updated by one rank-one term per
new data point instead of being recomputed.

Costs per episode t (H steps, m samples, A actions, n ~ t centers per step, delta kernel):

- ``"once"``, exact: stream the cache once, O(H t m n) bytes (memory-bandwidth bound), plus
  O(H t^2 / A) for the block solves and O(H m t^2 / A) for the new rows; memory
  8 H T^2 m bytes for the cache (else it is recomputed on the fly, compute bound; see
  ``max_cache_gb``).
- ``"every_episode"``, exact: O(H t^2 m) kernel evaluations and O(H t m sum_g n_g^2) for the
  variances (triangular products with each action block's inverse factor, n_g centers in
  block g: O(H t^3 m / A) when the actions are balanced); memory O(t m) per tile.
- ``solver="nystrom"``: landmarks U (at most ``n_landmarks`` per step, split evenly across the
  action blocks) are chosen online among the data by a novelty test; the simulator is queried
  at the landmarks, whose targets are interpolated to the data (subset of regressors)::

      mu = k_U^T (S + lam K_UU)^-1 S K_UU^-1 y_U,   S = K_UX K_XU
      sigma^2 = (k - k_U^T K_UU^-1 k_U) / lam + k_U^T (S + lam K_UU)^-1 k_U

  Per episode O(H M^2 m) with M = n_landmarks, independent of t; at full rank (every data
  point a landmark) it equals the exact solver. Its targets at a landmark use the landmark's
  m draws (they do not average over later visits of the same place as the exact solver's
  targets do): use a larger ``n_samples`` with it if the plug-in noise matters.

References
----------
Lam, Verma, Low, Jaillet. Risk-Aware Reinforcement Learning with Coherent Risk Measures and
Non-Linear Function Approximation. ICLR 2023 (openreview.net/forum?id=-RwZOVybbj),
Algorithm 1, Eqs. (7)-(9).
Yang, Jin, Wang, Wang, Jordan. Provably Efficient Reinforcement Learning with Kernel and
Neural Function Approximations. NeurIPS 2020, arXiv:2011.04622.
"""

from __future__ import annotations

from numbers import Integral, Real
from typing import Any

import numpy as np

from riskrl._validation import Interval, StrOptions
from riskrl.agents._kernel_ovi import KernelOVI
from riskrl.agents._kernel_params import BOOL, KERNEL_CONSTRAINTS, RiskConstraint
from riskrl.envs._base import require_weak_simulator
from riskrl.errors import InvalidParameterError
from riskrl.risk import CVaR, risk_measure

__all__ = ["RAUCB"]

_CVAR_01 = CVaR(0.1)  # the default measure (an immutable value object)


class RAUCB(KernelOVI):
    """Risk-Aware Upper Confidence Bound kernel value iteration (RA-UCB).

    Parameters
    ----------
    env : gymnasium.Env
        Box or Discrete observations, Discrete actions, and a weak simulator
        ``env.unwrapped.sample_transitions(states, actions, m, rng, step)`` with ``horizon``
        and ``reward_bounds`` (every riskrl environment).
    risk : riskrl.risk measure or str, default=CVaR(0.1)
        The coherent measure rho of the nested objective (``"cvar:0.1"``, ``EVaR(0.05)``, ...).
    n_samples : int >= 1, default=50
        m, weak-simulator draws per past pair.
    beta : float >= 0, default=1.0
        Width of the bonus beta * sigma. The theory's value (B_T, growing with the kernel's
        information gain) is far too conservative in practice; 1.0 is the usual choice for
        unit-scale returns, scale it with the return range (e.g. ~H r_max / 10): a bonus
        that dwarfs the rewards keeps every Q at its clip bound, so the tie-breaking picks
        the actions whatever the risk measure (``learn`` warns; e.g. forex, whose per-step
        rewards are of order 1e-3, needs beta ~ 1e-4).
    lam : float > 0 or None, default=None
        Ridge lam; None means 1 + 1/T with T = n_episodes (the paper's choice).
    kernel : {"rbf", "matern", "onehot"}, default="rbf"
        State kernel (see :mod:`riskrl.agents._kernels`); "onehot" makes it tabular.
    length_scale : float > 0 or sequence of floats, default=1.0
        In observation units (one per dimension allowed).
    action_kernel : "delta" or ndarray of shape (A, A), default="delta"
        Kernel between actions; "delta" (Kronecker) makes the Gram matrix block-diagonal
        per action, which the solvers exploit. A PSD matrix shares data across actions.
    resample : {"once", "every_episode"}, default="once"
        Draw each pair's m samples once and keep them, or redraw them every episode.
    solver : {"exact", "nystrom"}, default="exact"
    seed : int >= 0 or None, default=0
        Root of the agent's random streams (env reset, weak simulator, tie-breaking). The
        positional order up to here is the issue's; the parameters below are keyword-only.
    nu : {0.5, 1.5, 2.5}, default=2.5
        Matérn smoothness (kernel="matern" only).
    n_landmarks : int >= 1, default=256
        Nyström rank per step: at most this many landmarks per step, split as evenly as it
        goes across the action blocks (A blocks for the delta action kernel, so at least A;
        one block for an action-kernel matrix).
    landmark_tol : float in [0, 1), default=0.05
        A data point becomes a landmark if its Nyström residual variance exceeds this
        fraction of its prior variance (and the block has room).
    max_cache_gb : float >= 0, default=8.0
        Largest kernel cache (``resample="once"``); above it the kernel rows are recomputed
        every episode (same numbers, compute bound).
    n_jobs : int >= 1, -1 or None, default=None
        Threads for the streamed kernel products and the every-episode tiles (None: 1;
        -1: every core), one BLAS thread each. Results agree across ``n_jobs`` to about
        1e-15 relative (same actions in the tests) and bit for bit for a given ``n_jobs``.
    allow_noncoherent : bool, default=False
        Accept a non-coherent measure (VaR, entropic, mean-variance): outside the theory.

    Attributes
    ----------
    history_ : History
        Of the last ``learn``.
    lam_ : float
    clip_ : ndarray of shape (2, H + 1)
        The clipping bounds of Q_h.
    cache_bytes_ : int
        Size of the kernel cache (``resample="once"``).
    cache_bytes_read_ : int
        Bytes of the kernel cache read by the backward passes of the last ``learn``.

    Notes
    -----
    - ``learn`` starts from scratch (T = ``n_episodes`` also sets the default lam); after the
      last episode the estimate is updated once more, so ``act``/``q_values`` use all T
      episodes. ``save``/``load`` keep that estimate (what ``act`` needs), not the samples
      or ``history_``.
    - Q_h is clipped to the range of the return of the H - h remaining steps (0-based h):
      the issue's ``[(H-h) r_min, (H-h) r_max]`` when the env declares
      ``can_terminate = False`` (TabularMDP, ForexTrading), else
      ``[min(r_min, (H-h) r_min), max(r_max, (H-h) r_max)]``, the same whenever
      r_min <= 0 <= r_max and still valid when an episode can end early with positive
      rewards. An env that declares ``can_terminate = False`` and then terminates is refused.
    - Ties (several actions at the clipping bound, unvisited actions) are broken during
      learning by a random priority of the actions drawn per episode and step from the
      agent's seed (each episode's policy stays a deterministic function of the state);
      ``act`` breaks ties by the lowest index.
    - The regression's prior mean is 0, so beta * sigma is the only optimism: with
      beta * lam^-1/2 below the values reached, unvisited actions look worse than visited
      ones. On tabular models with rewards in [0, 1], beta ~ H explores; on
      riskrl/RobotNavigation-v0 (values mostly negative) a small beta (0.1 - 1) with
      ``length_scale=1.5``, ``n_samples=10 - 20`` and 200 - 600 episodes reaches the goal in
      every evaluation episode (measured; see benchmarks/RESULTS_ra_ucb.md).
    - Observations of a Discrete space are evaluated once per state and indexed (tabular
      models): same numbers, no cache.

    References
    ----------
    Lam, Verma, Low, Jaillet. ICLR 2023, Algorithm 1, Eqs. (7)-(9).

    Examples
    --------
    >>> import gymnasium, riskrl
    >>> from riskrl.agents import RAUCB
    >>> from riskrl.risk import CVaR
    >>> env = gymnasium.make("riskrl/RobotNavigation-v0")
    >>> agent = RAUCB(env, risk=CVaR(0.1), n_samples=20, beta=2.0)
    >>> history = agent.learn(n_episodes=5)
    >>> a = agent.act(env.reset(seed=0)[0], step=0)
    """

    _parameter_constraints = {
        **KERNEL_CONSTRAINTS,
        "risk": [RiskConstraint()],
        "n_samples": [Interval(Integral, 1, None, closed="left")],
        "resample": [StrOptions({"once", "every_episode"})],
        "solver": [StrOptions({"exact", "nystrom"})],
        "n_landmarks": [Interval(Integral, 1, None, closed="left")],
        "landmark_tol": [Interval(Real, 0, 1, closed="left")],
        "allow_noncoherent": BOOL,
    }
    _owner = "RAUCB"

    def __init__(
        self,
        env: Any,
        risk: Any = _CVAR_01,
        n_samples: int = 50,
        beta: float = 1.0,
        lam: float | None = None,
        kernel: str = "rbf",
        length_scale: float | Any = 1.0,
        action_kernel: str | Any = "delta",
        resample: str = "once",
        solver: str = "exact",
        seed: int | None = 0,
        *,
        nu: float = 2.5,
        n_landmarks: int = 256,
        landmark_tol: float = 0.05,
        max_cache_gb: float = 8.0,
        n_jobs: int | None = None,
        allow_noncoherent: bool = False,
    ):
        self.env = env
        self.risk = risk
        self.n_samples = n_samples
        self.beta = beta
        self.lam = lam
        self.kernel = kernel
        self.length_scale = length_scale
        self.nu = nu
        self.action_kernel = action_kernel
        self.resample = resample
        self.solver = solver
        self.n_landmarks = n_landmarks
        self.landmark_tol = landmark_tol
        self.max_cache_gb = max_cache_gb
        self.n_jobs = n_jobs
        self.allow_noncoherent = allow_noncoherent
        self.seed = seed

    def _validate_params(self) -> None:
        super()._validate_params()
        rho = risk_measure(self.risk) if isinstance(self.risk, str) else self.risk
        # the env first: allow_noncoherent would not help on an env RA-UCB cannot use
        require_weak_simulator(self.env, "RAUCB")
        self._check_env_declares()
        self._check_spaces()
        if not rho.is_coherent and not self.allow_noncoherent:
            raise InvalidParameterError(
                f"The 'risk' parameter of RAUCB must be a coherent risk measure (RA-UCB's "
                f"theory covers coherent measures only). Got {rho!r}, which is not coherent; "
                "pass allow_noncoherent=True to use it anyway (on the command line: "
                "--algo-kwargs allow_noncoherent=true)."
            )
        self.risk_ = rho

    def _rho(self, values: np.ndarray) -> np.ndarray:
        return np.asarray(self.risk_(values, axis=-1), dtype=np.float64).reshape(-1)

    def _objective(self) -> Any:
        return self.risk_

    @classmethod
    def _param_from_json(cls, name: str, value: Any) -> Any:
        if name == "risk" and isinstance(value, str):
            return risk_measure(value)
        return value
