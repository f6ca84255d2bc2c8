"""Base parameters, ordinary and weighted least squares, Gautier's relative standard deviations,
and a physically constrained refinement, all from per-actuator normal equations.

Method (Gautier & Khalil, "Direct calculation of minimum set of inertial parameters of serial
robots", IEEE T-RA 1990; Gautier, "Numerical calculation of the base inertial parameters of
robots", J. Robotic Systems 1991; Gautier, "Dynamic identification of robots with power model",
ICRA 1997; Swevers et al., IEEE Control Systems 2007):

1. Base parameters: pivoted QR of the column-scaled regressor on the actual data (done on a square
   root of its Gram matrix, which has the same R). Columns whose part independent of the columns
   before them is below ``RANK_TOLERANCE`` of their norm are dependent: Y_D = Y_B beta, and only
   the combinations theta_B + beta theta_D are identifiable. An independent parameter takes part
   in such a combination when its column carries more than ``COMBINATION_TOLERANCE`` of the
   dependent column on the scaled regressor (a dimensionless test of the log's geometry alone: it
   depends neither on the force noise nor on the input file's values). Every parameter taking
   part in a combination is reported unidentifiable, keeps its prior (input file) value, and the
   combination is stated with its estimate. An independent parameter below the tolerance is
   identified with the dependent parameters held at their input values (its estimate moves by
   beta times their error).
2. Ordinary least squares on the base parameters; per-actuator noise sigma_j^2 = RSS_j / (N - r/6)
   from its residuals; weighted least squares with weights 1/sigma_j (twice, re-estimating sigma).
3. Covariance (sum_j G_j / sigma_j^2)^-1, standard deviations, relative standard deviations
   100 sigma_i / |theta_i| % (Gautier); parameters above ``POORLY_DETERMINED_RELATIVE_STD`` are named.
   These count the force noise only, not errors of the regressor itself, which the condition
   number amplifies: above ``HIGH_CONDITION_NUMBER`` the output says so (``ill_conditioned``).
4. Refinement with ``jax.scipy.optimize.minimize`` (BFGS) of the weighted residual (exactly the
   quadratic form of the normal equations, since Q is linear in theta) with masses and friction
   coefficients >= 0 through theta_i = c_i phi_i^2, started from the weighted LS solution, then
   polished exactly on the active set BFGS found (checked against the KKT conditions). Only
   needed when the LS solution has a negative mass or friction (e.g. a true zero plus noise).
5. Optional Gaussian prior on the masses (``prior_std``; MAP, i.e. ridge regression toward the
   input file's values, Bayesian linear regression with known noise): the per-actuator weights
   1/sigma_j^2 of step 2 (from the data alone) are kept, and the posterior of every parameter
   that is base-independent or has a prior is
       H = sum_j G_j / sigma_j^2 + P,  theta_MAP = H^-1 (sum_j b_j / sigma_j^2 + P theta_prior),
   covariance H^-1, P = diag(1 / prior_std^2) (0 without a prior). Parameters that are
   dependent and have no prior (e.g. the friction of an actuator that never moves) keep their
   input value. The base-parameter analysis, ``identifiable`` / ``unidentifiable`` and the
   identified combinations stay those of the log alone: a key the log cannot determine is still
   listed as unidentifiable, and its value and std are then the posterior's (supplied by the
   prior, corrected along the combination the log does determine). Estimates whose posterior
   std exceeds ``PRIOR_DOMINATED_RATIO`` x their prior std are named ``prior_dominated``.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import jax.scipy.optimize
import numpy as np
import scipy.linalg

from ttrs_jax.errors import ExcitationError, InputError
from ttrs_jax.parameters import N_PARAMETERS, PARAMETER_NAMES, PARAMETER_UNITS

from .regressor import NormalEquations

RANK_TOLERANCE = 1e-4
"""Relative size |R_kk| / |R_00| of the scaled pivoted-QR diagonal below which a column is dependent."""
COMBINATION_TOLERANCE = 0.2
"""An independent parameter k takes part in the combination of a dependent parameter l (and is
unidentifiable) when |beta_kl| |Y_k| / |Y_l| > COMBINATION_TOLERANCE: on the column-scaled
regressor, column k carries more than this share of the (unit-norm) dependent column l. Two
collinear columns give 1."""
# Above the spurious couplings that encoder noise adds to an exact dependence (results.md).
POORLY_DETERMINED_RELATIVE_STD = 10.0
"""Relative standard deviation [%] above which an identifiable parameter is named poorly determined."""
HIGH_CONDITION_NUMBER = 1000.0
"""Condition number of the column-scaled base regressor above which the output cautions that the
std may understate the error. They count the force noise (and what the residuals show) only;
errors of the regressor itself (encoder quantisation, filtered derivatives) are not random
across the columns and are amplified by the condition number (benchmarks/results.md,
identification notes)."""
PRIOR_DOMINATED_RATIO = 0.5
"""With a prior, an estimate whose posterior std exceeds this fraction of its prior std is named
prior-dominated (the log reduced the prior's variance by less than a factor 4)."""


@dataclasses.dataclass(frozen=True)
class BaseParameters:
    """independent [r] and dependent [21 - r] parameter indices (pivot order), beta [r, 21 - r]
    in physical units (Y_D = Y_B beta: base parameter k = theta_B[k] + beta[k] . theta_D) and
    beta_scaled [r, 21 - r] the same on the column-scaled regressor (dimensionless),
    scaled_diagonal [21] |R_kk|/|R_00|."""

    independent: np.ndarray
    dependent: np.ndarray
    beta: np.ndarray
    beta_scaled: np.ndarray
    scaled_diagonal: np.ndarray

    @property
    def rank(self) -> int:
        return int(self.independent.size)

    @property
    def coupled(self) -> np.ndarray:
        """[r, 21 - r] bool: independent k takes part in the combination of dependent l
        (|beta_scaled| > COMBINATION_TOLERANCE)."""
        return np.abs(self.beta_scaled) > COMBINATION_TOLERANCE

    @property
    def involved(self) -> np.ndarray:
        """[21] bool: dependent, or independent and in a combination (unidentifiable)."""
        involved = np.zeros(self.scaled_diagonal.size, dtype=bool)
        involved[self.dependent] = True
        involved[self.independent[self.coupled.any(axis=1)]] = True
        return involved


def base_parameters(gram: np.ndarray, tolerance: float = RANK_TOLERANCE) -> BaseParameters:
    """Base parameters from the Gram matrix G = Y^T Y [P, P] of the stacked regressor (P = 21 for
    the lumped parameters; any P works)."""
    gram = np.asarray(gram, dtype=float)
    norms = np.sqrt(np.maximum(np.diag(gram), 0.0))
    excited = norms > 1e-8 * max(norms.max(), 1e-300)  # else never excited
    scale = np.where(excited, norms, 1.0)
    scaled = gram / np.outer(scale, scale)
    scaled[~excited, :] = 0.0
    scaled[:, ~excited] = 0.0
    w, v = np.linalg.eigh(scaled)
    root = np.sqrt(np.maximum(w, 0.0))[:, None] * v.T  # root^T root = scaled
    _, r, piv = scipy.linalg.qr(root, pivoting=True)
    diag = np.abs(np.diag(r))
    relative = diag / max(diag[0], 1e-300)
    rank = int(np.sum(relative > tolerance))
    independent, dependent = piv[:rank], piv[rank:]
    beta_scaled = (
        scipy.linalg.solve_triangular(r[:rank, :rank], r[:rank, rank:])
        if rank else np.zeros((0, dependent.size))
    )
    beta = beta_scaled / scale[independent][:, None] * scale[dependent][None, :]
    scaled_diagonal = np.empty(gram.shape[0])
    scaled_diagonal[piv] = relative
    return BaseParameters(independent, dependent, beta, beta_scaled, scaled_diagonal)


@dataclasses.dataclass(frozen=True)
class Combination:
    """An identified linear combination of unidentifiable parameters:
    value = sum_k coefficients[k] * theta[names[k]], with its standard deviation."""

    names: tuple[str, ...]
    coefficients: tuple[float, ...]
    value: float
    std: float
    unit: str

    def text(self) -> str:
        terms = [self.names[0]]
        for c, n in zip(self.coefficients[1:], self.names[1:], strict=True):
            terms.append(f"{'+' if c >= 0 else '-'} {abs(c):.6g} * {n}")
        return f"{' '.join(terms)} = {self.value:.6g} +- {self.std:.2g} {self.unit}"


@dataclasses.dataclass(frozen=True)
class Estimate:
    """Result of :func:`estimate` (all [21] arrays in the order of PARAMETER_NAMES).

    theta: values for the output file (refined; prior value where unidentifiable).
    theta_linear: weighted LS value (prior value where unidentifiable). std: standard deviations
    (inf where unidentifiable). relative_std: 100 std / |theta| [%]. identifiable: bool.
    combinations: identified combinations of unidentifiable parameters. noise_std [6]: sigma_j
    from the WLS residuals [N]. residual_rms [6]: RMS residual per actuator on the fit data [N].
    condition_number: of the column-scaled base regressor. covariance: [21, 21] (zero rows and
    columns where unidentifiable). refinement: a sentence about the constrained refinement.

    With a mass prior: prior_std [21] (inf where no prior), theta / theta_linear / std /
    covariance are the posterior's (finite also for unidentifiable masses, which the prior
    supplies), identifiable / combinations / condition_number stay those of the log alone, and
    predictions use theta itself (without a prior: the base-parameter model). prior_std is None
    without a prior.
    """

    theta: np.ndarray
    theta_linear: np.ndarray
    std: np.ndarray
    relative_std: np.ndarray
    identifiable: np.ndarray
    combinations: tuple[Combination, ...]
    noise_std: np.ndarray
    residual_rms: np.ndarray
    condition_number: float
    covariance: np.ndarray
    base: BaseParameters
    theta_base: np.ndarray
    refinement: str
    prior_std: np.ndarray | None = None

    @property
    def prior_dominated(self) -> tuple[str, ...]:
        """Keys whose posterior std exceeds PRIOR_DOMINATED_RATIO x their prior std (() without a
        prior): the value comes mostly from the input file, not from the log."""
        if self.prior_std is None:
            return ()
        return tuple(
            n for n, s, p in zip(PARAMETER_NAMES, self.std, self.prior_std, strict=True)
            if np.isfinite(p) and not s <= PRIOR_DOMINATED_RATIO * p
        )

    @property
    def unidentifiable(self) -> tuple[str, ...]:
        return tuple(n for n, ok in zip(PARAMETER_NAMES, self.identifiable, strict=True) if not ok)

    @property
    def ill_conditioned(self) -> bool:
        """Condition number above HIGH_CONDITION_NUMBER: the std may understate the error."""
        return not self.condition_number <= HIGH_CONDITION_NUMBER

    @property
    def poorly_determined(self) -> tuple[str, ...]:
        return tuple(
            n for n, ok, rel in zip(PARAMETER_NAMES, self.identifiable, self.relative_std, strict=True)
            if ok and not rel <= POORLY_DETERMINED_RELATIVE_STD
        )

    @property
    def prediction_theta(self) -> np.ndarray:
        """[21] whose Y theta is the model's prediction: theta with a prior; else the base
        parameters' values on the independent columns and 0 on the dependent ones (the
        unidentifiable parameters' file values would not reproduce the fitted combinations)."""
        if self.prior_std is not None:
            return np.asarray(self.theta, dtype=float)
        theta = np.zeros(N_PARAMETERS)
        theta[self.base.independent] = self.theta_base
        return theta

    def residual_sum_of_squares(self, normal: NormalEquations) -> np.ndarray:
        """Per-actuator RSS [6] of the base model on another segment's normal equations."""
        return normal.residual_sum_of_squares(self.prediction_theta)

    def predicted_forces(self, regressor_samples: np.ndarray) -> np.ndarray:
        """Q [N, 6] from a regressor [N, 6, 21] with the base-parameter model."""
        return regressor_samples @ self.prediction_theta


def scaled_solve(h: np.ndarray, rhs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(H^-1 rhs [P], H^-1 [P, P], symmetrised) for a symmetric positive definite H [P, P]:
    Cholesky on the column-scaled S H S, S = diag(H)^-1/2, so that parameters of very different
    units (kg, N, N s/m) do not set the round-off."""
    s = 1.0 / np.sqrt(np.diag(h))
    hs = h * np.outer(s, s)
    x = s * scipy.linalg.cho_solve(scipy.linalg.cho_factor(hs), s * rhs)
    cov = scipy.linalg.inv(hs) * np.outer(s, s)
    return x, 0.5 * (cov + cov.T)


def relative_std(std, value, where=True) -> np.ndarray:
    """100 std / |value| [%] (Gautier's relative standard deviation), inf where not ``where``
    and where it is undefined (std and value both 0)."""
    with np.errstate(divide="ignore", invalid="ignore"):
        relative = np.where(where, 100.0 * np.asarray(std) / np.abs(value), np.inf)
    return np.where(np.isnan(relative), np.inf, relative)


def scaled_condition_number(gram: np.ndarray, columns) -> float:
    """Condition number of the column-scaled regressor restricted to ``columns`` (indices), from
    its Gram matrix [P, P] (sqrt of the scaled Gram matrix's condition number)."""
    g = gram[np.ix_(columns, columns)]
    s = np.sqrt(np.diag(g))
    with np.errstate(divide="ignore", invalid="ignore"):
        return float(np.sqrt(np.linalg.cond(g / np.outer(s, s))))


def weighted_least_squares(normal: NormalEquations, free, fixed=(), fixed_values=()):
    """OLS, then two per-actuator WLS passes with sigma_j from the previous residuals
    (dof = N - P/6), on the columns ``free`` (indices) of ``normal``, the columns ``fixed``
    (indices) held at ``fixed_values``.

    Returns (values [P], information H = sum_j G_j / sigma_j^2 [P, P], covariance H^-1,
    sigma [6], residual sums of squares [6]); solves are column-scaled.
    """
    free, fixed = np.asarray(free, dtype=int), np.asarray(fixed, dtype=int)
    fixed_values = np.asarray(fixed_values, dtype=float)
    gram = normal.gram[:, free][:, :, free]
    mom, energy = normal.moment[:, free], normal.energy
    if fixed.size:
        mom = mom - normal.gram[:, free][:, :, fixed] @ fixed_values
        energy = energy - 2 * normal.moment[:, fixed] @ fixed_values + np.einsum(
            "jpq,p,q->j", normal.gram[:, fixed][:, :, fixed], fixed_values, fixed_values)
    dof = max(normal.count - free.size / 6.0, 1.0)

    def solve(sigma):
        h = np.einsum("j,jpq->pq", 1.0 / sigma**2, gram)
        t, cov = scaled_solve(h, np.einsum("j,jp->p", 1.0 / sigma**2, mom))
        return t, h, cov

    def rss(t):
        return np.maximum(energy - 2 * mom @ t + np.einsum("jpq,p,q->j", gram, t, t), 0.0)

    sigma = np.ones(6)
    t, h, cov = solve(sigma)
    for _ in range(2):
        sigma = np.sqrt(rss(t) / dof)
        sigma = np.maximum(sigma, 1e-12 * max(sigma.max(), 1e-300))
        t, h, cov = solve(sigma)
    return t, h, cov, sigma, rss(t)


def _refine(theta_hat, info, positive, std, names):
    """Minimise 0.5 (t - t_hat)^T info (t - t_hat) (= weighted RSS / 2 + const) subject to
    t_i >= 0 where ``positive``, by t_i = c_i phi_i^2 (BFGS, jax.scipy)."""
    scale = np.maximum(np.abs(theta_hat), np.maximum(std, 1e-12))
    if np.all(theta_hat[positive] >= 0):
        return theta_hat, "not needed: the weighted LS solution is physical (all values >= 0)"
    dtype = jnp.asarray(1.0).dtype
    c = jnp.asarray(scale, dtype)
    pos = jnp.asarray(positive)
    t_hat = jnp.asarray(theta_hat, dtype)
    a_np = info * np.outer(scale, scale)  # cost in units of c
    # Normalised to an O(1) cost (same minimiser): with a nearly noise-free log 1/sigma^2 is huge
    # and BFGS's line search on the raw cost diverges.
    cost_scale = float(np.trace(a_np)) / len(a_np)
    a = jnp.asarray(a_np / cost_scale, dtype)

    def to_theta(phi):
        return jnp.where(pos, phi**2, phi) * c

    def cost(phi):
        d = (to_theta(phi) - t_hat) / c
        return 0.5 * d @ a @ d

    start = np.where(positive, np.sqrt(np.maximum(theta_hat, 1e-3 * scale) / scale), theta_hat / scale)
    result = jax.scipy.optimize.minimize(cost, jnp.asarray(start, dtype), method="BFGS",
                                         options={"maxiter": 500})
    theta = np.asarray(to_theta(result.x), dtype=float)
    clipped_start = np.where(positive, np.maximum(theta_hat, 0.0), theta_hat)

    def quadratic(t):
        d = t - theta_hat
        return 0.5 * d @ info @ d

    if not np.all(np.isfinite(theta)) or quadratic(theta) > quadratic(clipped_start):
        theta = clipped_start  # BFGS did worse than plain clipping: never return its divergence
    # phi^2 approaches a bound slowly (zero gradient at phi = 0): polish on the active set found
    # by BFGS, solving the quadratic exactly with those parameters at 0 (kept if still >= 0).
    active = positive & (theta < std)
    free = ~active
    if active.any() and free.any():
        polished = np.zeros_like(theta)
        polished[free] = theta_hat[free] + np.linalg.solve(
            info[np.ix_(free, free)], info[np.ix_(free, active)] @ theta_hat[active])
        gradient = info @ (polished - theta_hat)  # KKT: >= 0 on the active bounds
        # Kept only if it is feasible, satisfies the KKT sign conditions and really lowers the
        # cost (an ill-conditioned information matrix, e.g. a noise-free log, can break the solve).
        if (np.all(np.isfinite(polished)) and np.all(polished[positive] >= 0)
                and np.all(gradient[active] >= -1e-9 * np.abs(gradient).max())
                and quadratic(polished) <= quadratic(theta)):
            theta = polished
    clipped = [names[i] for i in np.flatnonzero(positive & (theta_hat < 0))]
    return theta, (f"BFGS with theta = c phi^2 moved {', '.join(clipped)} from negative LS values "
                   f"to >= 0 (cost increase {float(result.fun) * cost_scale:.3g} in units of sigma^2, "
                   f"{int(result.nit)} iterations)")


def _excitation_error(base: BaseParameters, why: str = "") -> ExcitationError:
    why = why or "every parameter is unobservable or confounded"
    return ExcitationError(
        f"log too poorly excited to identify anything: {why} (regressor rank {base.rank} of "
        f"{N_PARAMETERS}); use a faster motion that moves every actuator"
    )


def estimate(normal: NormalEquations, prior_theta, tolerance: float = RANK_TOLERANCE,
             prior_std=None) -> Estimate:
    """Identify the parameters from a segment's per-actuator normal equations.

    prior_theta [21]: the input robot file's values, kept for unidentifiable parameters.
    prior_std [21] or None: standard deviations of a Gaussian prior centred on prior_theta
    (inf: no prior on that parameter; > 0 elsewhere); see step 5 of the module doc. None (the
    default) gives the estimate of the log alone. Raises :class:`ExcitationError` when no
    single parameter is identifiable from the log alone (a prior does not change that).
    """
    est = _data_estimate(normal, prior_theta, tolerance)
    if prior_std is None:
        return est
    return _posterior(est, normal, prior_theta, prior_std)


def _data_estimate(normal: NormalEquations, prior_theta, tolerance: float) -> Estimate:
    """The estimate of the log alone (steps 1-4 of the module doc)."""
    prior_theta = np.asarray(prior_theta, dtype=float)
    total = normal.gram.sum(axis=0)
    base = base_parameters(total, tolerance)
    if base.rank == 0:
        raise _excitation_error(base)
    b_idx = base.independent
    n = normal.count
    theta_b, info, cov_b, sigma, rss = weighted_least_squares(normal, b_idx)
    std_b = np.sqrt(np.maximum(np.diag(cov_b), 0.0))

    d_idx = base.dependent
    in_combination = base.coupled
    identifiable = ~base.involved
    if not identifiable.any():
        raise _excitation_error(base)
    positive = identifiable[b_idx]  # only physical parameters are constrained
    # base value = theta_B + beta theta_D: with theta_D at its prior value,
    shift = base.beta @ prior_theta[d_idx] if d_idx.size else np.zeros(b_idx.size)
    theta_ref, refinement = _refine(theta_b - shift, info, positive, std_b,
                                    [PARAMETER_NAMES[i] for i in b_idx])
    theta_ref_base = theta_ref + shift

    theta = prior_theta.copy()
    theta_linear = prior_theta.copy()
    std = np.full(N_PARAMETERS, np.inf)
    covariance = np.zeros((N_PARAMETERS, N_PARAMETERS))
    sel = b_idx[positive]
    theta[sel] = theta_ref[positive]
    theta_linear[sel] = (theta_b - shift)[positive]
    std[sel] = std_b[positive]
    covariance[np.ix_(sel, sel)] = cov_b[np.ix_(positive, positive)]
    relative = relative_std(std, theta, identifiable)
    if not np.any(relative <= 100.0):
        raise _excitation_error(base, "no parameter is determined to better than 100 %")

    combinations = []
    for k, i in enumerate(b_idx):
        if identifiable[i]:
            continue
        terms = [(PARAMETER_NAMES[i], 1.0)] + [
            (PARAMETER_NAMES[d_idx[l]], float(base.beta[k, l]))
            for l in np.argsort(d_idx) if in_combination[k, l]
        ]
        combinations.append(Combination(
            names=tuple(t[0] for t in terms), coefficients=tuple(t[1] for t in terms),
            value=float(theta_ref_base[k]), std=float(std_b[k]), unit=PARAMETER_UNITS[i]))
    cond = scaled_condition_number(normal.gram.sum(axis=0), b_idx)
    return Estimate(
        theta=theta, theta_linear=theta_linear, std=std, relative_std=relative,
        identifiable=identifiable, combinations=tuple(combinations), noise_std=sigma,
        residual_rms=np.sqrt(rss / n), condition_number=cond, covariance=covariance, base=base,
        theta_base=theta_ref_base, refinement=refinement,
    )


def _posterior(est: Estimate, normal: NormalEquations, prior_theta, prior_std) -> Estimate:
    """Gaussian posterior (MAP, covariance) with the data-only weights of ``est`` (step 5)."""
    prior_theta = np.asarray(prior_theta, dtype=float)
    prior_std = np.asarray(prior_std, dtype=float)
    if prior_std.shape != (N_PARAMETERS,) or np.any(np.isnan(prior_std)) or np.any(prior_std <= 0):
        raise InputError(f"prior_std must be {N_PARAMETERS} values > 0 (inf: no prior)")
    has_prior = np.isfinite(prior_std)
    free = has_prior.copy()
    free[est.base.independent] = True
    fixed = ~free
    w = 1.0 / est.noise_std**2
    gram = np.einsum("j,jpq->pq", w, normal.gram)
    moment = np.einsum("j,jp->p", w, normal.moment)
    precision = np.where(has_prior, 1.0 / np.where(has_prior, prior_std, 1.0) ** 2, 0.0)
    h = gram[np.ix_(free, free)] + np.diag(precision[free])
    rhs = (moment[free] - gram[np.ix_(free, fixed)] @ prior_theta[fixed]
           + precision[free] * prior_theta[free])
    t_map, cov = scaled_solve(h, rhs)
    std_f = np.sqrt(np.maximum(np.diag(cov), 0.0))
    names = [n for n, f in zip(PARAMETER_NAMES, free, strict=True) if f]
    t_ref, refinement = _refine(t_map, h, np.ones(t_map.size, dtype=bool), std_f, names)
    theta, theta_linear = prior_theta.copy(), prior_theta.copy()
    theta[free], theta_linear[free] = t_ref, t_map
    std = np.full(N_PARAMETERS, np.inf)
    std[free] = std_f
    covariance = np.zeros((N_PARAMETERS, N_PARAMETERS))
    covariance[np.ix_(free, free)] = cov
    relative = relative_std(std, theta, free)
    rss = np.maximum(normal.residual_sum_of_squares(theta), 0.0)
    return dataclasses.replace(
        est, theta=theta, theta_linear=theta_linear, std=std, relative_std=relative,
        covariance=covariance, residual_rms=np.sqrt(rss / normal.count),
        refinement=refinement.replace("weighted LS", "MAP (weighted LS + mass prior)")
        .replace("negative LS", "negative MAP"),
        prior_std=prior_std,
    )


def cramer_rao_std(regressor_samples: np.ndarray, noise_std) -> np.ndarray:
    """Cramer-Rao bound on the standard deviations [21] of an unbiased estimate, for Gaussian
    force noise of std noise_std [6] (or a scalar) and the exact regressor [N, 6, 21]."""
    sigma = np.broadcast_to(np.asarray(noise_std, dtype=float), (6,))
    info = np.einsum("j,njp,njq->pq", 1.0 / sigma**2, regressor_samples, regressor_samples)
    return np.sqrt(np.diag(np.linalg.inv(info)))
