"""Deep risk-aware preference-based RL for continuous control (RA-PbRL's MuJoCo variant).

The RA-PbRL authors answered their reviewers with a HalfCheetah experiment: linear models, the
CVaR of trajectory rewards as the target, and parameters rolled back when they leave the
confidence radius. :class:`DeepPbRL` is riskrl's documented version of that recipe. Each
iteration ``k``:

1. **Sample.** ``n_trajectories`` policies ``theta_i = mu + sigma eps_i`` (mirrored pairs
   ``+-eps`` sharing an env seed) run one trajectory each in a Gymnasium vector env.
2. **Ask.** Up to ``queries_per_iteration`` pairs (while ``preference_budget`` lasts) go to a
   simulated Bradley-Terry teacher over the TRUE return: ``P(xi^1 > xi^2) = sigmoid((R^1 -
   R^2) / T)``, flipped with probability ``teacher_mistake_prob``. Pairs are picked greedily
   by the width ``d^T V^{-1} d`` of the embedding difference (``query_selection=
   "uncertainty"``), ``V = I + sum d d^T`` over the pairs asked so far, or at random.
3. **Fit.** The reward model ``r(xi) = f(phi(xi))`` (linear, or an MLP) by the Bradley-Terry
   logistic loss on all preferences, warm-started. With ``rollback=True`` a fit that leaves
   the previous confidence set, ``||theta - theta_{k-1}||_H^2 > beta``, is undone: the
   parameters go back to ``theta_{k-1}``. H is the Bradley-Terry Fisher information at
   ``theta_{k-1}`` over the earlier pairs (``lam I + sum_k s'(d_k) z_k z_k^T`` for a linear
   model, the local norm of logistic bandits, Faury et al. 2020), ``beta = d log(3K) +
   log(1/delta)`` after SPEC §5 unless ``confidence_radius`` is given.
4. **Improve.** The objective is ``CVaR_alpha`` of the learned trajectory reward
   (``objective="cvar"``) or its mean (``"mean"``, the risk-neutral baseline), and ``mu``
   takes an Adam ascent step along an estimate of its gradient:

   - ``cvar_estimator="pathwise"`` (default): the CVaR over environment scenarios. The two
     members of a mirrored pair share the env seed, so their mean estimates the deployed
     policy's return in that scenario; the alpha-tail of the pair means is selected (CVaR
     envelope ``q``) and each tail pair contributes its antithetic directional derivative,
     ``sum_j q_j (r_j^+ - r_j^-) / (2 sigma) eps_j`` (Hong & Liu 2009's ``E[grad R | R <=
     VaR]``). Exploration noise does not decide what is in the tail.
   - ``cvar_estimator="likelihood_ratio"``: Tamar et al.'s estimator over all trajectories,
     ``(1 / (alpha n)) sum_i (z_i - mean z) eps_i / sigma``, ``z_i = 1{r_i <= VaR} (r_i -
     VaR)`` (the batch-mean baseline is a control variate); its tail also holds the
     trajectories that exploration noise made bad.
   - mean: ``(1/n) sum_i (r_i - mean r) eps_i / sigma``; both CVaR estimators equal it at
     ``alpha = 1``.

   Optionally the CVaR level starts at 1 and decreases linearly to ``alpha``
   (``soft_risk_iterations``, Greenberg et al. 2022): only ``alpha n`` trajectories carry a
   CVaR gradient, which is blind to success; from a standing start it barely learns to run.

The deployed policy (``act``) is the mean network ``mu`` on normalised observations (running
mean and variance, as in ARS). The trajectory embedding is :data:`FEATURE_NAMES`: per-step
means of velocity, squared action, penalty events (``info["risk_event"]``, an observable
incident), events times velocity and velocity squared; the true return is linear in it, which
is RA-PbRL's assumption ``r(xi) = <w*, phi(xi)>`` with ``w*`` unknown to the learner.
``features="kinematic"`` drops the event features (the penalty is then invisible to the
reward model: an ablation).

References
----------
Zhao, Aguilar Escamilla, Lu, Wang. RA-PbRL: Provably Efficient Risk-Aware Preference-Based
Reinforcement Learning. NeurIPS 2024, arXiv:2410.23569 (and its review discussion).
Tamar, Glassner, Mannor. Optimizing the CVaR via Sampling. AAAI 2015, arXiv:1404.3862.
Hong, Liu. Simulating sensitivities of conditional value at risk. Management Science 55(2),
2009. Christiano et al. Deep RL from human preferences. NeurIPS 2017, arXiv:1706.03741.
Greenberg, Chow, Ghavamzadeh, Mannor. Efficient Risk-Averse Reinforcement Learning.
NeurIPS 2022, arXiv:2205.05138 (the soft-risk schedule).
Mania, Guy, Recht. Simple random search of static linear policies. NeurIPS 2018,
arXiv:1803.07055. Urpí, Curi, Krause. Risk-Averse Offline RL. ICLR 2021, arXiv:2102.05371.
Faury, Abeille, Calauzènes, Fercoq. Improved Optimistic Algorithms for Logistic Bandits.
ICML 2020, arXiv:2002.07530 (the local norm of the roll-back test).
"""

from __future__ import annotations

import time
import warnings
from numbers import Integral, Real
from pathlib import Path
from typing import Any, ClassVar

import gymnasium
import numpy as np

from riskrl._validation import (
    InstanceOf,
    Interval,
    NoneOk,
    StrOptions,
    check_observations,
    validate_parameter,
)
from riskrl.agents._base import BaseAgent, History, check_learn_options
from riskrl.agents._deep_policy import (
    ObsNormalizer,
    cvar_gradient_weights,
    empirical_var_cvar,
    init_policy_params,
    mean_gradient_weights,
    pathwise_cvar_weights,
    policy_forward,
    score_function_gradient,
)
from riskrl.agents._deep_rollout import FEATURE_NAMES, FEATURE_SETS, embed, make_vector_env, rollout
from riskrl.agents._deep_teacher import labels, make_teacher
from riskrl.agents._deep_torch import (
    build_reward_model,
    fit_preferences,
    load_reward_state,
    local_norm_sq,
    predict,
    preference_loss,
    require_torch,
    reward_state,
)
from riskrl.errors import InvalidParameterError

__all__ = ["DeepPbRL", "FEATURE_NAMES"]

_GRAM_REG = 1.0  # lambda of V = lambda I + sum d d^T (query widths and the roll-back norm)
_ADAM = (0.9, 0.999, 1e-8)
_REWARD_PREFIX = "reward_model."


def _positive_ints(name: str, value: tuple) -> None:
    if not all(isinstance(h, Integral) and not isinstance(h, bool) and h >= 1 for h in value):
        raise InvalidParameterError(
            f"The {name!r} parameter of DeepPbRL must be a tuple of positive ints (hidden "
            f"layer widths; () for a linear map). Got {value!r} instead."
        )


class DeepPbRL(BaseAgent):
    """Risk-aware (CVaR) or risk-neutral preference-based policy search, PyTorch reward model.

    Parameters
    ----------
    env_id : str or gymnasium.Env, default="riskrl/RiskyHalfCheetah-v0"
        Registered id (or an env, whose ``spec`` id and kwargs are used) of a continuous-action
        env with the action box [-1, 1]^d reporting ``info["x_velocity"]`` and, optionally,
        ``info["risk_event"]`` (another box is refused: rescale it with a wrapper).
    objective : {"cvar", "mean"}, default="cvar"
        CVaR_alpha of the learned trajectory reward, or its mean (the baseline).
    alpha : float in (0, 1], default=0.1
        Lower-tail fraction of the CVaR objective.
    n_envs : int >= 1, default=2
        Sub-environments of the vector env.
    vectorization : {"sync", "async"}, default="sync"
        ``SyncVectorEnv`` or ``AsyncVectorEnv`` (one process per sub-env). Measured here,
        HalfCheetah's step (~40 us) is cheaper than the async pipe round trip, so "sync" is
        faster on 2 cores; "async" pays for heavier simulators.
    horizon : int >= 1, default=1000
        Steps per trajectory (passed to riskrl envs as their ``horizon``).
    n_trajectories : even int >= 2, default=32
        Trajectories per iteration (``n_trajectories / 2`` mirrored pairs). The CVaR
        objective needs ``ceil(alpha * n_trajectories) >= 2`` (Tamar's estimator gives the
        boundary sample weight 0).
    noise_std : float > 0, default=0.03
        ``sigma`` of the parameter-space exploration.
    learning_rate : float > 0, default=0.01
        Adam step size on ``mu``.
    policy_hidden : tuple of int, default=()
        Hidden widths of the tanh policy network; ``()`` is a linear policy (the authors').
    reward_hidden : tuple of int, default=()
        Hidden widths of the reward MLP; ``()`` is a linear reward model (the authors').
    reward_epochs : int >= 1, default=100
        Full-batch Adam steps on the Bradley-Terry loss per iteration with new preferences.
    reward_lr : float > 0, default=0.05
    reward_l2 : float >= 0, default=1e-4
        Weight decay of the reward model.
    preference_budget : int >= 0, default=1000
        Total preference queries over all ``learn`` calls.
    queries_per_iteration : int >= 1, default=16
    query_selection : {"uncertainty", "random"}, default="uncertainty"
    teacher_temperature : float > 0, default=1.0
        ``T`` of the simulated teacher (in units of the true return).
    teacher_mistake_prob : float in [0, 0.5], default=0.0
        Probability that the teacher's answer is flipped.
    cvar_estimator : {"pathwise", "likelihood_ratio"}, default="pathwise"
        Gradient of the CVaR objective: over env scenarios with antithetic directional
        derivatives (Hong & Liu 2009), or Tamar et al.'s likelihood ratio over all
        trajectories (see the module docstring).
    soft_risk_iterations : int >= 0, default=0
        Greenberg et al.'s soft-risk schedule: iteration ``k`` optimises CVaR at level
        ``alpha_k = alpha + (1 - alpha) max(0, 1 - k / soft_risk_iterations)``, from the mean
        down to ``alpha``, so that the tail-only gradient is not blind to success early on
        (0: ``alpha`` throughout).
    rollback : bool, default=False
        Undo reward-model updates that leave the previous confidence set.
    confidence_radius : float > 0 or None, default=None
        ``beta`` of the roll-back test (squared local norm, see the module docstring); None:
        ``d log(3K) + log(1/delta)``.
    delta : float in (0, 1), default=0.05
    features : {"events", "kinematic"}, default="events"
        Trajectory embedding of the reward model (see the module docstring).
    env_kwargs : dict or None, default=None
        Extra keyword arguments of the env (JSON-serialisable).
    seed : int >= 0, default=0
        Root of every random stream; the same seed (and the same ``n_envs``: the
        observation statistics are summed per sub-env) gives bit-identical results.

    Attributes
    ----------
    policy_mean_ : ndarray of shape (n_params,)
        ``mu``, the deployed policy's parameters.
    iteration_ : int
        Iterations done so far; ``learn`` continues from there.
    reward_model_ : torch.nn.Sequential
        The learned trajectory reward model (on scaled embeddings).
    """

    _parameter_constraints: ClassVar[dict[str, list]] = {
        "env_id": [InstanceOf(str), InstanceOf(gymnasium.Env)],
        "objective": [StrOptions({"cvar", "mean"})],
        "alpha": [Interval(Real, 0, 1, closed="right")],
        "n_envs": [Interval(Integral, 1, None)],
        "vectorization": [StrOptions({"sync", "async"})],
        "horizon": [Interval(Integral, 1, None)],
        "n_trajectories": [Interval(Integral, 2, None)],
        "noise_std": [Interval(Real, 0, None, closed="neither")],
        "learning_rate": [Interval(Real, 0, None, closed="neither")],
        "policy_hidden": [InstanceOf(tuple)],
        "reward_hidden": [InstanceOf(tuple)],
        "reward_epochs": [Interval(Integral, 1, None)],
        "reward_lr": [Interval(Real, 0, None, closed="neither")],
        "reward_l2": [Interval(Real, 0, None, closed="left")],
        "preference_budget": [Interval(Integral, 0, None)],
        "queries_per_iteration": [Interval(Integral, 1, None)],
        "query_selection": [StrOptions({"uncertainty", "random"})],
        "teacher_temperature": [Interval(Real, 0, None, closed="neither")],
        "teacher_mistake_prob": [Interval(Real, 0, 0.5, closed="both")],
        "cvar_estimator": [StrOptions({"pathwise", "likelihood_ratio"})],
        "soft_risk_iterations": [Interval(Integral, 0, None)],
        "rollback": [InstanceOf(bool)],
        "confidence_radius": [Interval(Real, 0, None, closed="neither"), NoneOk],
        "delta": [Interval(Real, 0, 1, closed="neither")],
        "features": [StrOptions(set(FEATURE_SETS))],
        "env_kwargs": [InstanceOf(dict), NoneOk],
        "seed": [Interval(Integral, 0, None)],
    }
    #: The runner builds its env with this agent's ``horizon`` (and evaluates that long).
    sets_env_horizon: ClassVar[bool] = True
    _state_attributes: ClassVar[tuple[str, ...]] = (
        "policy_mean_", "adam_m_", "adam_v_", "obs_mean_", "obs_var_", "obs_count_",
        "pref_x1_", "pref_x2_", "pref_labels_", "iteration_",
    )

    def __init__(
        self,
        env_id: str | gymnasium.Env = "riskrl/RiskyHalfCheetah-v0",
        objective: str = "cvar",
        alpha: float = 0.1,
        n_envs: int = 2,
        vectorization: str = "sync",
        horizon: int = 1000,
        n_trajectories: int = 32,
        noise_std: float = 0.03,
        learning_rate: float = 0.01,
        policy_hidden: tuple[int, ...] = (),
        reward_hidden: tuple[int, ...] = (),
        reward_epochs: int = 100,
        reward_lr: float = 0.05,
        reward_l2: float = 1e-4,
        preference_budget: int = 1000,
        queries_per_iteration: int = 16,
        query_selection: str = "uncertainty",
        teacher_temperature: float = 1.0,
        teacher_mistake_prob: float = 0.0,
        cvar_estimator: str = "pathwise",
        soft_risk_iterations: int = 0,
        rollback: bool = False,
        confidence_radius: float | None = None,
        delta: float = 0.05,
        features: str = "events",
        env_kwargs: dict[str, Any] | None = None,
        seed: int = 0,
    ) -> None:
        self.env_id = env_id
        self.objective = objective
        self.alpha = alpha
        self.n_envs = n_envs
        self.vectorization = vectorization
        self.horizon = horizon
        self.n_trajectories = n_trajectories
        self.noise_std = noise_std
        self.learning_rate = learning_rate
        self.policy_hidden = policy_hidden
        self.reward_hidden = reward_hidden
        self.reward_epochs = reward_epochs
        self.reward_lr = reward_lr
        self.reward_l2 = reward_l2
        self.preference_budget = preference_budget
        self.queries_per_iteration = queries_per_iteration
        self.query_selection = query_selection
        self.teacher_temperature = teacher_temperature
        self.teacher_mistake_prob = teacher_mistake_prob
        self.cvar_estimator = cvar_estimator
        self.soft_risk_iterations = soft_risk_iterations
        self.rollback = rollback
        self.confidence_radius = confidence_radius
        self.delta = delta
        self.features = features
        self.env_kwargs = env_kwargs
        self.seed = seed

    # --- set-up ------------------------------------------------------------------------------
    def _validate_params(self) -> None:
        super()._validate_params()
        _positive_ints("policy_hidden", self.policy_hidden)
        _positive_ints("reward_hidden", self.reward_hidden)
        if self.n_trajectories % 2:
            raise InvalidParameterError(
                "The 'n_trajectories' parameter of DeepPbRL must be even (mirrored pairs "
                f"+-eps). Got {self.n_trajectories!r} instead."
            )
        if (self.objective == "cvar" and self.cvar_estimator == "likelihood_ratio"
                and np.ceil(self.alpha * self.n_trajectories - 1e-12) < 2):
            raise InvalidParameterError(
                "DeepPbRL with objective='cvar' and cvar_estimator='likelihood_ratio' needs at "
                "least 2 trajectories in the alpha-tail (ceil(alpha * n_trajectories) >= 2; "
                "with one, Tamar's weights R - VaR are all zero). Got "
                f"alpha={self.alpha!r}, n_trajectories={self.n_trajectories!r}: use "
                f"n_trajectories >= {_fewest_for_two_tail(float(self.alpha))} (the pathwise "
                "estimator works with a single tail pair)."
            )
        from riskrl.envs import ENV_IDS

        horizon = (self.env_kwargs or {}).get("horizon") if isinstance(self.env_kwargs, dict) \
            else None
        spec = getattr(self.env_id, "spec", None) if isinstance(self.env_id, gymnasium.Env) \
            else None
        env_id = spec.id if spec is not None else self.env_id
        # the kind of env first (cheap for riskrl's own ids and for instances): the horizon
        # advice below would lead nowhere on an env DeepPbRL cannot use, and the run used to
        # fail only in its worker, after the sweep had started
        act_space = (self.env_id.action_space if isinstance(self.env_id, gymnasium.Env)
                     else None)
        self.check_env_id(env_id)
        if act_space is not None and not isinstance(act_space, gymnasium.spaces.Box):
            raise InvalidParameterError(_DISCRETE.format(env_id=env_id,
                                                         space=type(act_space).__name__))
        if horizon is not None and horizon != self.horizon:
            how = ("DeepPbRL sets the env's horizon from its 'horizon' parameter; set that one "
                   "instead." if env_id in ENV_IDS else
                   "DeepPbRL runs trajectories of 'horizon' steps and does not set the horizon "
                   "of an env that is not riskrl's: make them agree.")
            raise InvalidParameterError(
                "The 'env_kwargs' parameter of DeepPbRL sets horizon="
                f"{horizon!r}, but the agent's own 'horizon' is {self.horizon!r}: {how}")
        own = (spec.kwargs or {}).get("horizon") if spec is not None else None
        if own is not None and env_id not in ENV_IDS and own != self.horizon:
            raise InvalidParameterError(
                f"The env passed as 'env_id' to DeepPbRL was made with horizon={own!r}, but "
                f"the agent's own 'horizon' is {self.horizon!r}: DeepPbRL runs trajectories of "
                "'horizon' steps and does not set the horizon of an env that is not riskrl's "
                f"(a saved agent would not load back): pass horizon={own!r}.")

    @classmethod
    def check_env_id(cls, env_id: Any) -> None:
        """Refuse riskrl's own envs with discrete actions (navigation, forex, tabular) by id,
        before any env is made (the experiment runner calls it first)."""
        from riskrl.envs import ENV_IDS

        name = str(env_id).rpartition(":")[2] if ":" in str(env_id) else env_id  # module:id
        if name in ENV_IDS and name != "riskrl/RiskyHalfCheetah-v0":
            raise InvalidParameterError(_DISCRETE.format(env_id=env_id, space="Discrete"))

    def _env_spec(self) -> tuple[str, dict[str, Any]]:
        from riskrl.envs import ENV_IDS

        if isinstance(self.env_id, gymnasium.Env):
            spec = self.env_id.spec
            if spec is None:
                raise InvalidParameterError(
                    "The 'env_id' parameter of DeepPbRL must be an env id or an env made by "
                    "gymnasium.make (DeepPbRL rebuilds n_envs copies from its spec). Got "
                    f"{self.env_id!r}, which has no spec: pass its id (and env_kwargs).")
            env_id, kwargs = spec.id, dict(spec.kwargs)
        else:
            env_id, kwargs = self.env_id, {}
        kwargs.update(self.env_kwargs or {})
        if env_id in ENV_IDS:
            kwargs["horizon"] = int(self.horizon)
        return env_id, kwargs

    def _rng(self, *key: int) -> np.random.Generator:
        return np.random.default_rng(np.random.SeedSequence(int(self.seed), spawn_key=key))

    def _dims(self) -> tuple[int, int]:
        env_id, kwargs = self._env_spec()
        try:
            env = gymnasium.make(env_id, disable_env_checker=True, **kwargs)
        except gymnasium.error.Error as exc:  # NameNotFound, VersionNotFound, ...
            from riskrl.errors import did_you_mean

            raise InvalidParameterError(
                f"The 'env_id' parameter of DeepPbRL must be a registered Gymnasium id (e.g. "
                f"'riskrl/RiskyHalfCheetah-v0') or an env made by gymnasium.make. Got "
                f"{env_id!r}: {exc}{did_you_mean(str(env_id), list(gymnasium.registry))}"
            ) from None
        try:
            obs, act = env.observation_space, env.action_space
            if not (isinstance(act, gymnasium.spaces.Box) and len(obs.shape) == 1):
                raise InvalidParameterError(
                    f"DeepPbRL needs a Box action space and flat Box observations; {env_id!r} "
                    f"has {act} and {obs}."
                )
            if not (np.all(act.low == -1.0) and np.all(act.high == 1.0)):
                # the policy's actions are clip(f(x), -1, 1), and the reward features' ||a||^2
                # is in those units: another box would get actions outside it (or half of it)
                raise InvalidParameterError(
                    f"DeepPbRL acts in the box [-1, 1]^d; {env_id!r} has the action box "
                    f"[{act.low.tolist()}, {act.high.tolist()}]. Register the env wrapped in "
                    "gymnasium.wrappers.RescaleAction(env, -1.0, 1.0) and pass that id.")
            env.reset(seed=0)
            info = env.step(np.zeros(act.shape, dtype=act.dtype))[4]
            if "x_velocity" not in info:
                warnings.warn(
                    f"DeepPbRL: {env_id!r} reports no info['x_velocity'], so the velocity "
                    f"features of features={self.features!r} are 0 on every step and the "
                    "reward model sees only the others (report it in the env's step info, "
                    "as HalfCheetah does).", UserWarning, stacklevel=4)
            return int(obs.shape[0]), int(act.shape[0])
        finally:
            env.close()

    def _initialise(self) -> None:
        self.obs_dim_, self.act_dim_ = self._dims()
        n_features = len(FEATURE_SETS[self.features])
        self.policy_mean_ = init_policy_params(self.obs_dim_, self.act_dim_,
                                               self.policy_hidden, self._rng(0, 0))
        self.adam_m_ = np.zeros_like(self.policy_mean_)
        self.adam_v_ = np.zeros_like(self.policy_mean_)
        self.obs_mean_, self.obs_var_ = np.zeros(self.obs_dim_), np.ones(self.obs_dim_)
        self.obs_count_ = np.array(0.0)
        self.pref_x1_ = np.zeros((0, n_features))
        self.pref_x2_ = np.zeros((0, n_features))
        self.pref_labels_ = np.zeros(0)
        self.iteration_ = np.array(0)
        self.reward_model_ = build_reward_model(n_features, self.reward_hidden, self._rng(0, 1))

    def _normalizer(self) -> ObsNormalizer:
        norm = ObsNormalizer(len(self.obs_mean_))
        norm.mean, norm.var, norm.count = self.obs_mean_, self.obs_var_, float(self.obs_count_)
        return norm

    # --- learning ----------------------------------------------------------------------------
    def learn(self, n_iterations: int, progress: bool = False) -> History:
        """Run ``n_iterations`` iterations (continuing any earlier ``learn`` or ``load``).

        Returns
        -------
        history : History
            One entry per iteration: ``returns`` is the mean TRUE return of the iteration's
            trajectories; ``extra`` holds ``true_cvar`` (CVaR_alpha of the true returns),
            ``learned_mean``, ``penalty_fraction`` (trajectories with >= 1 penalty event),
            ``mean_events``, ``mean_velocity``, ``queries`` (cumulative), ``rolled_back``,
            ``reward_loss`` (the preference data loss of the reward model kept after this
            iteration's update, on every preference so far; NaN once the budget is spent),
            ``reward_spearman`` (learned vs true return, this batch) and
            ``alpha`` (the CVaR level of the iteration; 1 for the mean objective).
        """

        validate_parameter("n_iterations", n_iterations, [Interval(Integral, 1, None)],
                           "DeepPbRL.learn")
        check_learn_options(progress, None, "DeepPbRL.learn")
        self._validate_params()
        require_torch()
        fresh = getattr(self, "policy_mean_", None) is None or not hasattr(self, "reward_model_")
        if fresh:
            self._initialise()
        env_id, kwargs = self._env_spec()
        venv = make_vector_env(env_id, int(self.n_envs), self.vectorization, kwargs)
        if not fresh:
            try:
                self._check_structure("learn", env_dims=_vector_dims(venv))
            except BaseException:
                venv.close()
                raise
        keys = ("true_cvar", "learned_mean", "penalty_fraction", "mean_events", "mean_velocity",
                "queries", "rolled_back", "reward_loss", "reward_spearman", "alpha")
        rec: dict[str, list] = {k: [] for k in ("returns", "wall_time", *keys)}
        start = time.perf_counter()
        iterator = range(int(n_iterations))
        if progress:
            from tqdm.auto import tqdm

            iterator = tqdm(iterator, desc=f"DeepPbRL[{self.objective}]", leave=False)
        try:
            for _ in iterator:
                stats = self._iteration(venv)
                for k, v in stats.items():
                    rec[k].append(v)
                rec["wall_time"].append(time.perf_counter() - start)
        finally:
            venv.close()
        arr = {k: np.asarray(v, dtype=np.float64) for k, v in rec.items()}
        return History(returns=arr.pop("returns"), wall_time=arr.pop("wall_time"), extra=arr)

    def _iteration(self, venv: Any) -> dict[str, float]:
        from scipy.stats import spearmanr

        k = int(self.iteration_)
        rng = self._rng(1, k)
        n, sigma = int(self.n_trajectories), float(self.noise_std)
        half = rng.standard_normal((n // 2, self.policy_mean_.size))
        eps = np.concatenate([half, -half])
        seeds = np.tile(rng.integers(0, 2**31 - 1, size=n // 2), 2)  # common random numbers
        norm = self._normalizer()
        batch = rollout(venv, self.policy_mean_ + sigma * eps, seeds, int(self.horizon), norm,
                        self.policy_hidden)
        norm.update(batch.obs_sum, batch.obs_sumsq, batch.obs_count)
        self.obs_mean_, self.obs_var_, self.obs_count_ = norm.mean, norm.var, np.array(norm.count)

        phi = embed(batch.sums, int(self.horizon), self.features)
        rolled_back, loss = self._update_reward(phi, batch.true_return, rng, k)
        learned = predict(self.reward_model_, phi)
        alpha_k = self._alpha_at(k)
        if self.objective == "cvar" and self.cvar_estimator == "pathwise":
            weights = pathwise_cvar_weights(learned, alpha_k)
        elif self.objective == "cvar":
            weights = cvar_gradient_weights(learned, alpha_k)
        else:
            weights = mean_gradient_weights(learned)
        self._adam_ascent(score_function_gradient(weights, eps, sigma))
        self.iteration_ = np.array(k + 1)

        rho = spearmanr(learned, batch.true_return).statistic if np.ptp(learned) > 0 else 0.0
        return {
            "returns": float(batch.true_return.mean()),
            "true_cvar": empirical_var_cvar(batch.true_return, float(self.alpha))[1],
            "learned_mean": float(learned.mean()),
            "penalty_fraction": float((batch.n_events > 0).mean()),
            "mean_events": float(batch.n_events.mean()),
            "mean_velocity": float(batch.sums[:, 0].sum() / batch.n_steps.sum()),
            "queries": float(len(self.pref_labels_)),
            "rolled_back": float(rolled_back),
            "reward_loss": loss,
            "reward_spearman": float(np.nan_to_num(rho)),
            "alpha": alpha_k if self.objective == "cvar" else 1.0,
        }

    def _alpha_at(self, k: int) -> float:
        alpha, soft = float(self.alpha), int(self.soft_risk_iterations)
        if soft == 0:
            return alpha
        return alpha + (1.0 - alpha) * max(0.0, 1.0 - k / soft)

    def _adam_ascent(self, grad: np.ndarray) -> None:
        b1, b2, eps = _ADAM
        t = int(self.iteration_) + 1
        self.adam_m_ = b1 * self.adam_m_ + (1 - b1) * grad
        self.adam_v_ = b2 * self.adam_v_ + (1 - b2) * grad**2
        m_hat, v_hat = self.adam_m_ / (1 - b1**t), self.adam_v_ / (1 - b2**t)
        self.policy_mean_ = self.policy_mean_ + self.learning_rate * m_hat / (np.sqrt(v_hat) + eps)

    # --- preferences and the reward model ----------------------------------------------------
    def _select_pairs(self, phi: np.ndarray, q: int, rng: np.random.Generator) -> np.ndarray:
        i, j = np.triu_indices(phi.shape[0], k=1)
        q = min(q, i.size)
        if self.query_selection == "random":
            pick = np.sort(rng.choice(i.size, size=q, replace=False))
            return np.stack([i[pick], j[pick]], axis=1)
        d = phi[i] - phi[j]
        old = self.pref_x1_ - self.pref_x2_
        v_inv = np.linalg.inv(_GRAM_REG * np.eye(phi.shape[1]) + old.T @ old)
        chosen = np.zeros(i.size, dtype=bool)
        out = []
        for _ in range(q):  # greedy D-optimal design, Sherman-Morrison rank-one updates
            width = np.einsum("ij,jk,ik->i", d, v_inv, d)
            width[chosen] = -np.inf
            best = int(np.argmax(width))
            chosen[best] = True
            out.append(best)
            u = v_inv @ d[best]
            v_inv = v_inv - np.outer(u, u) / (1.0 + d[best] @ u)
        return np.stack([i[out], j[out]], axis=1)

    def _radius(self, n_pairs: int) -> float:
        if self.confidence_radius is not None:
            return float(self.confidence_radius)
        dim = self.pref_x1_.shape[1]
        return dim * np.log(3.0 * max(n_pairs, 1)) + np.log(1.0 / float(self.delta))

    def _update_reward(self, phi: np.ndarray, true_return: np.ndarray, rng: np.random.Generator,
                       k: int) -> tuple[bool, float]:
        q = min(int(self.queries_per_iteration),
                int(self.preference_budget) - len(self.pref_labels_))
        if q <= 0:
            return False, float("nan")
        pairs = self._select_pairs(phi, q, rng)
        teacher = make_teacher(float(self.teacher_temperature), float(self.teacher_mistake_prob),
                               self._rng(2, k))
        y = labels(teacher, true_return[pairs[:, 0]], true_return[pairs[:, 1]])
        old_x1, old_x2 = self.pref_x1_, self.pref_x2_
        had_model = len(old_x1) > 0
        self.pref_x1_ = np.concatenate([old_x1, phi[pairs[:, 0]]])
        self.pref_x2_ = np.concatenate([old_x2, phi[pairs[:, 1]]])
        self.pref_labels_ = np.concatenate([self.pref_labels_, y])
        previous = reward_state(self.reward_model_)
        loss = fit_preferences(self.reward_model_, self.pref_x1_, self.pref_x2_,
                               self.pref_labels_, int(self.reward_epochs),
                               float(self.reward_lr), float(self.reward_l2))
        if self.rollback and had_model:
            dist = local_norm_sq(self.reward_model_, previous, old_x1, old_x2, _GRAM_REG)
            if dist > self._radius(len(old_x1)):
                load_reward_state(self.reward_model_, previous)
                # the loss of the model kept, on every preference (it was the discarded fit's)
                return True, preference_loss(self.reward_model_, self.pref_x1_,
                                             self.pref_x2_, self.pref_labels_)
        return False, loss

    def reward(self, sums: np.ndarray) -> np.ndarray:
        """The learned trajectory reward of per-step sums (see ``rollout``), shape (n,)."""
        self._check_learned()
        sums = np.asarray(sums, dtype=np.float64)
        if sums.ndim != 2 or sums.shape[1] != 5 or not np.isfinite(sums).all():
            raise InvalidParameterError(
                "The 'sums' of DeepPbRL.reward must be finite per-trajectory sums of shape "
                f"(n, 5) (velocity, |a|^2, events, events x velocity, velocity^2; see rollout). "
                f"Got shape {sums.shape}.")
        return predict(self.reward_model_, embed(sums, int(self.horizon), self.features))

    # --- acting and evaluation ---------------------------------------------------------------
    def _check_learned(self) -> None:
        if getattr(self, "policy_mean_", None) is None:
            raise InvalidParameterError(
                "This DeepPbRL has not learned yet: call learn(n_iterations) or load() first."
            )

    def act(self, observation: Any, step: int = 0) -> np.ndarray:
        """The deterministic mean policy ``clip(f_mu(normalise(observation)), -1, 1)``, as
        float32 (the action space's dtype); ``step`` (an int >= 0) does not change it: the
        policy is stationary, and may run past the training horizon."""
        self._check_learned()
        self._check_structure("act")
        validate_parameter("step", step, [Interval(Integral, 0, None)], "DeepPbRL.act")
        obs = check_observations(observation, "DeepPbRL.act", shape=(len(self.obs_mean_),),
                                 batch=False)
        z = self._normalizer().normalize(obs)
        a = policy_forward(self.policy_mean_, z, z.shape[1], self._act_dim(),
                           self.policy_hidden)[0]
        return a.astype(np.float32)

    def _act_dim(self) -> int:
        """The action dimension (set by the first learn, or read off the saved layout)."""
        return int(self.act_dim_)

    def _layout_act_dim(self) -> int:
        """The action dimension read off the parameter layout (at load: no env needed)."""
        sizes = [len(self.obs_mean_), *self.policy_hidden]
        hidden = sum(sizes[i + 1] * (sizes[i] + 1) for i in range(len(sizes) - 1))
        return (self.policy_mean_.size - hidden) // (sizes[-1] + 1)

    def _check_structure(self, where: str, env_dims: tuple[int, int] | None = None) -> None:
        """A trained (or loaded) agent's arrays must fit its shape parameters: refuse values
        of ``policy_hidden``, ``reward_hidden``, ``features`` or of the env (``env_id``,
        ``env_kwargs``) that ``set_params`` changed after ``learn``."""
        fixed = ("a trained agent's network shapes, features and environment are fixed by its "
                 "first learn (or load); build a new DeepPbRL for other ones")
        obs_dim, act_dim = len(self.obs_mean_), self._act_dim()
        sizes = [obs_dim, *(int(h) for h in self.policy_hidden), act_dim]
        if self.policy_mean_.size != sum(sizes[i + 1] * (sizes[i] + 1)
                                         for i in range(len(sizes) - 1)):
            raise InvalidParameterError(
                f"DeepPbRL.{where}: 'policy_hidden' is {self.policy_hidden!r}, but the trained "
                f"policy's {self.policy_mean_.size} parameters (observation dimension "
                f"{obs_dim}, action dimension {act_dim}) do not fit that layout: {fixed}.")
        n_features = self.pref_x1_.shape[1]
        if n_features != len(FEATURE_SETS[self.features]):
            raise InvalidParameterError(
                f"DeepPbRL.{where}: 'features' is {self.features!r} "
                f"({len(FEATURE_SETS[self.features])} features), but the reward model was "
                f"trained on {n_features}: {fixed}.")
        widths = [n_features, *(int(h) for h in self.reward_hidden), 1]
        expected = [(widths[i + 1], widths[i]) for i in range(len(widths) - 1)]
        found = [tuple(v.shape) for k, v in self.reward_model_.state_dict().items()
                 if k.endswith("weight")]
        if found != expected:
            raise InvalidParameterError(
                f"DeepPbRL.{where}: 'reward_hidden' is {self.reward_hidden!r}, but the trained "
                f"reward model's layers are {found}: {fixed}.")
        if env_dims is not None and env_dims != (obs_dim, act_dim):
            raise InvalidParameterError(
                f"DeepPbRL.{where}: the env ('env_id', 'env_kwargs') has observation and action "
                f"dimensions {env_dims}, but the agent was trained on {(obs_dim, act_dim)}: "
                f"{fixed}.")

    def evaluate(self, n_episodes: int = 100, seed: int = 0) -> dict[str, np.ndarray]:
        """Run the mean policy for ``n_episodes`` in the vector env.

        The default of 100 (``evaluate_policy`` has 1000) keeps a call to a few seconds of
        MuJoCo at H = 200: pass more for tail statistics (CVaR_0.05 of 100 returns is the mean
        of 5); the HalfCheetah reproduction sets its own count.

        Returns
        -------
        results : dict of ndarray of shape (n_episodes,)
            ``return`` (true, undiscounted), ``events`` (penalty steps), ``mean_velocity``.
        """
        validate_parameter("n_episodes", n_episodes, [Interval(Integral, 1, None)],
                           "DeepPbRL.evaluate")
        validate_parameter("seed", seed, [Interval(Integral, 0, None)], "DeepPbRL.evaluate")
        self._check_learned()
        seeds = np.random.SeedSequence(int(seed)).generate_state(int(n_episodes))
        env_id, kwargs = self._env_spec()
        venv = make_vector_env(env_id, int(self.n_envs), self.vectorization, kwargs)
        try:
            self._check_structure("evaluate", env_dims=_vector_dims(venv))
            params = np.broadcast_to(self.policy_mean_, (int(n_episodes), self.policy_mean_.size))
            # (float32 actions, as act gives them: the policy deployed, bit for bit)
            batch = rollout(venv, np.ascontiguousarray(params), seeds, int(self.horizon),
                            self._normalizer(), self.policy_hidden, action_dtype=np.float32)
        finally:
            venv.close()
        return {"return": batch.true_return, "events": batch.n_events,
                "mean_velocity": batch.sums[:, 0] / np.maximum(batch.n_steps, 1)}

    # --- persistence -------------------------------------------------------------------------
    def _param_to_json(self, name: str, value: Any) -> Any:
        if name == "env_id" and isinstance(value, gymnasium.Env):
            return value.spec.id
        if name == "env_kwargs" and isinstance(self.env_id, gymnasium.Env):
            return self._env_spec()[1]  # the env's own kwargs too: load rebuilds it by id
        if isinstance(value, tuple):
            return list(value)
        return super()._param_to_json(name, value)

    @classmethod
    def _param_from_json(cls, name: str, value: Any) -> Any:
        if name in ("policy_hidden", "reward_hidden"):
            return tuple(value)
        return value

    def save(self, path: Any) -> Path:
        """Write ``params.json`` and ``state.npz``: the arrays of ``_state_attributes`` and the
        reward model's ``state_dict`` tensors as NumPy arrays (no pickle, no ``torch.save``)."""
        self._check_learned()
        self._check_structure("save")
        return super().save(path)

    def _saved_arrays(self) -> dict[str, np.ndarray]:
        arrays = super()._saved_arrays()
        arrays.update({_REWARD_PREFIX + k: v for k, v in reward_state(self.reward_model_).items()})
        return arrays

    @classmethod
    def _saved_array(cls, name: str) -> bool:
        return name in cls._state_attributes or name.startswith(_REWARD_PREFIX)

    def _after_load(self) -> None:
        state = {name[len(_REWARD_PREFIX):]: value for name, value in list(vars(self).items())
                 if name.startswith(_REWARD_PREFIX)}
        for name in list(vars(self)):
            if name.startswith(_REWARD_PREFIX):
                delattr(self, name)
        self.obs_count_ = np.asarray(self.obs_count_, dtype=np.float64)
        self.obs_dim_, self.act_dim_ = len(self.obs_mean_), self._layout_act_dim()
        self.reward_model_ = build_reward_model(self.pref_x1_.shape[1], self.reward_hidden,
                                                self._rng(0, 1))
        load_reward_state(self.reward_model_, state)


_DISCRETE = ("DeepPbRL needs a Box action space and flat Box observations (e.g. "
             "riskrl/RiskyHalfCheetah-v0 or a MuJoCo env); {env_id!r} has a {space} action "
             "space. For discrete actions use RAUCB or KOVI (ra-ucb, kovi), or on tabular "
             "models the preference learners (ra-pbrl, pbop, icvar-rlhf).")


def _fewest_for_two_tail(alpha: float) -> int:
    """The fewest (even) trajectories with ceil(alpha * n) >= 2 in the alpha-tail."""
    import math

    n = math.floor((1.0 + 1e-12) / alpha)  # (closed form: a loop of +2 hung at alpha = 1e-300)
    n = max(2, n - n % 2)
    for _ in range(4):  # (rounding of the closed form: a step or two either way)
        if math.ceil(alpha * n - 1e-12) >= 2:
            break
        n += 2
    else:  # (at alpha ~ 1e-300 a step of 2 is below the float spacing of alpha * n)
        return 2 * math.ceil(1.0 / alpha)
    while n > 2 and math.ceil(alpha * (n - 2) - 1e-12) >= 2:
        n -= 2
    return n


def _vector_dims(venv: Any) -> tuple[int, int]:
    """Observation and action dimensions of a vector env's sub-envs."""
    return (int(venv.single_observation_space.shape[0]),
            int(venv.single_action_space.shape[0]))
