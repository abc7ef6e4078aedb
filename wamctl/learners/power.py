r"""PoWER: Policy learning by Weighting Exploration with the Returns (Kober & Peters 2008).

Follows Algorithm 1 and Eq. 8 of the NIPS 2008 paper (J. Kober and J. Peters, "Policy
search for motor primitives in robotics", NIPS 21, pp. 849-856; the long form in Machine
Learning 84(1-2):171-203, 2011) and the first two of Kober's ``matlab_PoWER`` sample
scripts (``matlab_PoWER.zip``, linked from jenskober.de/code.php): sample 1 uses the
per-step state-action value Q with a constant variance, sample 2 the return with an
adaptive variance (estimated from the 100 best rollouts, clipped to [0.1, 10] times the
initial one). Both keep every rollout and update from the 10 best of them, without
likelihood-ratio weights.
"""
from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from ._common import as_sigma, block_features, check_rewards, choice, episode_return, positive, reward_to_go, to_state
from .base import Learner, PolicyStructure, Sample

#: Kober's samples add this to the denominator of the update.
DENOMINATOR_EPS = 1e-10


class PoWER(Learner):
    r"""PoWER with importance sampling over the best rollouts seen so far.

    Policy: :math:`a_t = (\theta + \varepsilon_t)^\top \phi(t)` with
    :math:`[\varepsilon_t]_i \sim \mathcal N(0, \sigma_i^2)`, either drawn once per
    rollout and held (``exploration="episode"``, Kober's code: the bases are local in
    time, so time-varying noise "does not have large effects") or drawn at every step
    (``"step"``, the state-dependent form; the sample then carries ``eps_t``).

    Update (Eq. 8), with ε measured from the **current** mean,
    :math:`\varepsilon_{j,t} = \theta_{j,t} - \theta`:

    .. math::
        \theta' = \theta + \Bigl\langle \sum_t W(t)\,Q_j(t) \Bigr\rangle_w^{-1}
                           \Bigl\langle \sum_t W(t)\,Q_j(t)\,\varepsilon_{j,t} \Bigr\rangle_w

    where :math:`\langle\cdot\rangle_w` sums over the kept rollouts (below) and

    * ``weighting="q"``: :math:`Q_j(t) = T^{-1}\sum_{\tilde t \ge t} r_{j,\tilde t}`,
      the reward-to-go of Algorithm 1. Kober's sample accumulates
      ``Q(1:end+1-i) += r(i)``, i.e. :math:`Q(k) = \sum_{i \le T+1-k} r_i`, a
      time-reversed cumulative sum; both give Q(1) = R, and this class uses the true
      reward-to-go of the paper (on Kober's demo the two learn alike to about 1e-3).
    * ``weighting="return"``: :math:`Q_j(t) = R_j = T^{-1}\sum_t r_{j,t}` (sample 2).

    and the metric W per dimension d (with :math:`\phi = \phi_d(t)` and the rollout's
    own sampling variances :math:`\Sigma_j = \mathrm{diag}(\sigma_j^2)`):

    * ``w_form="general"``: :math:`W = \phi\phi^\top / (\phi^\top\Sigma_j\phi)` (Eq. 8),
      a full n_basis × n_basis solve per dimension (pseudo-inverse if singular);
    * ``w_form="diagonal"``: :math:`W_{ii} = \phi_i^2 / \sum_k \phi_k^2\sigma_{j,k}^2`,
      "always only one basis function active" (sample 1);
    * ``w_form="simple"``: :math:`W = \Sigma_j^{-1}`; for constant σ it cancels and the
      update is Algorithm 1's :math:`\langle\sum_t\varepsilon_t Q\rangle/\langle\sum_t Q\rangle`
      per parameter, with adaptive σ it is sample 2's
      :math:`\sum_j\sigma_j^{-2}\varepsilon_j R_j / \sum_j\sigma_j^{-2}R_j`.

    Parameters without features (the goals, ``structure.n_extra``) always use the
    simple form with :math:`Q_j(0) = R_j`. Kober's +1e-10 keeps the diagonal
    denominators positive.

    Importance sampling, as in Kober's code (no likelihood ratios): every rollout is
    remembered by its return; an update uses the ``n_best`` best rollouts seen so far,
    dropping those whose return is below ``min_importance`` × the best return (they
    would carry no weight but numerical noise). The mean is updated after every
    :meth:`tell` (one rollout per update).

    Variance adaptation (``adapt_variance=True``, sample 2), after each update, over the
    ``n_variance`` best rollouts with ε from the mean *before* the update, from the
    second rollout on:
    :math:`\sigma_i^2 \leftarrow \sum_j R_j \overline{\varepsilon_{j,i}^2} / \sum_j R_j`,
    clipped to ``variance_clip`` × the initial variance.

    Parameters
    ----------
    theta0 : ndarray, shape (n_params,)
    structure : PolicyStructure, optional
        Its ``features`` are needed for ``w_form`` "general" and "diagonal".
    seed : int or Generator, optional
    sigma : float or ndarray, shape (n_params,)
        Initial exploration standard deviation per parameter, in θ's units (Kober's
        1-D demo: √4000 ≈ 63.2 on DMP weights).
    n_best : int
        Rollouts in the importance sampler (10).
    weighting : {"q", "return"}, optional
        Default "q" when the structure has features, else "return".
    w_form : {"diagonal", "general", "simple"}, optional
        Default "diagonal" when the structure has features, else "simple".
    exploration : {"episode", "step"}
    adapt_variance : bool
    n_variance : int
    variance_clip : (float, float)
    min_importance : float

    Notes
    -----
    Defaults for the WAM Ball-in-a-Cup: ε constant per episode, Q-weighted with the
    diagonal W, 10 best rollouts. The reward there is a single
    :math:`r(t_c)` when the ball passes the rim, so :math:`Q_j(t) = R_j` before
    :math:`t_c` and 0 after: the Q form leaves the basis functions that act only after
    the catch alone instead of averaging their noise in, and is otherwise the return
    form — which is why it is the default rather than the return form.
    Rewards must be >= 0 (:class:`~wamctl.errors.LearningError` otherwise).
    """

    name = "power"
    needs_positive_rewards = True

    def __init__(self, theta0: np.ndarray, structure: PolicyStructure | None = None,
                 seed: int | np.random.Generator | None = None, *, sigma: ArrayLike = 1.0, n_best: int = 10,
                 weighting: str | None = None, w_form: str | None = None, exploration: str = "episode",
                 adapt_variance: bool = False, n_variance: int = 100,
                 variance_clip: tuple[float, float] = (0.1, 10.0), min_importance: float = 1e-10) -> None:
        super().__init__(theta0, structure, seed)
        n = self.theta.size
        has_features = self.structure.features is not None
        self.sigma = as_sigma(sigma, n)
        self.sigma0 = self.sigma.copy()
        self.n_best = positive(n_best, "n_best", integer=True)
        self.weighting = choice(weighting or ("q" if has_features else "return"), "weighting", ("q", "return"))
        self.w_form = choice(w_form or ("diagonal" if has_features else "simple"), "w_form",
                             ("diagonal", "general", "simple"))
        self.exploration = choice(exploration, "exploration", ("episode", "step"))
        self.adapt_variance = bool(adapt_variance)
        self.n_variance = positive(n_variance, "n_variance", integer=True)
        lo, hi = (float(v) for v in variance_clip)
        if not 0 < lo <= 1 <= hi:
            raise ValueError(f"variance_clip must be (low, high) with 0 < low <= 1 <= high, got {variance_clip!r}")
        self.variance_clip = (lo, hi)
        self.min_importance = float(min_importance)
        if not 0 <= self.min_importance < 1:
            raise ValueError(f"min_importance must be in [0, 1), got {min_importance!r}")
        if self.w_form != "simple":
            self._phi, _ = block_features(self.structure)         # (n_dims, T, n_basis)
        elif self.exploration == "step" and self.structure.features is None:
            raise ValueError("exploration='step' needs structure.features (the number of steps)")
        self.memory: list[dict[str, Any]] = []
        self.n_asked = 0

    # ------------------------------------------------------------------ ask / tell
    def ask(self) -> Sample:
        sigma = self.sigma
        index = self.n_asked
        self.n_asked += 1
        info = {"sigma": sigma.tolist()}
        if self.exploration == "episode":
            return Sample(self.theta + sigma * self.rng.standard_normal(sigma.size), index=index, info=info)
        features = self.structure.features
        if features is None:   # pragma: no cover - refused in __init__
            raise ValueError("exploration='step' needs structure.features")
        eps_t = sigma * self.rng.standard_normal((features.shape[0], sigma.size))
        return Sample(self.theta.copy(), eps_t=eps_t, index=index, info=info)

    def tell(self, sample: Sample, rewards: np.ndarray) -> None:
        self._remember(sample, rewards)
        self.n_told += 1
        old = self.theta.copy()
        self.theta = self._update(self.theta)
        if self.adapt_variance and self.n_told > 1:    # as sample 2: not after the first rollout
            self.sigma = self._adapted_sigma(old)

    def observe(self, sample: Sample, rewards: np.ndarray) -> None:
        """Rollout 0 (noise-free, ε = 0) joins the importance sampler like any other.

        Its ε is zero, so it pulls the next means towards the imitation in
        proportion to its return, as in Kober's samples, where the first rollout
        runs the initial parameters without noise.
        """
        self._remember(sample, rewards)
        self.theta = self._update(self.theta)

    def _remember(self, sample: Sample, rewards: np.ndarray) -> None:
        n_steps = None if self.structure.features is None else self.structure.features.shape[0]
        if self.w_form == "simple" and self.exploration == "episode":
            n_steps = None                                     # black-box use: any horizon
        r = check_rewards(rewards, sample, "PoWER", positive=True, n_steps=n_steps)
        sigma = np.asarray(sample.info.get("sigma", self.sigma), dtype=float)
        self.memory.append(self._summarise(sample, r, sigma))
        self.memory.sort(key=lambda rec: -rec["R"])
        del self.memory[max(self.n_best, self.n_variance if self.adapt_variance else 0):]

    # ------------------------------------------------------------------ maths
    def _summarise(self, sample: Sample, r: np.ndarray, sigma: np.ndarray) -> dict[str, Any]:
        r"""Per-rollout sums that make the update cheap for any current θ:
        :math:`a = \sum_t Q W` and :math:`c = \sum_t Q W \theta_{j,t}`, so that
        :math:`\sum_t Q W \varepsilon_{j,t} = c - a\,\theta`."""
        theta_j = np.asarray(sample.params, dtype=float)
        eps_t = None if sample.eps_t is None else np.asarray(sample.eps_t, dtype=float)
        R = episode_return(r)
        q = reward_to_go(r) if self.weighting == "q" else np.full(r.size, R)
        n_w = self.theta.size - self.structure.n_extra
        inv_var = 1.0 / sigma ** 2
        # time-mean of the squared exploration per parameter (for the variance update)
        rec: dict[str, Any] = {"R": R, "params": theta_j.copy(), "index": sample.index}
        rec["eps_mean"] = None if eps_t is None else eps_t.mean(axis=0)
        rec["eps_sq_mean"] = None if eps_t is None else np.mean(eps_t ** 2, axis=0)
        if self.w_form == "simple":
            qsum = q.sum()
            rec["a"] = inv_var * qsum
            rec["c"] = inv_var * (qsum * theta_j if eps_t is None else qsum * theta_j + q @ eps_t)
            return rec
        phi = self._phi                                       # (D, T, B)
        D, T, B = phi.shape
        a = np.empty(self.theta.size)
        c = np.empty(self.theta.size)
        extra = slice(n_w, None)
        a[extra] = inv_var[extra] * R
        c[extra] = inv_var[extra] * R * (theta_j[extra] if eps_t is None else theta_j[extra] + eps_t[:, extra].mean(0))
        var = (sigma[:n_w] ** 2).reshape(D, B)
        denom = np.einsum("dtb,db->dt", phi ** 2, var)        # φᵀΣφ per dimension and step
        denom = np.where(denom > 0, denom, np.inf)            # a step with no active basis adds nothing
        theta_w = theta_j[:n_w].reshape(D, B)
        eps_w = None if eps_t is None else eps_t[:, :n_w].reshape(T, D, B).transpose(1, 0, 2)
        if self.w_form == "diagonal":
            w_diag = phi ** 2 / denom[..., None]              # (D, T, B)
            qa = np.einsum("t,dtb->db", q, w_diag)
            a[:n_w] = qa.ravel()
            cw = qa * theta_w
            if eps_w is not None:
                cw = cw + np.einsum("t,dtb,dtb->db", q, w_diag, eps_w)
            c[:n_w] = cw.ravel()
            rec["a"], rec["c"] = a, c
            return rec
        # general: A_d = Σ_t q_t φφᵀ/(φᵀΣφ), c_d = A_d θ_d (+ Σ_t q_t φ (φᵀε_t)/(φᵀΣφ))
        scaled = phi * (q / denom)[..., None]                 # q_t φ/(φᵀΣφ), (D, T, B)
        A = np.einsum("dtb,dtc->dbc", scaled, phi)
        cw = np.einsum("dbc,dc->db", A, theta_w)
        if eps_w is not None:
            cw = cw + np.einsum("dtb,dt->db", scaled, np.einsum("dtc,dtc->dt", phi, eps_w))
        rec["A"], rec["a_extra"], rec["c"] = A, a[extra], np.concatenate([cw.ravel(), c[extra]])
        return rec

    def _kept(self) -> list[dict[str, Any]]:
        best = self.memory[: self.n_best]
        if not best:
            return best
        floor = self.min_importance * best[0]["R"]
        return [rec for rec in best if rec["R"] > 0 and rec["R"] >= floor]

    def _update(self, theta: np.ndarray) -> np.ndarray:
        kept = self._kept()
        if not kept:
            return theta
        c = sum(rec["c"] for rec in kept)
        if self.w_form != "general":
            a = sum(rec["a"] for rec in kept)
            return theta + (c - a * theta) / (a + DENOMINATOR_EPS)
        D, _, B = self._phi.shape
        n_w = D * B
        A = sum(rec["A"] for rec in kept)
        a_extra = sum(rec["a_extra"] for rec in kept)
        new = theta.copy()
        theta_w = theta[:n_w].reshape(D, B)
        rhs = c[:n_w].reshape(D, B) - np.einsum("dbc,dc->db", A, theta_w)
        new[:n_w] = (theta_w + np.einsum("dbc,dc->db", np.linalg.pinv(A), rhs)).ravel()
        new[n_w:] = theta[n_w:] + (c[n_w:] - a_extra * theta[n_w:]) / (a_extra + DENOMINATOR_EPS)
        return new

    def _adapted_sigma(self, mean_before: np.ndarray) -> np.ndarray:
        recs = self.memory[: self.n_variance]
        weights = np.array([rec["R"] for rec in recs])
        if weights.sum() <= 0:
            return self.sigma
        # time-mean of (θ_j + ε_{j,t} - θ)²; for constant ε just (θ_j - θ)²
        eps_sq = np.array([(rec["params"] - mean_before) ** 2 if rec["eps_sq_mean"] is None
                           else (rec["params"] - mean_before) ** 2
                           + 2 * (rec["params"] - mean_before) * rec["eps_mean"] + rec["eps_sq_mean"]
                           for rec in recs])
        var = weights @ eps_sq / weights.sum()
        lo, hi = self.variance_clip
        var = np.clip(var, lo * self.sigma0 ** 2, hi * self.sigma0 ** 2)
        return np.sqrt(var)

    # ------------------------------------------------------------------ resume
    def state_dict(self) -> dict[str, Any]:
        state = super().state_dict()
        state.update(sigma=self.sigma.copy(), n_asked=self.n_asked, memory=to_state(self.memory))
        return state

    def load_state_dict(self, state: dict[str, Any]) -> None:
        super().load_state_dict(state)
        self.sigma = np.array(state["sigma"], dtype=float)
        self.n_asked = int(state["n_asked"])
        self.memory = to_state(list(state["memory"]))
