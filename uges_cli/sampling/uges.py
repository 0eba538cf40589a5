"""UGES: Uncertainty-Guided Expert Sampling (Kumar & Kuzovkin 2022, Algorithm 1), and its rules.

Each step the sampler compares an uncertainty signal with a threshold eps and
answers D_SOA (below) or D_H (at or above). Five rules for the signal and eps
(``--threshold``):

``detrended`` (the default)
    *Signal*: as for ``quantile`` below, the relative spread ``u`` of the
    ensemble on the candidate D_SOA batch, measured before the update; then its
    trend is taken out: ``d = log u - L``, where ``L`` is an exponential moving
    average of ``log u`` over the previous steps (half-life ``window / 10``
    steps, bias-corrected at the start). *eps*: the ``quantile`` of ``d`` over
    the last ``window`` steps; *budget* as for ``quantile``. Why: as the ensemble
    converges ``u`` falls steadily (0.34 to 0.04 over 2,000 Monolith steps), and
    a falling value rarely exceeds the quantile of its own recent past, so
    ``quantile`` asked for D_H in about 1.5% of its steps. ``d`` asks "is this
    batch more uncertain than the ensemble currently is about D_SOA data?",
    which stays meaningful while the level moves: on a stationary, rising or
    falling signal alike the share is about ``1 - quantile``, decisions are
    about independent, and any common factor of ``u`` (or of sigma and Q, the
    reward scale) cancels. The other side of that: its share is about
    ``1 - quantile`` *whatever* the signal does (about 0.2 of 4,000 batches on
    i.i.d. noise, on a signal falling tenfold, and on one ten times higher for its
    first 300 steps alike), so where the expert batches fall is decided by the
    signal but how many is a schedule; ``calibrated`` is the rule whose share moves.
``calibrated``
    *Signal*: the relative spread ``u`` on the candidate D_SOA batch, as for
    ``quantile``, with no trend taken out. *eps*: calibrated once, then held:
    over the first ``calibration_steps`` steps the sampler only collects ``u``
    (each of those steps takes D_H with probability ``1 - quantile``, drawn from
    the sampler's own seeded generator, so calibration neither starves the
    learner of D_H nor lets an untrained threshold decide), and eps becomes the
    ``quantile`` of those values. From then on an expert batch comes when
    ``u > eps``. Algorithm 1's fixed threshold made scale-free: eps is in the
    units of the run's own early signal rather than of Q, so any common factor
    of sigma and Q cancels as in ``quantile``. Because eps does not follow the
    signal, the share does: about ``1 - quantile`` while the ensemble is as
    uncertain as at the start, falling as it converges, rising if it grows less
    sure. *Budget*: none unless ``--expert-budget`` is given.
``quantile``
    *Signal*: before the update, the learner measures the ensemble on the
    candidate D_SOA batch, the batch it would train on if this step goes to
    D_SOA (a :data:`~uges_cli.sampling.base.Probe`). The signal is the relative
    spread ``u = sigma / (sigma + mean |Q|)``, in [0, 1): it does not grow with
    the values as they propagate, it does not depend on the reward scale (any
    common factor of sigma and Q cancels), and because the probe always looks
    at D_SOA data, it does not report which pool was drawn last.
    *eps*: the ``quantile`` (e.g. 0.8) of the signal over the last ``window``
    probes, so an expert batch comes when the ensemble is more uncertain about
    the data it is about to learn from than it was for most recent batches.
    *Budget*: the expert share over the last ``window`` decisions (fewer at the
    start), this one included, never exceeds ``budget``; an expert wish beyond
    it gets the candidate D_SOA batch. On a stationary signal the share is about
    ``1 - quantile``, the decisions are independent of each other (no
    alternation, no lock-in) and the budget rarely binds; on a rising signal the
    budget caps the share; on a falling one (a converging ensemble) it seldom
    asks for D_H, which is what ``detrended`` corrects.
``<number>`` (Algorithm 1 literally)
    sigma of the batch just trained on (from the update's own forward pass), in
    units of Q, against the fixed eps (the paper used 16 in all environments).
    Depends on the reward scale by construction.
``running-mean`` (also spelled ``auto``)
    sigma of the batch just trained on against ``scale`` x its own running mean
    (an exponential moving average with half-life ``halflife`` steps). It
    reacts to sigma's trend rather than its level and to the pool trained on
    last: on a steady signal it alternates pools, on a rising one it locks into
    D_H. It is the baseline the trend-free rules are compared with.

Choices for every rule: sigma is the population std over the M members of Q(s, a)
(QR critics: the mean over quantiles), Algorithm 1's sqrt(sigma^2); with one
critic it is always 0, so :func:`~uges_cli.sampling.make_sampler` refuses UGES
with fewer than 2 critics. Before any sigma is known (the first step) the
literal rules take D_H, as the untrained ensemble is most uncertain then.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass
from typing import Any

import numpy as np

from uges_cli.errors import UsageError
from uges_cli.sampling.base import Probe, Sampler

RULES = ("detrended", "quantile", "calibrated", "fixed", "running-mean")
#: ``--threshold`` words and the rule each selects (``auto`` is a synonym of ``running-mean``).
THRESHOLD_WORDS = {"detrended": "detrended", "quantile": "quantile", "calibrated": "calibrated",
                   "running-mean": "running-mean", "auto": "running-mean"}
#: Rules that probe the candidate D_SOA batch before the update.
PROBING_RULES = ("detrended", "quantile", "calibrated")
#: ``detrended``: the half-life of the level ``L`` is this fraction of ``window``.
LEVEL_HALFLIFE_OF_WINDOW = 0.1
#: ``detrended``: the smallest relative spread taken as is (log 0 would be -inf).
_MIN_SIGNAL = 1e-12
#: The budget each rule has when none is given: the literal rules have none (1.0).
#: ``calibrated`` has none either: its share is meant to move with the signal.
DEFAULT_BUDGET = {"detrended": 0.25, "quantile": 0.25, "calibrated": 1.0, "fixed": 1.0, "running-mean": 1.0}


@dataclass
class Threshold:
    """UGES's rule and threshold eps (see the module docstring).

    Attributes:
        value: a fixed eps in units of Q (rule ``fixed``), or None.
        scale, halflife: ``running-mean``: expert when sigma >= scale x EMA(sigma).
        rule: ``fixed`` when ``value`` is given, else ``running-mean``, ``quantile``, ``detrended``
            or ``calibrated``.
        quantile, window: ``quantile`` / ``detrended``: eps = this quantile of the last ``window`` signals;
            ``calibrated``: of the first ``calibration_steps`` signals.
        budget: the most expert share allowed over the last ``window`` decisions
            (None: the rule's default, :data:`DEFAULT_BUDGET`).
        calibration_steps: ``calibrated``: steps of signal eps is calibrated on before it is held.
    """

    value: float | None = None
    scale: float = 1.0
    halflife: float = 1000.0
    rule: str = ""
    quantile: float = 0.8
    window: int = 500
    budget: float | None = None
    calibration_steps: int = 200

    def __post_init__(self) -> None:
        if self.value is not None:
            self.rule = "fixed"
        elif self.rule in ("", "fixed"):
            self.rule = "running-mean"
        if self.rule not in RULES:
            raise UsageError(f"unknown UGES rule {self.rule!r} (known: {', '.join(RULES)})")
        if self.budget is None:
            self.budget = DEFAULT_BUDGET[self.rule]

    @classmethod
    def parse(cls, text: str | float, scale: float = 1.0, halflife: float = 1000.0, *,
              quantile: float = 0.8, window: int = 500, budget: float | None = None,
              calibration_steps: int = 200) -> "Threshold":
        """``detrended``, ``quantile``, ``calibrated``, ``running-mean`` (or its synonym ``auto``), or a number > 0.

        Raises:
            UsageError: anything else, or a parameter out of range.
        """
        if not (0.0 < quantile < 1.0):
            raise UsageError(f"--uges-quantile must be in (0, 1), got {quantile}")
        if isinstance(window, bool) or int(window) != window or window < 2:
            raise UsageError(f"--uges-window must be a whole number >= 2, got {window}")
        if isinstance(calibration_steps, bool) or int(calibration_steps) != calibration_steps or calibration_steps < 1:
            raise UsageError(f"--calibration-steps must be a whole number >= 1, got {calibration_steps}")
        if budget is not None and not (0.0 < budget <= 1.0):
            raise UsageError(f"--expert-budget must be in (0, 1], got {budget}")
        # Checked with every rule, also those that do not read it (one policy: every value is checked).
        if not (scale > 0 and math.isfinite(scale)):
            raise UsageError(f"--threshold-scale must be a positive number, got {scale}")
        extra = dict(quantile=float(quantile), window=int(window), budget=budget,
                     calibration_steps=int(calibration_steps))
        word = text.strip().lower() if isinstance(text, str) else None
        if word in THRESHOLD_WORDS:
            rule = THRESHOLD_WORDS[word]
            return cls(None, scale, halflife, rule=rule, **extra)
        try:
            v = float(text)
        except (TypeError, ValueError):
            v = math.nan
        if not (v > 0 and math.isfinite(v)):
            raise UsageError(f"--threshold must be detrended, quantile, calibrated, running-mean (auto) or a positive "
                             f"number (eps in units of Q), got {text!r}")
        return cls(v, scale, halflife, **extra)

    @property
    def level_halflife(self) -> float:
        """``detrended``: the half-life, in steps, of the moving level of log u."""
        return LEVEL_HALFLIFE_OF_WINDOW * self.window

    def describe(self) -> str:
        """One line for reports and logs."""
        cap = "" if self.budget >= 1.0 else f", expert budget {self.budget:g}"
        if self.rule == "detrended":
            return (f"detrended (log relative sigma on the candidate D_SOA batch minus its moving level, half-life "
                    f"{self.level_halflife:g} steps, > its {self.quantile:g} quantile over the last {self.window} "
                    f"steps{cap})")
        if self.rule == "calibrated":
            return (f"calibrated (relative sigma on the candidate D_SOA batch > eps, eps its {self.quantile:g} "
                    f"quantile over the first {self.calibration_steps} steps, then held; D_H with probability "
                    f"{1 - self.quantile:g} during those steps{cap})")
        if self.rule == "quantile":
            return (f"quantile (relative sigma on the candidate D_SOA batch > its {self.quantile:g} quantile "
                    f"over the last {self.window} steps{cap})")
        if self.rule == "running-mean":
            return f"running-mean (sigma > {self.scale:g} x its running mean, half-life {self.halflife:g} steps{cap})"
        return f"{self.value:g} (fixed eps on sigma of the batch trained on, units of Q{cap})"


def _ema_step(mean: float | None, weight: float, x: float, halflife: float) -> tuple[float, float]:
    """One step of an exponential moving average with half-life ``halflife`` steps, bias-corrected
    at the start (``weight`` is the mass of the weights so far): returns the new ``(mean, weight)``."""
    decay = 0.5 ** (1.0 / halflife)
    prev = 0.0 if mean is None else mean * weight
    weight = decay * weight + (1 - decay)
    return (decay * prev + (1 - decay) * x) / weight, weight


def relative_sigma(sigma: float, q_abs: float) -> float:
    """``sigma / (sigma + |Q|)`` in [0, 1): sigma relative to the values, free of their scale (0 when both are 0)."""
    total = sigma + q_abs
    return sigma / total if total > 0 else 0.0


class UgesSampler(Sampler):
    """Uncertainty-Guided Expert Sampling (Algorithm 1 and the rules of this module).

    Whole batches come from one pool: D_SOA when the signal is below eps, D_H
    otherwise (within the expert budget). ``last_signal`` and ``last_eps`` hold
    the values each decision used, for the decisions log.
    """

    name = "uges"

    def __init__(self, soa, expert, batch_size, seed, threshold: Threshold | None = None):
        super().__init__(soa, expert, batch_size, seed)
        self.threshold = threshold or Threshold()
        self.needs_probe = self.threshold.rule in PROBING_RULES
        self.sigma: float | None = None
        self.sigma_ema: float | None = None
        self._ema_weight = 0.0  # bias correction for the EMA's start
        w = self.threshold.window
        self._signals: deque[float] = deque(maxlen=w)  # probing rules: recent (detrended) probe signals
        self.level: float | None = None  # detrended: bias-corrected moving average of log u
        self._level_weight = 0.0
        self._recent: deque[int] = deque(maxlen=w)  # 1 = expert batch, for the budget
        self.budget_refusals = 0  # expert wishes the budget turned into D_SOA batches
        self._candidate: np.ndarray | None = None  # drawn by propose(), probed by the next decision
        self._calibration: list[float] = []  # calibrated: the signals collected before eps is held
        self.calibrated_eps: float | None = None  # calibrated: eps, once calibration is over

    # ------------------------------------------------------- the literal rules
    @property
    def eps(self) -> float | None:
        """The threshold in force for the next decision (None before it is known)."""
        t = self.threshold
        if t.rule == "fixed":
            return t.value
        if t.rule == "running-mean":
            return None if self.sigma_ema is None else t.scale * self.sigma_ema
        if t.rule == "calibrated":
            return self.calibrated_eps
        if not self._signals:
            return None
        return float(np.quantile(np.fromiter(self._signals, float), t.quantile))

    def observe(self, sigma: float) -> None:
        sigma = float(sigma)
        if not math.isfinite(sigma) or self.threshold.rule in PROBING_RULES:
            return
        self.sigma = sigma
        self.sigma_ema, self._ema_weight = _ema_step(self.sigma_ema, self._ema_weight, sigma,
                                                     self.threshold.halflife)

    def wants_expert(self) -> bool:
        """The literal rules' test: sigma >= eps (or no sigma yet)."""
        eps = self.eps
        if self.sigma is None or eps is None:
            return True
        return self.sigma >= eps

    # ------------------------------------------------------------- decisions
    def _within_budget(self) -> bool:
        budget = self.threshold.budget
        if budget >= 1.0:
            return True
        return (sum(self._recent) + 1) <= budget * (len(self._recent) + 1) + 1e-9

    def _detrend(self, u: float) -> float:
        """``log u`` minus the moving level of the previous steps' ``log u``; then the level takes ``u`` in."""
        x = math.log(max(u, _MIN_SIGNAL))
        d = 0.0 if self.level is None else x - self.level
        self.level, self._level_weight = _ema_step(self.level, self._level_weight, x,
                                                   self.threshold.level_halflife)
        return d

    def _calibrated_wish(self, u: float) -> bool:
        """``calibrated``: during calibration, collect ``u`` and draw D_H at the target share; then ``u > eps``."""
        if self.calibrated_eps is not None:
            return u > self.calibrated_eps
        t = self.threshold
        self._calibration.append(u)
        # Drawn before the threshold is known: the decisions of calibration do not depend on the signal.
        wish = bool(self.rng.random() < 1.0 - t.quantile)
        if len(self._calibration) >= t.calibration_steps:
            self.calibrated_eps = float(np.quantile(np.asarray(self._calibration, dtype=np.float64), t.quantile))
            self._calibration = []
        return wish

    def propose(self) -> np.ndarray | None:
        if self.threshold.rule not in PROBING_RULES:
            return None
        if self._candidate is None:
            self._candidate = self._draw(self.soa, self.batch_size)
        return self._candidate

    def _choose(self, probe: Probe | None):
        if self.threshold.rule in PROBING_RULES:
            candidate = self.propose()
            self._candidate = None
            u = probe(candidate)
            signal = relative_sigma(float(u.sigma), float(u.q_abs))
            if self.threshold.rule == "detrended":
                signal = self._detrend(signal)
            eps = self.eps
            if self.threshold.rule == "calibrated":
                wish = self._calibrated_wish(signal)
            else:
                wish = eps is None or signal > eps
                self._signals.append(signal)
            self.last_signal, self.last_eps = signal, (math.nan if eps is None else eps)
        else:
            candidate = None
            wish = self.wants_expert()
            self.last_signal = math.nan if self.sigma is None else self.sigma
            eps = self.eps
            self.last_eps = math.nan if eps is None else float(eps)
        expert = wish and self._within_budget()
        if wish and not expert:
            self.budget_refusals += 1
        if self.threshold.budget < 1.0:
            self._recent.append(int(expert))
        if expert:
            return self._draw(self.expert, self.batch_size), 1.0
        if candidate is None:
            candidate = self._draw(self.soa, self.batch_size)
        return candidate, 0.0

    def metrics(self) -> dict[str, float]:
        out = super().metrics()
        out["eps"] = float("nan") if self.eps is None else float(self.eps)
        if self.threshold.rule in PROBING_RULES or self.threshold.budget < 1.0:
            out["signal"] = self.last_signal
            out["expert_budget"] = float(self.threshold.budget)
            out["budget_refusals"] = float(self.budget_refusals)
        return out

    def state_dict(self) -> dict[str, Any]:
        s = super().state_dict()
        s.update(sigma=self.sigma, sigma_ema=self.sigma_ema, ema_weight=self._ema_weight)
        if self.threshold.rule == "detrended":
            s.update(level=self.level, level_weight=self._level_weight)
        if self.threshold.rule == "calibrated":
            s.update(calibration=list(self._calibration), calibrated_eps=self.calibrated_eps)
        if self.threshold.rule in PROBING_RULES or self.threshold.budget < 1.0:
            s.update(signals=list(self._signals), recent=list(self._recent), budget_refusals=self.budget_refusals,
                     last_signal=self.last_signal, last_eps=self.last_eps)
        return s

    def load_state_dict(self, state: dict[str, Any]) -> None:
        super().load_state_dict(state)
        self.sigma = state["sigma"]
        self.sigma_ema = state["sigma_ema"]
        self._ema_weight = float(state["ema_weight"])
        if "level" in state:
            self.level = None if state["level"] is None else float(state["level"])
            self._level_weight = float(state["level_weight"])
        if "calibration" in state:
            self._calibration = [float(x) for x in state["calibration"]]
            eps = state["calibrated_eps"]
            self.calibrated_eps = None if eps is None else float(eps)
        if "signals" in state:
            self._signals.clear()
            self._signals.extend(float(x) for x in state["signals"])
            self._recent.clear()
            self._recent.extend(int(x) for x in state["recent"])
            self.budget_refusals = int(state["budget_refusals"])
            self.last_signal, self.last_eps = float(state["last_signal"]), float(state["last_eps"])
