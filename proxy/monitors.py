"""Per-episode health metrics of an action stream: the founding paper's definitions and corrected ones.

Every metric is a function of an episode's action stream ``A`` of shape ``(T, D)`` in env units
(PushT pixels, ALOHA radians / normalised gripper), with ``Δa_t = a_t − a_{t−1}``. All metrics are
oriented so that **higher = more failure-like** (the orientation the paper used for its AUROC table),
so that a monitor-selection AUROC is never silently flipped.

Paper definitions (``PAPER_METRICS``; exact semantics of the paper's code, algorithms.md §4):

``reversal_rate``        #{(t, j): sign(Δa_{t+1,j}) ≠ sign(Δa_{t,j})} / max(T−2, 1); zeros are a sign of their own
                         (+1 → 0 is a change). Not divided by D: range [0, D]. 0 if T < 3.
``jerk_mean``            mean over t ≥ 3 of J_t = max_j |a_t − 3a_{t−1} + 3a_{t−2} − a_{t−3}| (no dt scaling).
``momentum_coherence``   −min over t ≥ w of cos(m_t, c_t), m_t = (a_{t−1} − a_{t−w})/(w−1), c_t = Δa_t, w = 5;
                         cos := 1 when ‖m_t‖ < 1e-8 or ‖c_t‖ < 1e-8. Range [−1, 1].
``spectral_energy``      1 − mean over windows of SER, SER = Σ_{k<c, j} E_kj / (Σ_{k, j} E_kj + 1e-10) with
                         E = |rfft(hann(W) ⊙ A[t−W+1..t])|², W = 32, c = max(1, int((W//2+1)·0.25)) = 4,
                         DC kept, energy summed over joints.
``total_variation``      Σ_{t, j} |Δa_{t,j}| (a sum: grows with T).
``velocity_violations``  #{t ≥ 1: ∃j |Δa_{t,j}| > max_delta_j} (a count).
``stall_rate``           run counter r over m_t = ‖Δa_t‖₂, t ≥ 1: r ← r+1 if m_t < τ else 0; step t is stalled iff
                         r ≥ W (W = 10); rate = #stalled steps / T (T counts the first step).
``jerk_violations``      #{t ≥ 3: J_t > jerk_limit} (a count).

Corrected definitions (``CORRECTED_METRICS``), each fixing a documented flaw of the paper's:

``reversal_fraction``          reversals / opportunities over (step, joint) pairs, ignoring zero deltas (|Δ| ≤
                               ``reversal_deadband``): per joint, each non-zero delta is compared with the previous
                               non-zero delta of that joint. Range [0, 1]. 0 when there is no opportunity.
``spectral_energy_nodc``       mean over windows of the per-joint high-frequency energy fraction Σ_{k≥c} E / Σ_{k≥1} E
                               of the mean-removed, Hann-windowed signal (DC bin excluded), averaged over the joints
                               that move within the window (a still joint has no spectrum and is skipped; a window
                               with no moving joint scores 0). Range [0, 1]. Independent of workspace position.
``total_variation_per_step``   total_variation / (T − 1): mean L1 step size, units/step.
``velocity_violation_rate``    velocity_violations / (T − 1).
``jerk_violation_rate``        jerk_violations / (T − 3).
``jerk_rms``                   sqrt(mean J_t²).

Baseline (``BASELINE_METRICS``): ``episode_length`` = T. Not a health monitor: when failures are time-outs it predicts
the outcome perfectly, which is why monitor selection warns when it does about as well as the best monitor.

Too few steps: a metric that needs more steps than the episode has reports its **no-evidence value**, the least
failure-like value it can take (0 for all, −1 for ``momentum_coherence``), so every value is a finite float.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import Any, Mapping

import numpy as np

PAPER_METRICS: tuple[str, ...] = (
    "reversal_rate",
    "jerk_mean",
    "momentum_coherence",
    "spectral_energy",
    "total_variation",
    "velocity_violations",
    "stall_rate",
    "jerk_violations",
)
CORRECTED_METRICS: tuple[str, ...] = (
    "reversal_fraction",
    "spectral_energy_nodc",
    "total_variation_per_step",
    "velocity_violation_rate",
    "jerk_violation_rate",
    "jerk_rms",
)
BASELINE_METRICS: tuple[str, ...] = ("episode_length",)
ALL_METRICS: tuple[str, ...] = PAPER_METRICS + CORRECTED_METRICS + BASELINE_METRICS

# Thresholds of the paper's code (algorithms.md §3–4) that are not task parameters.
_COHERENCE_EPS = 1e-8
_SER_EPS = 1e-10
# A joint whose window standard deviation is below this (relative to its level, floor 1 unit) is "still":
# its mean-removed spectrum is rounding noise, so the corrected spectral metric skips it.
_STILL_REL = 1e-9
# ... and one whose mean-removed window energy is below this times (window variation)² carries no spectrum.
_ENERGY_REL = 1e-18
_MAX_WINDOW = 1024

# ALOHA transfer-cube per-joint p99 velocity limits of the paper's conformal contract (algorithms.md §2.3), rad/step.
_ALOHA_MAX_DELTA = (0.0015, 0.0169, 0.0123, 0.0092, 0.0169, 0.0138, 0.0734,
                    0.0138, 0.0245, 0.0123, 0.0337, 0.0337, 0.0660, 0.0807)


def _as_limit(value: Any, name: str) -> float | tuple[float, ...]:
    """Normalise a scalar or (D,) limit to a float or a tuple of floats (hashable, frozen-safe)."""
    arr = np.asarray(value, dtype=np.float64)
    if arr.ndim == 0:
        v = float(arr)
        if math.isnan(v) or v < 0:
            raise ValueError(f"{name} must be >= 0 (inf = no limit), got {v}")
        return v
    if arr.ndim != 1 or arr.size == 0:
        raise ValueError(f"{name} must be a scalar or a non-empty 1-D array, got shape {arr.shape}")
    if np.isnan(arr).any() or (arr < 0).any():
        raise ValueError(f"{name} entries must be >= 0 (inf = no limit), got {arr.tolist()}")
    return tuple(float(x) for x in arr)


@dataclass(frozen=True)
class MonitorConfig:
    """Thresholds of the health metrics (env units; one step = one executed action).

    stall_threshold      τ: a step "moves" iff ‖Δa_t‖₂ ≥ τ (units/step).
    stall_window         W: a step is stalled once W consecutive steps did not move.
    jerk_limit           limit on |Δ³a| per step: scalar → the paper's test J_t > limit (J_t = L∞ over joints);
                         (D,) → any joint over its own limit. inf = none.
    max_delta            velocity limit per step for ``velocity_violations``: scalar or (D,); inf = none.
    spectral_window      FFT window length (steps) for both spectral metrics, in [4, 1024].
    spectral_cutoff      fraction of the one-sided bins counted as "low" (paper 0.25 → bins 0..3 for W = 32).
    momentum_window      w in [2, 1024]: momentum = mean of the w−1 deltas before the current one.
    reversal_deadband    |Δ| ≤ deadband counts as "no motion" for ``reversal_fraction`` (paper metric: exact 0).

    Defaults are the library defaults of the paper's code (τ = 1, jerk 100, no velocity limit); use
    ``for_task("pusht" | "aloha")`` for the values of the paper's runs, or ``for_contract`` / ``from_max_delta``.
    """

    stall_threshold: float = 1.0
    stall_window: int = 10
    jerk_limit: float | tuple[float, ...] = 100.0
    max_delta: float | tuple[float, ...] = math.inf
    spectral_window: int = 32
    spectral_cutoff: float = 0.25
    momentum_window: int = 5
    reversal_deadband: float = 0.0
    name: str = field(default="default", compare=False)

    def __post_init__(self) -> None:
        # Frozen: normalise through object.__setattr__ so arrays become hashable tuples.
        object.__setattr__(self, "max_delta", _as_limit(self.max_delta, "max_delta"))
        object.__setattr__(self, "jerk_limit", _as_limit(self.jerk_limit, "jerk_limit"))
        if not (math.isfinite(self.stall_threshold) and self.stall_threshold >= 0):
            raise ValueError(f"stall_threshold must be finite and >= 0, got {self.stall_threshold}")
        # Upper bounds keep a config from a request or a stored contract from allocating absurd buffers.
        for nm, lo, hi in (("stall_window", 1, 10**9), ("spectral_window", 4, _MAX_WINDOW),
                           ("momentum_window", 2, _MAX_WINDOW)):
            v = getattr(self, nm)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or not lo <= v <= hi:
                raise ValueError(f"{nm} must be an integer in [{lo}, {hi}], got {v!r}")
            object.__setattr__(self, nm, int(v))
        if not (0.0 < self.spectral_cutoff < 1.0):
            raise ValueError(f"spectral_cutoff must be in (0, 1), got {self.spectral_cutoff}")
        if not (math.isfinite(self.reversal_deadband) and self.reversal_deadband >= 0):
            raise ValueError(f"reversal_deadband must be finite and >= 0, got {self.reversal_deadband}")

    @property
    def spectral_cutoff_bin(self) -> int:
        """Number of low bins c (bins 0..c−1 are "low"): max(1, int(n_bins · cutoff)), n_bins = W//2 + 1."""
        return max(1, int((self.spectral_window // 2 + 1) * self.spectral_cutoff))

    @property
    def history(self) -> int:
        """Actions a streaming monitor must remember: the longest look-back of any metric."""
        return max(3, self.momentum_window, self.spectral_window - 1)

    def check_dim(self, dim: int) -> None:
        """Raise ValueError if a (D,) limit does not match the action dimension ``dim``."""
        for nm in ("max_delta", "jerk_limit"):
            v = getattr(self, nm)
            if isinstance(v, tuple) and len(v) != dim:
                raise ValueError(f"{nm} has {len(v)} entries but actions have {dim} joints")

    @classmethod
    def for_task(cls, task: str, **overrides: Any) -> MonitorConfig:
        """Thresholds of the paper's monitor runs (algorithms.md §6.3–6.4).

        ``"pusht"``: τ = 2 px, jerk 50 px/step³, velocity 30 px/step. ``"aloha"`` (any ``aloha*`` name): τ = 0.01,
        jerk 0.5, per-joint p99 velocity limits of the paper's transfer-cube contract (14 joints).
        """
        t = task.lower()
        if t == "pusht":
            base = dict(stall_threshold=2.0, jerk_limit=50.0, max_delta=30.0, name="pusht")
        elif t.startswith("aloha"):
            base = dict(stall_threshold=0.01, jerk_limit=0.5, max_delta=_ALOHA_MAX_DELTA, name="aloha")
        else:
            raise ValueError(f"unknown task {task!r}: expected 'pusht' or 'aloha'")
        base.update(overrides)
        return cls(**base)

    @classmethod
    def from_max_delta(cls, max_delta: Any, **overrides: Any) -> MonitorConfig:
        """Config whose velocity limit is a contract's (D,) ``max_delta`` (units/step); other fields as given."""
        return cls(max_delta=max_delta, **overrides)

    @classmethod
    def for_contract(cls, contract: Any, **overrides: Any) -> MonitorConfig:
        """Config from any object with a (D,) ``max_delta`` and optional (D,) ``max_jerk`` (e.g. a Contract).

        Duck-typed so this module imports nothing from contract.py. ``overrides`` win over the contract.
        """
        kw: dict[str, Any] = {"max_delta": np.asarray(contract.max_delta, dtype=np.float64),
                              "name": str(getattr(contract, "name", "contract"))}
        max_jerk = getattr(contract, "max_jerk", None)
        if max_jerk is not None:
            kw["jerk_limit"] = np.asarray(max_jerk, dtype=np.float64)
        kw.update(overrides)
        return cls(**kw)

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> MonitorConfig:
        """Build from a JSON object: optional ``task`` ("pusht"/"aloha") plus any field; unknown keys are errors."""
        if not isinstance(d, Mapping):
            raise ValueError(f"config must be an object, got {type(d).__name__}")
        allowed = {"task", "stall_threshold", "stall_window", "jerk_limit", "max_delta", "spectral_window",
                   "spectral_cutoff", "momentum_window", "reversal_deadband"}
        unknown = set(d) - allowed
        if unknown:
            raise ValueError(f"unknown config keys {sorted(unknown)}; allowed: {sorted(allowed)}")
        kw = {k: v for k, v in d.items() if k != "task"}
        for k in ("max_delta", "jerk_limit"):   # JSON has no inf: null means "no limit" (as to_dict writes it)
            if k in kw:
                v = kw[k]
                kw[k] = (math.inf if v is None else
                         [math.inf if x is None else x for x in v] if isinstance(v, list) else v)
        for k in ("stall_threshold", "spectral_cutoff", "reversal_deadband"):
            if k in kw and (isinstance(kw[k], bool) or not isinstance(kw[k], (int, float))):
                raise ValueError(f"config.{k} must be a number, got {kw[k]!r}")
        try:
            if "task" in d:
                if not isinstance(d["task"], str):
                    raise ValueError(f"config.task must be a string, got {d['task']!r}")
                return cls.for_task(d["task"], **kw)
            return cls(**kw)
        except TypeError as e:  # e.g. a list where a number belongs
            raise ValueError(f"invalid config: {e}") from None

    def to_dict(self) -> dict[str, Any]:
        """JSON-safe dict (inf limits become None)."""
        def lim(v: float | tuple[float, ...]) -> Any:
            f = (lambda x: None if math.isinf(x) else x)
            return [f(x) for x in v] if isinstance(v, tuple) else f(v)
        return {"stall_threshold": self.stall_threshold, "stall_window": self.stall_window,
                "jerk_limit": lim(self.jerk_limit), "max_delta": lim(self.max_delta),
                "spectral_window": self.spectral_window, "spectral_cutoff": self.spectral_cutoff,
                "momentum_window": self.momentum_window, "reversal_deadband": self.reversal_deadband}

    def replace(self, **changes: Any) -> MonitorConfig:
        """A copy with some fields changed."""
        return replace(self, **changes)


def _check_actions(actions: Any, dim: int | None = None) -> np.ndarray:
    """Validate an action array: 2-D (T, D), finite, numeric → float64 (copy only when needed)."""
    a = np.asarray(actions)
    if a.dtype.kind not in "iuf":
        raise ValueError(f"actions must be numeric, got dtype {a.dtype}")
    if a.ndim != 2:
        raise ValueError(f"actions must be 2-D (T, D), got shape {a.shape}")
    if dim is not None and a.shape[1] != dim:
        raise ValueError(f"actions have {a.shape[1]} joints, expected {dim}")
    if a.shape[1] == 0:
        raise ValueError("actions must have at least one joint (D >= 1)")
    a = a.astype(np.float64, copy=False)
    if not np.isfinite(a).all():
        raise ValueError("actions contain NaN or Inf")
    return a


def _jerk_exceeds(j: np.ndarray, jmax: np.ndarray, limit: float | tuple[float, ...]) -> np.ndarray:
    """(N,) bool: jerk violation per step. j: (N, D) third differences, jmax: (N,) L∞ of j."""
    if isinstance(limit, tuple):
        return (np.abs(j) > np.asarray(limit)).any(axis=1)
    return jmax > limit  # the paper's test on the L∞ jerk


def _spectral_window_scores(windows: np.ndarray, config: MonitorConfig) -> tuple[np.ndarray, np.ndarray]:
    """Per-window spectral scores, literal definitions (offline reference).

    windows: (N, D, W) raw actions → (paper SER (N,), corrected high-frequency fraction (N,)).
    """
    n_win, _, w = windows.shape
    hann = np.hanning(w)
    c = config.spectral_cutoff_bin
    # Paper: no mean removal, bins 0..c−1 low, energies summed over joints.
    e = np.abs(np.fft.rfft(windows * hann, axis=-1)) ** 2                       # (N, D, W//2+1)
    ser = e[:, :, :c].sum(axis=(1, 2)) / (e.sum(axis=(1, 2)) + _SER_EPS)
    # Corrected: remove the window mean so position (DC) cannot dominate; exclude bin 0, ratio per joint.
    mean = windows.mean(axis=-1)
    ec = np.abs(np.fft.rfft((windows - mean[..., None]) * hann, axis=-1)) ** 2
    total = ec[:, :, 1:].sum(axis=-1)                                          # (N, D)
    low = ec[:, :, 1:c].sum(axis=-1)
    window_tv = np.abs(np.diff(windows, axis=-1)).sum(axis=-1)
    return ser, _hf_fraction(low, total, window_tv, mean)


def _hf_fraction(low: np.ndarray, total: np.ndarray, window_tv: np.ndarray, mean: np.ndarray) -> np.ndarray:
    """(N,) corrected score: mean over moving joints of 1 − low/total; (N, D) inputs, excluding DC."""
    # A joint is still in a window when its total variation there is rounding-level relative to its level:
    # its mean-removed spectrum would be noise. Decided on the variation (exactly 0 for a held joint).
    # The energy test catches motion the window hides (Hann's end samples are 0): the remaining energy is
    # then rounding noise of the centring, whose size depends on how it was computed.
    moving = (window_tv > _STILL_REL * np.maximum(1.0, np.abs(mean))) & (total > _ENERGY_REL * window_tv**2)
    frac = np.divide(total - low, total, out=np.zeros_like(total), where=moving)
    n_moving = moving.sum(axis=1)
    return np.divide(frac.sum(axis=1), n_moving, out=np.zeros(frac.shape[0]), where=n_moving > 0)


def _windows(block: np.ndarray, w: int) -> np.ndarray:
    """(L, D) C-contiguous float64 → (L − w + 1, D, w) read-only strided view of all length-w windows.

    Same as ``sliding_window_view(block, w, axis=0)`` without its per-call Python overhead (hot path).
    """
    n, d = block.shape
    s = block.strides[0]
    v = np.ndarray((n - w + 1, d, w), dtype=block.dtype, buffer=block, strides=(s, block.strides[1], s))
    v.flags.writeable = False
    return v


class _SpectralKernel:
    """Both spectral scores of every length-W window of a block, from a few matrix products.

    Equals ``_spectral_window_scores`` to rounding. The one-sided DFT of the Hann-windowed signal is a fixed
    linear map of the window, and so is the DFT of the mean-removed windowed signal (the mean is linear too:
    Y_k = Σ_t x_t (h_t f_kt − H_k / W), H = DFT of the window itself). So all windows of a block go through
    (N·D, W) @ (W, n_cols) products on strided views: no window copies, no FFT per call. The paper's score
    needs only its low bins plus Parseval for the total; the corrected one needs every non-DC bin, computed
    directly (a Parseval total would subtract large numbers). The corrected score works on the block minus its
    first row (the mean-removed spectrum does not depend on a shift), keeping the centring's cancellation at
    the scale of the block's displacement rather than its position.
    """

    def __init__(self, config: MonitorConfig) -> None:
        w = config.spectral_window
        self.w, c = w, config.spectral_cutoff_bin
        hann = np.hanning(w)
        ang = 2 * np.pi * np.outer(np.arange(w), np.arange(w // 2 + 1)) / w
        re, im = np.cos(ang) * hann[:, None], -np.sin(ang) * hann[:, None]      # (W, n_bins) each
        # Paper: only the low bins 0..c−1 (Re, Im) and the edge bins are needed; the one-sided total follows
        # from Parseval: Σ_{k=0}^{W//2} E_k = (W·Σ(h·x)² + E_0 + E_{W/2}) / 2 for even W, (W·Σ(h·x)² + E_0) / 2
        # for odd W (every other bin appears twice in the full spectrum). All terms are >= 0: no cancellation.
        self.has_nyquist = w % 2 == 0
        edge = re[:, [w // 2]] if self.has_nyquist else np.zeros((w, 0))
        self.mat_paper = np.ascontiguousarray(np.hstack((re[:, :c], im[:, 1:c], edge)))
        self.n_low_paper = 2 * c - 1
        self.hann_sq = hann * hann
        # Corrected: fold the mean removal into the map, drop the DC bin.
        re_c = re - re.sum(axis=0) / w
        im_c = im - im.sum(axis=0) / w
        self.mat_nodc = np.ascontiguousarray(np.hstack((re_c[:, 1:c], im_c[:, 1:c], re_c[:, c:], im_c[:, c:])))
        self.n_low_nodc = 2 * (c - 1)

    def __call__(self, block: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """block: (L, D) C-contiguous, L >= W → (paper SER, corrected score), each (L − W + 1,)."""
        w = self.w
        xp = _windows(block, w) @ self.mat_paper                               # (N, D, 2c − 1 [+ 1])
        lp = self.n_low_paper
        low = np.einsum("ndk,ndk->n", xp[..., :lp], xp[..., :lp])
        energy = (_windows(block * block, w) @ self.hann_sq).sum(axis=1)       # Σ_{t,j} (h·x)²
        dc_edge = np.einsum("nd,nd->n", xp[..., 0], xp[..., 0])                 # E_0 (+ E_{W/2} below)
        if self.has_nyquist:
            dc_edge += np.einsum("nd,nd->n", xp[..., -1], xp[..., -1])
        ser = low / ((w * energy + dc_edge) / 2 + _SER_EPS)
        ref = block[0]
        x = block - ref
        xc = _windows(x, w) @ self.mat_nodc
        lc = self.n_low_nodc
        low_c = np.einsum("ndk,ndk->nd", xc[..., :lc], xc[..., :lc])
        total_c = np.einsum("ndk,ndk->nd", xc, xc)
        # Window total variation and mean from prefix sums over the block (local, so no long-run drift).
        zero = np.zeros((1, x.shape[1]))
        cs = np.cumsum(np.abs(np.diff(x, axis=0)), axis=0)
        window_tv = cs[w - 2:] - np.vstack((zero, cs[:-(w - 1)]))
        cm = np.cumsum(x, axis=0)
        mean = (cm[w - 1:] - np.vstack((zero, cm[:-w]))) / w + ref
        return ser, _hf_fraction(low_c, total_c, window_tv, mean)


def _finish(n: int, acc: Mapping[str, float]) -> dict[str, float]:
    """Metric values from step count ``n`` and the additive accumulators (shared by offline and streaming)."""
    n_jerk = max(n - 3, 0)
    n_delta = max(n - 1, 0)
    out = {
        "reversal_rate": acc["rev"] / max(n - 2, 1) if n >= 3 else 0.0,
        "jerk_mean": acc["jerk_sum"] / n_jerk if n_jerk else 0.0,
        "momentum_coherence": -acc["coh_min"] if acc["coh_n"] else -1.0,
        "spectral_energy": 1.0 - acc["ser_sum"] / acc["ser_n"] if acc["ser_n"] else 0.0,
        "total_variation": acc["tv"],
        "velocity_violations": float(acc["vel"]),
        "stall_rate": acc["stall"] / n if n else 0.0,
        "jerk_violations": float(acc["jerk_viol"]),
        "reversal_fraction": acc["revf"] / acc["revf_n"] if acc["revf_n"] else 0.0,
        "spectral_energy_nodc": acc["hf_sum"] / acc["ser_n"] if acc["ser_n"] else 0.0,
        "total_variation_per_step": acc["tv"] / n_delta if n_delta else 0.0,
        "velocity_violation_rate": acc["vel"] / n_delta if n_delta else 0.0,
        "jerk_violation_rate": acc["jerk_viol"] / n_jerk if n_jerk else 0.0,
        "jerk_rms": math.sqrt(acc["jerk_sq"] / n_jerk) if n_jerk else 0.0,
        "episode_length": float(n),
    }
    return {k: float(v) for k, v in out.items()}


def episode_metrics(actions: Any, config: MonitorConfig | None = None) -> dict[str, float]:
    """All metrics (``ALL_METRICS``) of one episode, computed offline from the whole stream.

    actions: (T, D) finite numbers, env units, row t = action executed at step t (T may be 0).
    Returns ``{name: float}``, every value finite and oriented higher = more failure-like.
    This is the reference implementation (literal definitions, whole-array numpy); ``StreamingMonitors``
    must agree with it on every chunking.
    """
    cfg = config or MonitorConfig()
    a = _check_actions(actions)
    t_len, dim = a.shape
    cfg.check_dim(dim)
    acc = {"rev": 0.0, "jerk_sum": 0.0, "jerk_sq": 0.0, "jerk_viol": 0, "coh_min": math.inf, "coh_n": 0,
           "ser_sum": 0.0, "hf_sum": 0.0, "ser_n": 0, "tv": 0.0, "vel": 0, "stall": 0, "revf": 0, "revf_n": 0}

    d = np.diff(a, axis=0)                                                      # (T−1, D)
    if t_len >= 2:
        acc["tv"] = float(np.abs(d).sum())
        acc["vel"] = int((np.abs(d) > np.asarray(cfg.max_delta)).any(axis=1).sum())
        # Stall: the paper's run counter, literally (one pass over T−1 movements).
        move = np.sqrt(np.einsum("ij,ij->i", d, d))      # ‖Δa_t‖₂, the same rounding as the streaming path
        r = stalled = 0
        for m in move:
            r = r + 1 if m < cfg.stall_threshold else 0
            stalled += r >= cfg.stall_window
        acc["stall"] = int(stalled)
        # Corrected reversal: per joint, compare each non-zero delta sign with the previous non-zero one.
        s = np.where(np.abs(d) > cfg.reversal_deadband, np.sign(d), 0.0)
        for j in range(dim):
            nz = s[:, j][s[:, j] != 0]
            acc["revf"] += int((nz[1:] != nz[:-1]).sum())
            acc["revf_n"] += max(nz.size - 1, 0)
    if t_len >= 3:
        sg = np.sign(d)
        acc["rev"] = float((sg[1:] != sg[:-1]).sum())
    if t_len >= 4:
        j3 = np.diff(a, n=3, axis=0)                      # a_t − 3a_{t−1} + 3a_{t−2} − a_{t−3}
        jm = np.abs(j3).max(axis=1)
        acc["jerk_sum"] = float(jm.sum())
        acc["jerk_sq"] = float((jm * jm).sum())
        acc["jerk_viol"] = int(_jerk_exceeds(j3, jm, cfg.jerk_limit).sum())
    w = cfg.momentum_window
    if t_len > w:
        mom = (a[w - 1:-1] - a[:-w]) / (w - 1)
        cur = a[w:] - a[w - 1:-1]
        nm, nc = np.linalg.norm(mom, axis=1), np.linalg.norm(cur, axis=1)
        small = (nm < _COHERENCE_EPS) | (nc < _COHERENCE_EPS)
        cos = np.where(small, 1.0, (mom * cur).sum(axis=1) / np.where(small, 1.0, nm * nc))
        acc["coh_min"], acc["coh_n"] = float(cos.min()), int(cos.size)
    sw = cfg.spectral_window
    if t_len >= sw:
        windows = np.lib.stride_tricks.sliding_window_view(a, sw, axis=0)     # (T−W+1, D, W)
        ser, hf = _spectral_window_scores(windows, cfg)
        acc["ser_sum"], acc["hf_sum"], acc["ser_n"] = float(ser.sum()), float(hf.sum()), int(ser.size)
    return _finish(t_len, acc)


class StreamingMonitors:
    """All metrics of ``episode_metrics``, updated one chunk at a time in O(K·D) per chunk (W, w constant).

    State: the last ``config.history`` actions (a tail of at most max(3, w, W−1) rows), additive
    accumulators, the stall run counter and the last non-zero delta sign per joint. Each update computes
    only the new steps' contributions from [remembered tail + new chunk]; the history is never recomputed.
    Values equal the offline ones on the concatenated stream (counts exactly, sums to rounding: additions
    happen in a different order).
    """

    def __init__(self, config: MonitorConfig | None, dim: int) -> None:
        """config: thresholds (None = defaults); dim: number of joints D."""
        if isinstance(dim, bool) or not isinstance(dim, (int, np.integer)) or dim < 1:
            raise ValueError(f"dim must be an integer >= 1, got {dim!r}")
        self.config = config or MonitorConfig()
        self.dim = int(dim)
        self.config.check_dim(self.dim)
        self._max_delta = np.asarray(self.config.max_delta, dtype=np.float64)
        self._spectral = _SpectralKernel(self.config)
        self.reset()

    def reset(self) -> None:
        """Start a new episode: forget the history and all accumulators."""
        self._n = 0
        self._tail = np.empty((0, self.dim))
        self._run = 0                                   # stall run counter r
        self._last_sign = np.zeros(self.dim)            # last non-zero delta sign per joint (0 = none yet)
        self._acc: dict[str, float] = {
            "rev": 0.0, "jerk_sum": 0.0, "jerk_sq": 0.0, "jerk_viol": 0, "coh_min": math.inf, "coh_n": 0,
            "ser_sum": 0.0, "hf_sum": 0.0, "ser_n": 0, "tv": 0.0, "vel": 0, "stall": 0, "revf": 0, "revf_n": 0}

    @property
    def n_steps(self) -> int:
        """Actions seen since the last reset (T)."""
        return self._n

    def values(self) -> dict[str, float]:
        """Current metric values (as ``episode_metrics`` of everything seen so far)."""
        return _finish(self._n, self._acc)

    def update(self, actions: Any) -> dict[str, float]:
        """Add a chunk of executed actions (K, D) (K may be 0) and return the current values.

        Raises ValueError (state unchanged) on a wrong shape or non-finite values.
        """
        new = _check_actions(actions, self.dim)
        k = new.shape[0]
        if k == 0:
            return self.values()
        cfg, acc = self.config, self._acc
        n0 = self._n
        n1 = n0 + k
        m = self._tail.shape[0]                          # remembered rows = min(n0, history)
        ext = np.ascontiguousarray(np.concatenate((self._tail, new))) if m else new
        # A per-step quantity with look-back r exists for steps g >= r and needs rows g−r..g. The new steps
        # that have one are the last cnt(r) = n1 − max(n0, r) steps, all inside ext since m >= min(n0, r).
        w = cfg.momentum_window
        look = max(3, w)
        dd = np.diff(ext[max(0, m - look):], axis=0)     # deltas; the last ones belong to the last steps
        c1 = n1 - max(n0, 1)
        if c1 > 0:
            d = dd[-c1:]
            ad = np.abs(d)
            acc["tv"] += float(ad.sum())
            acc["vel"] += int((ad > self._max_delta).any(axis=1).sum())
            self._update_stall(np.sqrt(np.einsum("ij,ij->i", d, d)) < cfg.stall_threshold)
            sg = np.sign(d) if cfg.reversal_deadband == 0 else np.where(ad > cfg.reversal_deadband, np.sign(d), 0.0)
            self._update_reversal_fraction(sg)
        c2 = n1 - max(n0, 2)
        if c2 > 0:   # paper reversal: sign changes between consecutive deltas, zeros included
            sg2 = np.sign(dd[-(c2 + 1):])
            acc["rev"] += float((sg2[1:] != sg2[:-1]).sum())
        c3 = n1 - max(n0, 3)
        if c3 > 0:   # third differences, iterated exactly as np.diff(a, n=3) does offline
            j3 = np.diff(dd[-(c3 + 2):], n=2, axis=0)
            jm = np.abs(j3).max(axis=1)
            acc["jerk_sum"] += float(jm.sum())
            acc["jerk_sq"] += float(np.dot(jm, jm))
            acc["jerk_viol"] += int(_jerk_exceeds(j3, jm, cfg.jerk_limit).sum())
        cw = n1 - max(n0, w)
        if cw > 0:   # momentum coherence
            e = ext.shape[0]
            mom = (ext[e - cw - 1:e - 1] - ext[e - cw - w:e - w]) / (w - 1)
            cur = dd[-cw:]
            nm = np.sqrt(np.einsum("ij,ij->i", mom, mom))
            nc = np.sqrt(np.einsum("ij,ij->i", cur, cur))
            small = (nm < _COHERENCE_EPS) | (nc < _COHERENCE_EPS)
            cos = np.where(small, 1.0, np.einsum("ij,ij->i", mom, cur) / np.where(small, 1.0, nm * nc))
            acc["coh_min"] = min(acc["coh_min"], float(cos.min()))
            acc["coh_n"] += int(cos.size)
        sw = cfg.spectral_window
        cs = n1 - max(n0, sw - 1)
        if cs > 0:   # spectral: all new windows through one batched kernel call
            ser, hf = self._spectral(ext[ext.shape[0] - cs - sw + 1:])
            acc["ser_sum"] += float(ser.sum())
            acc["hf_sum"] += float(hf.sum())
            acc["ser_n"] += int(ser.size)
        self._n = n1
        keep = cfg.history
        self._tail = ext[-keep:].copy() if ext.shape[0] > keep else ext.copy()
        return self.values()

    def _update_stall(self, still: np.ndarray) -> None:
        """Advance the stall run counter over the new steps' (n,) "did not move" flags, vectorised."""
        wn = self.config.stall_window
        if not still.any():
            self._run = 0
            return
        n = still.size
        if still.all():
            # r = r0 + 1 .. r0 + n; stalled where r >= W.
            r0 = self._run
            self._acc["stall"] += max(0, n - max(0, wn - r0 - 1))
            self._run = r0 + n
            return
        idx = np.arange(n)
        # r_i = i − (last moving index <= i), or carried r0 + i + 1 when no step has moved yet in the chunk.
        last_move = np.maximum.accumulate(np.where(still, -1, idx))
        run = np.where(last_move >= 0, idx - last_move, self._run + idx + 1)
        self._acc["stall"] += int((run >= wn).sum())
        self._run = int(run[-1])

    def _update_reversal_fraction(self, s: np.ndarray) -> None:
        """Count reversals vs the previous non-zero sign per joint; s: (n, D) signs with zeros = no motion."""
        acc = self._acc
        if s.all():
            # Common case (continuous actions): the previous non-zero sign is simply the previous row.
            prev = np.vstack((self._last_sign, s[:-1]))
            opp = prev != 0
            acc["revf"] += int((opp & (s != prev)).sum())
            acc["revf_n"] += int(opp.sum())
            self._last_sign = s[-1].copy()
            return
        stack = np.vstack((self._last_sign, s))                                  # (n + 1, D)
        rows = np.arange(stack.shape[0])[:, None]
        fill = np.maximum.accumulate(np.where(stack != 0, rows, 0), axis=0)      # forward-fill non-zeros
        filled = np.take_along_axis(stack, fill, axis=0)
        prev = filled[:-1]
        opp = (s != 0) & (prev != 0)
        acc["revf"] += int((opp & (s != prev)).sum())
        acc["revf_n"] += int(opp.sum())
        self._last_sign = filled[-1].copy()
